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

namespace {

constexpr int kShift = 8;  // sub-pixel vertex positions for the rasterisers

cv::Point fixed_point(const Field& field, const Eigen::Vector2d& point) {
  const cv::Point2d pixel = field.pixel_of(point);
  return cv::Point(static_cast<int>(std::lround(pixel.x * (1 << kShift))),
                   static_cast<int>(std::lround(pixel.y * (1 << kShift))));
}

using Segments = std::vector<std::array<Eigen::Vector2d, 2>>;

// The extrusion as samples evenly spaced along its length (so a sample stands for its length), and its bounds.
struct SegmentSamples {
  std::vector<WeightedPoint> points;
  Eigen::Vector2d low = Eigen::Vector2d::Constant(std::numeric_limits<double>::infinity());
  Eigen::Vector2d high = -low;
  double total_length = 0.0;
};

SegmentSamples sample_segments(const Segments& segments, double cell) {
  SegmentSamples samples;
  for (const auto& [from, to] : segments) {
    if (!from.allFinite() || !to.allFinite()) throw DataError("register_model_to_toolpaths: a segment is not finite");
    samples.total_length += (to - from).norm();
    samples.low = samples.low.cwiseMin(from).cwiseMin(to);
    samples.high = samples.high.cwiseMax(from).cwiseMax(to);
  }
  if (segments.empty() || samples.total_length <= 0.0) return samples;
  const double spacing = std::max(2.0 * cell, samples.total_length / 40000.0);
  for (const auto& [from, to] : segments) {
    const double length = (to - from).norm();
    if (length <= 0.0) continue;
    const int count = std::max(1, static_cast<int>(std::ceil(length / spacing)));
    for (int i = 0; i < count; ++i) {
      samples.points.push_back({from + (to - from) * ((i + 0.5) / count), length / count});
    }
  }
  return samples;
}

// The model's outlines in its own frame (pivot at the origin), per slice height, and their bounds.
struct FootprintSlices {
  std::vector<std::vector<std::vector<Eigen::Vector2d>>> slices;
  Eigen::Vector2d low = Eigen::Vector2d::Constant(std::numeric_limits<double>::infinity());
  Eigen::Vector2d high = -low;
};

// Slices from the first layer's mid-height up to the top of the toolpaths, at most 0.1 mm apart. (The layers above
// the first can be thinner: a sphere's second 0.1 mm layer, over a 0.3 mm first one, is already far wider than the
// first.)
FootprintSlices slice_footprint(const Model& model, const Eigen::Vector2d& pivot,
                                const ToolpathRegistrationOptions& options) {
  const double bottom = model.placed_min_mm().z();
  const double top = model.placed_max_mm().z();
  std::vector<double> heights{bottom + options.first_layer_height_mm / 2.0};
  const double slice_spacing = std::min(0.1, options.first_layer_height_mm / 2.0);
  for (double z = heights.front() + slice_spacing; z < bottom + options.toolpath_top_mm - 1e-6; z += slice_spacing) {
    heights.push_back(z);
  }
  FootprintSlices footprint;
  for (const double z : heights) {
    if (z >= top) break;
    auto outlines = model.slice(z);
    for (auto& outline : outlines) {
      for (auto& point : outline) {
        point -= pivot;
        footprint.low = footprint.low.cwiseMin(point);
        footprint.high = footprint.high.cwiseMax(point);
      }
    }
    if (!outlines.empty()) footprint.slices.push_back(std::move(outlines));
  }
  return footprint;
}

// The union of the slices as a raster: `distance` outside it to its edge (mm, clipped beyond the raster), `depth`
// inside it to its edge (pixels). Empty `footprint_pixels` when nothing was filled.
struct FootprintRaster {
  Field distance;
  cv::Mat1f depth;
  int footprint_pixels = 0;
};

FootprintRaster rasterise_footprint(const FootprintSlices& footprint, const ToolpathRegistrationOptions& options) {
  const double cell = options.cell_mm;
  const double margin = options.clip_mm + 4.0 * cell;
  FootprintRaster raster;
  raster.distance.cell_mm = cell;
  raster.distance.origin_mm = footprint.low - Eigen::Vector2d::Constant(margin);
  raster.distance.outside = static_cast<float>(options.clip_mm);
  const double columns = std::ceil((footprint.high.x() - footprint.low.x() + 2 * margin) / cell) + 1;
  const double rows = std::ceil((footprint.high.y() - footprint.low.y() + 2 * margin) / cell) + 1;
  check_grid_size(columns, rows, "register_model_to_toolpaths: the model's footprint at cell_mm");
  const cv::Size size(static_cast<int>(columns), static_cast<int>(rows));
  cv::Mat1b filled(size, static_cast<std::uint8_t>(0));
  for (const auto& outlines : footprint.slices) {
    std::vector<std::vector<cv::Point>> polygons;
    for (const auto& outline : outlines) {
      std::vector<cv::Point> polygon;
      for (const auto& point : outline) polygon.push_back(fixed_point(raster.distance, point));
      if (polygon.size() >= 3) polygons.push_back(std::move(polygon));
    }
    cv::Mat1b layer(size, static_cast<std::uint8_t>(0));
    if (!polygons.empty())
      cv::fillPoly(layer, polygons, cv::Scalar(255), cv::LINE_8, kShift);  // even-odd: holes stay open
    filled |= layer;
  }
  raster.footprint_pixels = cv::countNonZero(filled);
  if (raster.footprint_pixels == 0) return raster;
  cv::Mat1f distance;
  cv::distanceTransform(~filled, distance, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  raster.distance.values = cv::Mat1f(distance * cell);
  // Inside the union, distance to its edge: outline points deeper than this are covered by another slice.
  cv::distanceTransform(filled, raster.depth, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  return raster;
}

// Points along the slices' outlines, 2 cells apart, leaving out those deep inside the union (another slice's
// material covers them).
std::vector<Eigen::Vector2d> outline_samples(const FootprintSlices& footprint, const FootprintRaster& raster,
                                             double cell) {
  std::vector<Eigen::Vector2d> points;
  for (const auto& outlines : footprint.slices) {
    for (const auto& outline : outlines) {
      const bool closed = outline.size() > 1 && (outline.front() - outline.back()).norm() < 1e-9;
      const std::size_t edges = outline.size() < 2 ? 0 : (closed ? outline.size() - 1 : outline.size());
      for (std::size_t i = 0; i < edges; ++i) {
        const Eigen::Vector2d from = outline[i];
        const Eigen::Vector2d to = outline[(i + 1) % outline.size()];
        const int count = std::max(1, static_cast<int>(std::ceil((to - from).norm() / (2.0 * cell))));
        for (int k = 0; k < count; ++k) {
          const Eigen::Vector2d point = from + (to - from) * ((k + 0.5) / count);
          const cv::Point2d pixel = raster.distance.pixel_of(point);
          const int u = std::clamp(static_cast<int>(std::lround(pixel.x)), 0, raster.depth.cols - 1);
          const int v = std::clamp(static_cast<int>(std::lround(pixel.y)), 0, raster.depth.rows - 1);
          if (raster.depth(v, u) <= 2.0f) points.push_back(point);
        }
      }
    }
  }
  return points;
}

// Distance to the nearest extrusion, in bed coordinates.
Field segment_distance_field(const Segments& segments, const SegmentSamples& samples,
                             const ToolpathRegistrationOptions& options) {
  const double cell = options.cell_mm;
  const double margin = options.clip_mm + 4.0 * cell;
  Field field;
  field.cell_mm = cell;
  field.origin_mm = samples.low - Eigen::Vector2d::Constant(margin);
  field.outside = static_cast<float>(options.clip_mm);
  const double columns = std::ceil((samples.high.x() - samples.low.x() + 2 * margin) / cell) + 1;
  const double rows = std::ceil((samples.high.y() - samples.low.y() + 2 * margin) / cell) + 1;
  if (!(columns * rows <= 60e6)) {  // checked before the narrowing to int
    std::string message = "register_model_to_toolpaths: the segments span too large an area for cell_mm ";
    message += mm(cell);
    throw DataError(message);
  }
  const cv::Size size(static_cast<int>(columns), static_cast<int>(rows));
  cv::Mat1b lines(size, static_cast<std::uint8_t>(255));
  for (const auto& [from, to] : segments) {
    cv::line(lines, fixed_point(field, from), fixed_point(field, to), cv::Scalar(0), 1, cv::LINE_8, kShift);
  }
  cv::Mat1f line_distance;
  cv::distanceTransform(lines, line_distance, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  field.values = cv::Mat1f(line_distance * cell);
  return field;
}

// The cost of a placement: the mean clipped distance of the outline points to the extrusion plus that of the
// extrusion samples (weighted by length) to the footprint.
struct ToolpathCost {
  const Field& footprint_distance;
  const Field& segment_distance;
  std::vector<Eigen::Vector2d> outline;
  std::vector<WeightedPoint> points;
  float clip;

  double operator()(const Eigen::Vector2d& centre, double angle) const {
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
  }
};

// Fills in how well the placement in `result` fits: the shares inside and covered, the score and its verdict.
void score_toolpath_fit(const std::vector<WeightedPoint>& segment_points,
                        const std::vector<Eigen::Vector2d>& outline_points, const Field& footprint_distance,
                        const Field& segment_distance, const ToolpathRegistrationOptions& options,
                        ToolpathRegistration& result) {
  const Eigen::Matrix2d r = rotation(result.rotation_deg);
  double inside = 0.0;
  double weight = 0.0;
  for (const auto& sample : segment_points) {
    if (footprint_distance.at(r.transpose() * (sample.point - result.centre_mm)) <= options.inside_tolerance_mm)
      inside += sample.weight;
    weight += sample.weight;
  }
  int covered = 0;
  for (const auto& point : outline_points) {
    if (segment_distance.at(result.centre_mm + r * point) <= options.covered_tolerance_mm) ++covered;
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
}

}  // namespace

ToolpathRegistration register_model_to_toolpaths(const Model& model, const Segments& segments,
                                                 const ToolpathRegistrationOptions& options) {
  if (const auto problem = options.check(); !problem.empty()) throw DataError(problem);
  ToolpathRegistration result;
  const Eigen::Vector2d pivot = unrotated_pivot(model, "register_model_to_toolpaths");
  const SegmentSamples samples = sample_segments(segments, options.cell_mm);
  if (segments.empty() || samples.total_length <= 0.0) {
    result.message = "no extrusion segments to register to";
    return result;
  }
  const FootprintSlices footprint = slice_footprint(model, pivot, options);
  if (footprint.slices.empty()) {
    result.message = "the model has no cross-section at the first layer's height";
    return result;
  }
  const FootprintRaster raster = rasterise_footprint(footprint, options);
  if (raster.footprint_pixels == 0) {
    result.message = "the model's first-layer footprint is empty";
    return result;
  }
  const std::vector<Eigen::Vector2d> outline_points = outline_samples(footprint, raster, options.cell_mm);
  const Field segment_distance = segment_distance_field(segments, samples, options);

  const float clip = static_cast<float>(options.clip_mm);
  const ToolpathCost coarse_cost{raster.distance, segment_distance, subsample(outline_points, 1500),
                                 subsample(samples.points, 3000), clip};
  const ToolpathCost fine_cost{raster.distance, segment_distance, outline_points, samples.points, clip};
  const Eigen::Vector2d footprint_centre = 0.5 * (footprint.low + footprint.high);
  const Eigen::Vector2d segments_centre = 0.5 * (samples.low + samples.high);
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
  score_toolpath_fit(samples.points, outline_points, raster.distance, segment_distance, options, result);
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

namespace {

// The model's expected heights in its own frame (pivot at the origin), bed (0) where it has no material, with a
// border of bed so the interpolation ramps down at the edges; and the distance to its material.
struct ModelHeights {
  Field heights;
  Field material_distance;
  double model_height_mm = 0.0;
  bool has_material = false;
};

ModelHeights model_heights(const Model& model, const Eigen::Vector2d& pivot, const HeightRegistrationOptions& options) {
  const double cell = options.model_cell_mm;
  const Eigen::Vector3d placed_low = model.placed_min_mm();
  const Eigen::Vector3d placed_high = model.placed_max_mm();
  ModelHeights result;
  result.model_height_mm = placed_high.z() - placed_low.z();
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
  result.has_material = cv::countNonZero(material) > 0;
  if (!result.has_material) return result;
  result.heights.values = expected;
  result.heights.origin_mm = bed_origin - pivot;
  result.heights.cell_mm = cell;
  result.heights.outside = 0.0f;
  result.material_distance.origin_mm = result.heights.origin_mm;
  result.material_distance.cell_mm = cell;
  cv::Mat1f distance;
  cv::distanceTransform(~material, distance, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  result.material_distance.values = cv::Mat1f(distance * cell);
  result.material_distance.outside = std::numeric_limits<float>::infinity();
  return result;
}

// The measured cells (x, y, height), and the centroid of those standing out of the bed by `stand_out` (count 0:
// none does).
struct MeasuredCells {
  std::vector<Eigen::Vector3d> cells;
  Eigen::Vector2d standing_centroid{0, 0};
  int standing_count = 0;
  int sunken_count = 0;  // cells as far below the bed: what a camera image flipped left to right reads
};

MeasuredCells measured_cells(const BedHeightMap& measured, double stand_out) {
  MeasuredCells result;
  Eigen::Vector2d sum(0, 0);
  for (int row = 0; row < measured.height_mm.rows; ++row) {
    for (int column = 0; column < measured.height_mm.cols; ++column) {
      const float value = measured.height_mm(row, column);
      if (!std::isfinite(value)) continue;
      const Eigen::Vector2d at = measured.origin_mm + Eigen::Vector2d(column, row) * measured.cell_mm;
      result.cells.emplace_back(at.x(), at.y(), value);
      if (value > stand_out) {
        sum += at;
        ++result.standing_count;
      }
      if (value < -stand_out) ++result.sunken_count;
    }
  }
  if (result.standing_count > 0) result.standing_centroid = sum / result.standing_count;
  return result;
}

// The centroid of the model's cells above `stand_out`, in its own frame (the origin when there are none).
Eigen::Vector2d model_centroid(const Field& heights, double stand_out) {
  Eigen::Vector2d sum(0, 0);
  int count = 0;
  for (int row = 0; row < heights.values.rows; ++row) {
    for (int column = 0; column < heights.values.cols; ++column) {
      if (heights.values(row, column) > stand_out) {
        sum += heights.origin_mm + Eigen::Vector2d(column, row) * heights.cell_mm;
        ++count;
      }
    }
  }
  return count > 0 ? Eigen::Vector2d(sum / count) : Eigen::Vector2d(0, 0);
}

// The cost of a placement: the mean clipped |measured - expected| over the cells used.
struct HeightCost {
  const Field& heights;
  std::vector<Eigen::Vector3d> used;
  double clip;

  double operator()(const Eigen::Vector2d& centre, double angle) const {
    const Eigen::Matrix2d r_t = rotation(angle).transpose();
    double sum = 0.0;
    for (const auto& sample : used) {
      const double e = heights.at(r_t * (sample.head<2>() - centre));
      sum += std::min(clip, std::abs(sample.z() - e));
    }
    return sum / std::max<std::size_t>(used.size(), 1);
  }
};

// Fills in how well the placement in `result` agrees, leaving out cells on steep edges (a measured cell there mixes
// the top and the bed): the agreements, the score and its verdict.
void score_height_fit(const std::vector<Eigen::Vector3d>& cells, const ModelHeights& model, double measured_cell_mm,
                      const HeightRegistrationOptions& options, HeightRegistration& result) {
  const Eigen::Matrix2d r_t = rotation(result.rotation_deg).transpose();
  const double half = measured_cell_mm / 2.0;
  int near = 0, near_agree = 0, on_part = 0, on_part_agree = 0;
  for (const auto& sample : cells) {
    const Eigen::Vector2d at = r_t * (sample.head<2>() - result.centre_mm);
    const double to_material = model.material_distance.at(at);
    if (!(to_material <= 3.0)) continue;
    double lowest = std::numeric_limits<double>::infinity();
    double highest = -lowest;
    for (const auto& offset : {Eigen::Vector2d(-half, -half), Eigen::Vector2d(half, -half),
                               Eigen::Vector2d(-half, half), Eigen::Vector2d(half, half), Eigen::Vector2d(0, 0)}) {
      const double e = model.heights.at(r_t * (sample.head<2>() + offset - result.centre_mm));
      lowest = std::min(lowest, e);
      highest = std::max(highest, e);
    }
    if (highest - lowest > options.agreement_tolerance_mm) continue;
    const bool agrees = std::abs(sample.z() - model.heights.at(at)) <= options.agreement_tolerance_mm;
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
}

}  // namespace

HeightRegistration register_model_to_heights(const Model& model, const BedHeightMap& measured,
                                             const HeightRegistrationOptions& options) {
  if (const auto problem = options.check(); !problem.empty()) throw DataError(problem);
  HeightRegistration result;
  const Eigen::Vector2d pivot = unrotated_pivot(model, "register_model_to_heights");
  if (measured.height_mm.empty() || !(measured.cell_mm > 0)) {
    result.message = "the measured height map is empty";
    return result;
  }
  const ModelHeights expected = model_heights(model, pivot, options);
  if (!expected.has_material) {
    result.message = "the model has no material on the grid";
    return result;
  }
  const double stand_out = std::min(1.0, 0.5 * expected.model_height_mm);
  const MeasuredCells cells = measured_cells(measured, stand_out);
  if (cells.standing_count == 0) {
    result.message = "nothing in the measured map stands out of the bed by ";
    result.message += mm(stand_out);
    result.message += " mm";
    // Enough cells to be no noise: the line moved the wrong way as the surface rose.
    if (static_cast<std::size_t>(cells.sunken_count) >= std::max<std::size_t>(25, cells.cells.size() / 100)) {
      result.message += ", but ";
      result.message += std::to_string(cells.sunken_count);
      result.message +=
          " cells read as far below it: is the camera image flipped left to right (set "
          "camera.mount.mirrored the other way in the scanner profile)?";
    }
    return result;
  }
  const Eigen::Vector2d centroid = model_centroid(expected.heights, stand_out);

  const HeightCost coarse_cost{expected.heights, subsample(cells.cells, 6000), options.clip_mm};
  const HeightCost fine_cost{expected.heights, subsample(cells.cells, static_cast<std::size_t>(options.max_cells)),
                             options.clip_mm};
  const auto initial_for_angle = [&](double angle) -> Eigen::Vector2d {
    return cells.standing_centroid - rotation(angle) * centroid;
  };
  result.initial_centre_mm = initial_for_angle(0.0);
  const Pose pose = search_pose(result.initial_centre_mm, initial_for_angle, options.search_mm, options.search_rotation,
                                options.coarse_rotation_step_deg, coarse_cost, fine_cost, result.evaluations);
  result.valid = true;
  result.centre_mm = pose.centre;
  result.rotation_deg = pose.rotation_deg;
  result.mean_abs_difference_mm = pose.cost;
  score_height_fit(cells.cells, expected, measured.cell_mm, options, result);
  return result;
}

}  // namespace layerscan::inspect
