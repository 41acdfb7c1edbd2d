#include "layerscan/inspect/model_registration.h"

#include <algorithm>
#include <cmath>
#include <functional>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "layerscan/common/error.h"

namespace layerscan::inspect {
namespace {

constexpr double kDegree = M_PI / 180.0;

// A float raster in some frame: pixel (u, v) has its centre at origin + (u, v) * cell.
struct Field {
  cv::Mat1f values;
  Eigen::Vector2d origin_mm{0, 0};
  double cell_mm = 0.1;
  float outside = 0.0f;  // value beyond the raster

  // Bilinear between pixel centres.
  float at(const Eigen::Vector2d& point_mm) const {
    const double u = (point_mm.x() - origin_mm.x()) / cell_mm;
    const double v = (point_mm.y() - origin_mm.y()) / cell_mm;
    if (!(u >= 0.0 && v >= 0.0 && u <= values.cols - 1.0 && v <= values.rows - 1.0)) return outside;
    const int u0 = std::min(static_cast<int>(u), values.cols - 2 < 0 ? 0 : values.cols - 2);
    const int v0 = std::min(static_cast<int>(v), values.rows - 2 < 0 ? 0 : values.rows - 2);
    const int u1 = std::min(u0 + 1, values.cols - 1);
    const int v1 = std::min(v0 + 1, values.rows - 1);
    const float fu = static_cast<float>(u - u0);
    const float fv = static_cast<float>(v - v0);
    const float top = values(v0, u0) + (values(v0, u1) - values(v0, u0)) * fu;
    const float bottom = values(v1, u0) + (values(v1, u1) - values(v1, u0)) * fu;
    return top + (bottom - top) * fv;
  }

  cv::Point2d pixel_of(const Eigen::Vector2d& point_mm) const {
    return {(point_mm.x() - origin_mm.x()) / cell_mm, (point_mm.y() - origin_mm.y()) / cell_mm};
  }
};

Eigen::Matrix2d rotation(double degrees) {
  const double c = std::cos(degrees * kDegree);
  const double s = std::sin(degrees * kDegree);
  Eigen::Matrix2d r;
  r << c, -s, s, c;
  return r;
}

double normalised_degrees(double degrees) {
  degrees = std::fmod(degrees, 360.0);
  if (degrees <= -180.0) degrees += 360.0;
  if (degrees > 180.0) degrees -= 360.0;
  return degrees;
}

// The model's pivot (Model::place centre) as it is placed now; throws when the placement is rotated, since the
// rotation cannot be read back and the footprint would be mis-framed.
Eigen::Vector2d unrotated_pivot(const Model& model, const char* caller) {
  const Eigen::Vector3d placed = model.placed_max_mm() - model.placed_min_mm();
  const Eigen::Vector3d own = model.report().max_mm - model.report().min_mm;
  const double tolerance = 1e-6 * std::max(1.0, own.head<2>().norm());
  if (std::abs(placed.x() - own.x()) > tolerance || std::abs(placed.y() - own.y()) > tolerance) {
    std::string message = caller;
    message += ": the model is placed rotated; place it with rotation 0 first (the result is an absolute placement)";
    throw DataError(message);
  }
  return 0.5 * (model.placed_min_mm() + model.placed_max_mm()).head<2>();
}

// Candidate placements ordered so that, of equally good ones, the least rotated is tried first.
std::vector<double> coarse_angles(bool search_rotation, double step_deg) {
  std::vector<double> angles{0.0};
  if (!search_rotation) return angles;
  const int count = static_cast<int>(std::ceil(180.0 / step_deg - 1e-9));
  for (int i = 1; i <= count; ++i) {
    if (i * step_deg < 180.0 - 1e-9) angles.push_back(i * step_deg);
    angles.push_back(-std::min(i * step_deg, 180.0));
  }
  for (auto& angle : angles) angle = normalised_degrees(angle);
  return angles;
}

struct Pose {
  Eigen::Vector2d centre{0, 0};
  double rotation_deg = 0.0;
  double cost = std::numeric_limits<double>::infinity();
};

// Coarse grid over translation (for each coarse angle), then pattern search from the best few.
template <typename CoarseCost, typename FineCost>
Pose search_pose(const Eigen::Vector2d& initial, const std::function<Eigen::Vector2d(double)>& initial_for_angle,
                 double search_mm, bool search_rotation, double rotation_step_deg, CoarseCost coarse_cost,
                 FineCost fine_cost, int& evaluations) {
  const std::vector<double> angles = coarse_angles(search_rotation, rotation_step_deg);
  const double grid_step = search_rotation ? 1.0 : 0.5;
  const int steps = static_cast<int>(std::ceil(search_mm / grid_step));
  std::vector<Pose> coarse;
  for (const double angle : angles) {
    const Eigen::Vector2d start = search_rotation ? initial_for_angle(angle) : initial;
    Pose best_here;
    for (int iy = -steps; iy <= steps; ++iy) {
      for (int ix = -steps; ix <= steps; ++ix) {
        const Eigen::Vector2d centre = start + Eigen::Vector2d(ix, iy) * grid_step;
        const double cost = coarse_cost(centre, angle);
        ++evaluations;
        if (cost < best_here.cost) best_here = {centre, angle, cost};
      }
    }
    coarse.push_back(best_here);
  }
  std::stable_sort(coarse.begin(), coarse.end(), [](const Pose& a, const Pose& b) { return a.cost < b.cost; });
  const std::size_t candidates = std::min<std::size_t>(coarse.size(), 4);

  std::vector<Pose> refined;
  for (std::size_t c = 0; c < candidates; ++c) {
    Pose pose = coarse[c];
    pose.cost = fine_cost(pose.centre, pose.rotation_deg);
    ++evaluations;
    double step_mm = grid_step / 2.0;
    double step_deg = search_rotation ? rotation_step_deg / 2.0 : 0.0;
    while (step_mm >= 0.004) {
      bool improved = true;
      int rounds = 0;
      while (improved && rounds++ < 50) {
        improved = false;
        const Eigen::Vector3d moves[6] = {{step_mm, 0, 0},  {-step_mm, 0, 0}, {0, step_mm, 0},
                                          {0, -step_mm, 0}, {0, 0, step_deg}, {0, 0, -step_deg}};
        for (const auto& move : moves) {
          if (move.z() == 0.0 && move.head<2>().isZero()) continue;
          const Eigen::Vector2d centre = pose.centre + move.head<2>();
          const double angle = pose.rotation_deg + move.z();
          const double cost = fine_cost(centre, angle);
          ++evaluations;
          if (cost < pose.cost - 1e-12) {
            pose = {centre, angle, cost};
            improved = true;
          }
        }
      }
      step_mm /= 2.0;
      step_deg /= 2.0;
    }
    pose.rotation_deg = normalised_degrees(pose.rotation_deg);
    refined.push_back(pose);
  }
  // Symmetric parts have several equally good rotations: take the least rotated of the (nearly) best.
  double best_cost = std::numeric_limits<double>::infinity();
  for (const auto& pose : refined) best_cost = std::min(best_cost, pose.cost);
  Pose chosen;
  for (const auto& pose : refined) {
    if (pose.cost > best_cost * 1.02 + 1e-4) continue;
    if (!std::isfinite(chosen.cost) || std::abs(pose.rotation_deg) < std::abs(chosen.rotation_deg) - 1e-6)
      chosen = pose;
  }
  return chosen;
}

// Every `stride`-th element (at most `limit` of them).
template <typename T>
std::vector<T> subsample(const std::vector<T>& values, std::size_t limit) {
  if (values.size() <= limit) return values;
  std::vector<T> kept;
  const double stride = static_cast<double>(values.size()) / limit;
  for (std::size_t i = 0; i < limit; ++i) kept.push_back(values[static_cast<std::size_t>(i * stride)]);
  return kept;
}

struct WeightedPoint {
  Eigen::Vector2d point;
  double weight = 1.0;
};

std::string percent(double fraction) {
  std::ostringstream text;
  text.setf(std::ios::fixed);
  text.precision(0);
  text << 100.0 * fraction << " %";
  return text.str();
}

std::string mm(double value) {
  std::ostringstream text;
  text.setf(std::ios::fixed);
  text.precision(2);
  text << value;
  return text.str();
}

}  // namespace

std::string ToolpathRegistrationOptions::check() const {
  if (!(cell_mm > 0.005 && cell_mm <= 2.0)) return "toolpath registration: cell_mm must be in (0.005, 2]";
  if (!(first_layer_height_mm > 0)) return "toolpath registration: first_layer_height_mm must be > 0";
  if (!(toolpath_top_mm >= 0)) return "toolpath registration: toolpath_top_mm must be >= 0";
  if (!(search_mm >= 0 && search_mm <= 100)) return "toolpath registration: search_mm must be in [0, 100]";
  if (!(coarse_rotation_step_deg > 0 && coarse_rotation_step_deg <= 90)) {
    return "toolpath registration: coarse_rotation_step_deg must be in (0, 90]";
  }
  if (!(inside_tolerance_mm >= 0) || !(covered_tolerance_mm >= 0))
    return "toolpath registration: tolerances must be >= 0";
  if (!(min_score >= 0 && min_score <= 1)) return "toolpath registration: min_score must be in [0, 1]";
  if (!(clip_mm > 0)) return "toolpath registration: clip_mm must be > 0";
  return {};
}

namespace {

// "model at (x, y) mm, rotation r deg; "
std::string placement_text(const Eigen::Vector2d& centre_mm, double rotation_deg) {
  std::string text = "model at (";
  text += mm(centre_mm.x());
  text += ", ";
  text += mm(centre_mm.y());
  text += ") mm, rotation ";
  text += mm(rotation_deg);
  text += " deg; ";
  return text;
}

}  // namespace

std::string ToolpathRegistration::brief() const {
  if (!valid) {
    std::string text = "no registration: ";
    text += message;
    return text;
  }
  std::string text = placement_text(centre_mm, rotation_deg);
  text += percent(inside_fraction);
  text += " of the extrusion inside the footprint, ";
  text += percent(covered_fraction);
  text += " of its outline printed";
  if (model_mismatch) text += ": the model does not match the G-code";
  return text;
}

ToolpathRegistration register_model_to_toolpaths(const Model& model,
                                                 const std::vector<std::array<Eigen::Vector2d, 2>>& segments,
                                                 const ToolpathRegistrationOptions& options) {
  if (const auto problem = options.check(); !problem.empty()) throw DataError(problem);
  ToolpathRegistration result;
  const Eigen::Vector2d pivot = unrotated_pivot(model, "register_model_to_toolpaths");
  const double cell = options.cell_mm;

  // Segment samples, evenly spaced along their length (so a sample stands for its length).
  double total_length = 0.0;
  Eigen::Vector2d low = Eigen::Vector2d::Constant(std::numeric_limits<double>::infinity());
  Eigen::Vector2d high = -low;
  for (const auto& [from, to] : segments) {
    if (!from.allFinite() || !to.allFinite()) throw DataError("register_model_to_toolpaths: a segment is not finite");
    total_length += (to - from).norm();
    low = low.cwiseMin(from).cwiseMin(to);
    high = high.cwiseMax(from).cwiseMax(to);
  }
  if (segments.empty() || total_length <= 0.0) {
    result.message = "no extrusion segments to register to";
    return result;
  }
  const double spacing = std::max(2.0 * cell, total_length / 40000.0);
  std::vector<WeightedPoint> segment_points;
  for (const auto& [from, to] : segments) {
    const double length = (to - from).norm();
    if (length <= 0.0) continue;
    const int count = std::max(1, static_cast<int>(std::ceil(length / spacing)));
    for (int i = 0; i < count; ++i) {
      segment_points.push_back({from + (to - from) * ((i + 0.5) / count), length / count});
    }
  }

  // The footprint in the model's frame (pivot at the origin): slices from the first layer's mid-height up to the
  // top of the toolpaths, at most 0.1 mm apart, united. (The layers above the first can be thinner: a sphere's
  // second 0.1 mm layer, over a 0.3 mm first one, is already far wider than the first.)
  const double bottom = model.placed_min_mm().z();
  const double top = model.placed_max_mm().z();
  std::vector<double> heights{bottom + options.first_layer_height_mm / 2.0};
  const double slice_spacing = std::min(0.1, options.first_layer_height_mm / 2.0);
  for (double z = heights.front() + slice_spacing; z < bottom + options.toolpath_top_mm - 1e-6; z += slice_spacing) {
    heights.push_back(z);
  }
  std::vector<std::vector<std::vector<Eigen::Vector2d>>> slices;
  Eigen::Vector2d model_low = Eigen::Vector2d::Constant(std::numeric_limits<double>::infinity());
  Eigen::Vector2d model_high = -model_low;
  for (const double z : heights) {
    if (z >= top) break;
    auto outlines = model.slice(z);
    for (auto& outline : outlines) {
      for (auto& point : outline) {
        point -= pivot;
        model_low = model_low.cwiseMin(point);
        model_high = model_high.cwiseMax(point);
      }
    }
    if (!outlines.empty()) slices.push_back(std::move(outlines));
  }
  if (slices.empty()) {
    result.message = "the model has no cross-section at the first layer's height";
    return result;
  }
  const double margin = options.clip_mm + 4.0 * cell;
  Field footprint_distance;
  footprint_distance.cell_mm = cell;
  footprint_distance.origin_mm = model_low - Eigen::Vector2d::Constant(margin);
  footprint_distance.outside = static_cast<float>(options.clip_mm);
  const double footprint_columns = std::ceil((model_high.x() - model_low.x() + 2 * margin) / cell) + 1;
  const double footprint_rows = std::ceil((model_high.y() - model_low.y() + 2 * margin) / cell) + 1;
  check_grid_size(footprint_columns, footprint_rows, "register_model_to_toolpaths: the model's footprint at cell_mm");
  const cv::Size model_size(static_cast<int>(footprint_columns), static_cast<int>(footprint_rows));
  cv::Mat1b footprint(model_size, static_cast<std::uint8_t>(0));
  constexpr int kShift = 8;  // sub-pixel vertex positions for the rasterisers
  const auto fixed_point = [&](const Field& field, const Eigen::Vector2d& point) {
    const cv::Point2d pixel = field.pixel_of(point);
    return cv::Point(static_cast<int>(std::lround(pixel.x * (1 << kShift))),
                     static_cast<int>(std::lround(pixel.y * (1 << kShift))));
  };
  for (const auto& outlines : slices) {
    std::vector<std::vector<cv::Point>> polygons;
    for (const auto& outline : outlines) {
      std::vector<cv::Point> polygon;
      for (const auto& point : outline) polygon.push_back(fixed_point(footprint_distance, point));
      if (polygon.size() >= 3) polygons.push_back(std::move(polygon));
    }
    cv::Mat1b layer(model_size, static_cast<std::uint8_t>(0));
    if (!polygons.empty())
      cv::fillPoly(layer, polygons, cv::Scalar(255), cv::LINE_8, kShift);  // even-odd: holes stay open
    footprint |= layer;
  }
  if (cv::countNonZero(footprint) == 0) {
    result.message = "the model's first-layer footprint is empty";
    return result;
  }
  cv::Mat1f distance;
  cv::distanceTransform(~footprint, distance, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  footprint_distance.values = cv::Mat1f(distance * cell);
  cv::Mat1f
      depth;  // inside the union, distance to its edge: outline points deeper than this are covered by another slice
  cv::distanceTransform(footprint, depth, cv::DIST_L2, cv::DIST_MASK_PRECISE);

  std::vector<Eigen::Vector2d> outline_points;
  for (const auto& outlines : slices) {
    for (const auto& outline : outlines) {
      const bool closed = outline.size() > 1 && (outline.front() - outline.back()).norm() < 1e-9;
      const std::size_t edges = outline.size() < 2 ? 0 : (closed ? outline.size() - 1 : outline.size());
      for (std::size_t i = 0; i < edges; ++i) {
        const Eigen::Vector2d from = outline[i];
        const Eigen::Vector2d to = outline[(i + 1) % outline.size()];
        const int count = std::max(1, static_cast<int>(std::ceil((to - from).norm() / (2.0 * cell))));
        for (int k = 0; k < count; ++k) {
          const Eigen::Vector2d point = from + (to - from) * ((k + 0.5) / count);
          const cv::Point2d pixel = footprint_distance.pixel_of(point);
          const int u = std::clamp(static_cast<int>(std::lround(pixel.x)), 0, depth.cols - 1);
          const int v = std::clamp(static_cast<int>(std::lround(pixel.y)), 0, depth.rows - 1);
          if (depth(v, u) <= 2.0f) outline_points.push_back(point);
        }
      }
    }
  }

  // Distance to the nearest extrusion, in bed coordinates.
  Field segment_distance;
  segment_distance.cell_mm = cell;
  segment_distance.origin_mm = low - Eigen::Vector2d::Constant(margin);
  segment_distance.outside = static_cast<float>(options.clip_mm);
  const double bed_columns = std::ceil((high.x() - low.x() + 2 * margin) / cell) + 1;
  const double bed_rows = std::ceil((high.y() - low.y() + 2 * margin) / cell) + 1;
  if (!(bed_columns * bed_rows <= 60e6)) {  // checked before the narrowing to int
    std::string message = "register_model_to_toolpaths: the segments span too large an area for cell_mm ";
    message += mm(cell);
    throw DataError(message);
  }
  const cv::Size bed_size(static_cast<int>(bed_columns), static_cast<int>(bed_rows));
  cv::Mat1b lines(bed_size, static_cast<std::uint8_t>(255));
  for (const auto& [from, to] : segments) {
    cv::line(lines, fixed_point(segment_distance, from), fixed_point(segment_distance, to), cv::Scalar(0), 1,
             cv::LINE_8, kShift);
  }
  cv::Mat1f line_distance;
  cv::distanceTransform(lines, line_distance, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  segment_distance.values = cv::Mat1f(line_distance * cell);

  const float clip = static_cast<float>(options.clip_mm);
  const auto cost_with = [&](const std::vector<Eigen::Vector2d>& outline, const std::vector<WeightedPoint>& points) {
    return [&, outline, points](const Eigen::Vector2d& centre, double angle) {
      const Eigen::Matrix2d r = rotation(angle);
      double outline_sum = 0.0;
      for (const auto& point : outline) outline_sum += std::min(clip, segment_distance.at(centre + r * point));
      double segment_sum = 0.0;
      double weight = 0.0;
      for (const auto& sample : points) {
        segment_sum += sample.weight * std::min(clip, footprint_distance.at(r.transpose() * (sample.point - centre)));
        weight += sample.weight;
      }
      return outline_sum / std::max<std::size_t>(outline.size(), 1) + segment_sum / std::max(weight, 1e-12);
    };
  };
  const auto coarse_cost = cost_with(subsample(outline_points, 1500), subsample(segment_points, 3000));
  const auto fine_cost = cost_with(outline_points, segment_points);

  const Eigen::Vector2d footprint_centre = 0.5 * (model_low + model_high);
  const Eigen::Vector2d segments_centre = 0.5 * (low + high);
  const auto initial_for_angle = [&](double angle) -> Eigen::Vector2d {
    return segments_centre - rotation(angle) * footprint_centre;
  };
  result.initial_centre_mm = initial_for_angle(0.0);
  const Pose pose = search_pose(result.initial_centre_mm, initial_for_angle, options.search_mm, options.search_rotation,
                                options.coarse_rotation_step_deg, coarse_cost, fine_cost, result.evaluations);

  result.valid = true;
  result.centre_mm = pose.centre;
  result.rotation_deg = pose.rotation_deg;
  result.mean_distance_mm = pose.cost;
  const Eigen::Matrix2d r = rotation(pose.rotation_deg);
  double inside = 0.0;
  double weight = 0.0;
  for (const auto& sample : segment_points) {
    if (footprint_distance.at(r.transpose() * (sample.point - pose.centre)) <= options.inside_tolerance_mm)
      inside += sample.weight;
    weight += sample.weight;
  }
  int covered = 0;
  for (const auto& point : outline_points) {
    if (segment_distance.at(pose.centre + r * point) <= options.covered_tolerance_mm) ++covered;
  }
  result.inside_fraction = weight > 0 ? inside / weight : 0.0;
  result.covered_fraction = outline_points.empty() ? 0.0 : static_cast<double>(covered) / outline_points.size();
  result.score = std::min(result.inside_fraction, result.covered_fraction);
  result.model_mismatch = result.score < options.min_score;
  if (result.model_mismatch) {
    result.message = "the model does not match the G-code: ";
    result.message += percent(result.inside_fraction);
    result.message += " of the extrusion lies inside its footprint and ";
    result.message += percent(result.covered_fraction);
    result.message += " of its outline is printed (at least ";
    result.message += percent(options.min_score);
    result.message += " expected)";
  }
  return result;
}

std::string HeightRegistrationOptions::check() const {
  if (!(model_cell_mm > 0.01 && model_cell_mm <= 5.0)) return "height registration: model_cell_mm must be in (0.01, 5]";
  if (!(z_printed_mm > 0)) return "height registration: z_printed_mm must be > 0";
  if (!(search_mm >= 0 && search_mm <= 100)) return "height registration: search_mm must be in [0, 100]";
  if (!(coarse_rotation_step_deg > 0 && coarse_rotation_step_deg <= 90)) {
    return "height registration: coarse_rotation_step_deg must be in (0, 90]";
  }
  if (!(agreement_tolerance_mm > 0)) return "height registration: agreement_tolerance_mm must be > 0";
  if (!(min_score >= 0 && min_score <= 1)) return "height registration: min_score must be in [0, 1]";
  if (!(clip_mm > 0)) return "height registration: clip_mm must be > 0";
  if (max_cells < 100) return "height registration: max_cells must be >= 100";
  return {};
}

std::string HeightRegistration::brief() const {
  if (!valid) {
    std::string text = "no registration: ";
    text += message;
    return text;
  }
  std::string text = placement_text(centre_mm, rotation_deg);
  text += percent(object_agreement);
  text += " of the measured part and ";
  text += percent(agreement);
  text += " of it with its margin agree with the model";
  if (model_mismatch) text += ": the model does not match the scan";
  return text;
}

HeightRegistration register_model_to_heights(const Model& model, const BedHeightMap& measured,
                                             const HeightRegistrationOptions& options) {
  if (const auto problem = options.check(); !problem.empty()) throw DataError(problem);
  HeightRegistration result;
  const Eigen::Vector2d pivot = unrotated_pivot(model, "register_model_to_heights");
  if (measured.height_mm.empty() || !(measured.cell_mm > 0)) {
    result.message = "the measured height map is empty";
    return result;
  }

  // The model's expected heights in its own frame (pivot at the origin), bed (0) where it has no material, with a
  // border of bed so the interpolation ramps down at the edges.
  const double cell = options.model_cell_mm;
  const Eigen::Vector3d placed_low = model.placed_min_mm();
  const Eigen::Vector3d placed_high = model.placed_max_mm();
  const double model_height = placed_high.z() - placed_low.z();
  // Samples half a cell off the bounding box: none falls exactly on a vertical wall of the model, where the
  // inside/outside answer of a ray depends on rounding (a bias of half a cell on one side only).
  const int border = 2;
  const double column_count = std::ceil((placed_high.x() - placed_low.x()) / cell) + 2 * border;
  const double row_count = std::ceil((placed_high.y() - placed_low.y()) / cell) + 2 * border;
  check_grid_size(column_count, row_count, "register_model_to_heights: the model's grid at model_cell_mm");
  const int columns = static_cast<int>(column_count);
  const int rows = static_cast<int>(row_count);
  const Eigen::Vector2d bed_origin = placed_low.head<2>() - Eigen::Vector2d::Constant((border - 0.5) * cell);
  cv::Mat1f expected = model.expected_heights(bed_origin, cell, columns, rows, placed_low.z() + options.z_printed_mm);
  cv::Mat1b material(expected.size(), static_cast<std::uint8_t>(0));
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      float& value = expected(row, column);
      if (std::isfinite(value)) {
        value -= static_cast<float>(placed_low.z());
        material(row, column) = value > 0.02f ? 255 : 0;
      } else {
        value = 0.0f;
      }
    }
  }
  if (cv::countNonZero(material) == 0) {
    result.message = "the model has no material on the grid";
    return result;
  }
  Field heights;
  heights.values = expected;
  heights.origin_mm = bed_origin - pivot;
  heights.cell_mm = cell;
  heights.outside = 0.0f;
  Field material_distance;
  material_distance.origin_mm = heights.origin_mm;
  material_distance.cell_mm = cell;
  cv::Mat1f distance;
  cv::distanceTransform(~material, distance, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  material_distance.values = cv::Mat1f(distance * cell);
  material_distance.outside = std::numeric_limits<float>::infinity();

  // Measured cells, and where the part stands out of the bed.
  const double stand_out = std::min(1.0, 0.5 * model_height);
  std::vector<Eigen::Vector3d> cells;
  Eigen::Vector2d measured_sum(0, 0);
  int measured_count = 0;
  for (int row = 0; row < measured.height_mm.rows; ++row) {
    for (int column = 0; column < measured.height_mm.cols; ++column) {
      const float value = measured.height_mm(row, column);
      if (!std::isfinite(value)) continue;
      const Eigen::Vector2d at = measured.origin_mm + Eigen::Vector2d(column, row) * measured.cell_mm;
      cells.emplace_back(at.x(), at.y(), value);
      if (value > stand_out) {
        measured_sum += at;
        ++measured_count;
      }
    }
  }
  if (measured_count == 0) {
    result.message = "nothing in the measured map stands out of the bed by ";
    result.message += mm(stand_out);
    result.message += " mm";
    return result;
  }
  Eigen::Vector2d model_sum(0, 0);
  int model_count = 0;
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      if (expected(row, column) > stand_out) {
        model_sum += heights.origin_mm + Eigen::Vector2d(column, row) * cell;
        ++model_count;
      }
    }
  }
  const Eigen::Vector2d measured_centroid = measured_sum / measured_count;
  const Eigen::Vector2d model_centroid =
      model_count > 0 ? Eigen::Vector2d(model_sum / model_count) : Eigen::Vector2d(0, 0);

  const double clip = options.clip_mm;
  const auto cost_with = [&](const std::vector<Eigen::Vector3d>& used) {
    return [&, used](const Eigen::Vector2d& centre, double angle) {
      const Eigen::Matrix2d r_t = rotation(angle).transpose();
      double sum = 0.0;
      for (const auto& sample : used) {
        const double e = heights.at(r_t * (sample.head<2>() - centre));
        sum += std::min(clip, std::abs(sample.z() - e));
      }
      return sum / std::max<std::size_t>(used.size(), 1);
    };
  };
  const auto coarse_cost = cost_with(subsample(cells, 6000));
  const auto fine_cost = cost_with(subsample(cells, static_cast<std::size_t>(options.max_cells)));
  const auto initial_for_angle = [&](double angle) -> Eigen::Vector2d {
    return measured_centroid - rotation(angle) * model_centroid;
  };
  result.initial_centre_mm = initial_for_angle(0.0);
  const Pose pose = search_pose(result.initial_centre_mm, initial_for_angle, options.search_mm, options.search_rotation,
                                options.coarse_rotation_step_deg, coarse_cost, fine_cost, result.evaluations);
  result.valid = true;
  result.centre_mm = pose.centre;
  result.rotation_deg = pose.rotation_deg;
  result.mean_abs_difference_mm = pose.cost;

  // Agreement, leaving out cells on steep edges (a measured cell there mixes the top and the bed).
  const Eigen::Matrix2d r_t = rotation(pose.rotation_deg).transpose();
  const double half = measured.cell_mm / 2.0;
  int near = 0, near_agree = 0, on_part = 0, on_part_agree = 0;
  for (const auto& sample : cells) {
    const Eigen::Vector2d at = r_t * (sample.head<2>() - pose.centre);
    const double to_material = material_distance.at(at);
    if (!(to_material <= 3.0)) continue;
    double lowest = std::numeric_limits<double>::infinity();
    double highest = -lowest;
    for (const auto& offset : {Eigen::Vector2d(-half, -half), Eigen::Vector2d(half, -half),
                               Eigen::Vector2d(-half, half), Eigen::Vector2d(half, half), Eigen::Vector2d(0, 0)}) {
      const double e = heights.at(r_t * (sample.head<2>() + offset - pose.centre));
      lowest = std::min(lowest, e);
      highest = std::max(highest, e);
    }
    if (highest - lowest > options.agreement_tolerance_mm) continue;
    const bool agrees = std::abs(sample.z() - heights.at(at)) <= options.agreement_tolerance_mm;
    ++near;
    near_agree += agrees ? 1 : 0;
    if (to_material < 1e-3) {
      ++on_part;
      on_part_agree += agrees ? 1 : 0;
    }
  }
  result.agreement = near > 0 ? static_cast<double>(near_agree) / near : 0.0;
  result.object_agreement = on_part > 0 ? static_cast<double>(on_part_agree) / on_part : 0.0;
  result.score = std::min(result.agreement, result.object_agreement);
  result.model_mismatch = result.score < options.min_score;
  if (result.model_mismatch) {
    result.message = "the model does not match the scan: ";
    result.message += percent(result.object_agreement);
    result.message += " of the measured cells on the part agree within ";
    result.message += mm(options.agreement_tolerance_mm);
    result.message += " mm (at least ";
    result.message += percent(options.min_score);
    result.message += " expected)";
  }
  return result;
}

}  // namespace layerscan::inspect
