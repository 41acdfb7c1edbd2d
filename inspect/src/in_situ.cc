#include "layerscan/inspect/in_situ.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "layerscan/common/check.h"
#include "layerscan/common/error.h"
#include "layerscan/inspect/height_map.h"
#include "layerscan/inspect/levels.h"
#include "layerscan/inspect/line_filter.h"
#include "layerscan/inspect/model.h"

namespace layerscan::inspect {
namespace {

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

double median_of(std::vector<double> values) {
  if (values.empty()) return std::numeric_limits<double>::quiet_NaN();
  const auto middle = values.begin() + static_cast<std::ptrdiff_t>(values.size() / 2);
  std::nth_element(values.begin(), middle, values.end());
  return *middle;
}

// Least-squares plane z = a + b x + c y through the selected points.
Eigen::Vector3d fit_plane(const std::vector<Eigen::Vector3d>& points, const std::vector<bool>& use) {
  Eigen::Matrix3d normal = Eigen::Matrix3d::Zero();
  Eigen::Vector3d right = Eigen::Vector3d::Zero();
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!use[i]) continue;
    const Eigen::Vector3d row(1.0, points[i].x(), points[i].y());
    normal += row * row.transpose();
    right += row * points[i].z();
  }
  return normal.ldlt().solve(right);
}

}  // namespace

std::string InSituScanner::check() const {
  if (auto problem = triangulator.camera.check(); !problem.empty()) return problem;
  if (auto problem = extraction.check(); !problem.empty()) return problem;
  if (median_rows < 1 || median_rows % 2 == 0) return "in-situ scanner: median_rows must be odd and >= 1";
  if (!(max_height_mm > min_height_mm)) return "in-situ scanner: max_height_mm must exceed min_height_mm";
  return {};
}

InSituScanner InSituScanner::from_profile(const ScannerProfile& profile) {
  InSituScanner scanner;
  scanner.triangulator =
      triangulator_from_reverse_geometry(profile.geometry, profile.camera.width_px, profile.camera.height_px,
                                         profile.camera.cx_px, profile.camera.cy_px, profile.camera.cx_px);
  scanner.triangulator.camera.distortion = profile.camera.distortion;
  scanner.mount = profile.mount;
  scanner.extraction = profile.extraction;
  scanner.median_rows = profile.filter.scan_median_rows;
  return scanner;
}

std::vector<Eigen::Vector2d> line_pixels(const cv::Mat& frame, const InSituScanner& scanner) {
  const CameraIntrinsics& camera = scanner.triangulator.camera;
  if (frame.empty()) throw DataError("in-situ scan: empty frame");
  if (frame.cols != camera.width_px || frame.rows != camera.height_px) {
    throw DataError("in-situ scan: frame is " + std::to_string(frame.cols) + "x" + std::to_string(frame.rows) +
                    ", the profile's camera is " + std::to_string(camera.width_px) + "x" +
                    std::to_string(camera.height_px));
  }
  if (const std::string problem = scanner.mount.check(); !problem.empty()) throw ConfigError(problem);
  const LaserLine line = extract_laser_line(frame, scanner.extraction);
  const Profile columns = smooth_median(to_profile(line), scanner.median_rows);
  std::vector<Eigen::Vector2d> pixels;
  pixels.reserve(static_cast<std::size_t>(frame.rows));
  for (int row = 0; row < frame.rows; ++row) {
    const auto& column = columns[static_cast<std::size_t>(row)];
    if (column) pixels.emplace_back(scanner.mount.unmirrored_column_px(*column, frame.cols), row);
  }
  return pixels;
}

void InSituScanner::apply(const Calibration& calibration) {
  if (calibration.camera) triangulator.camera = *calibration.camera;
  if (calibration.laser_plane) triangulator.plane = *calibration.laser_plane;
}

FramePoints frame_points(const cv::Mat& frame, const ScanPose& pose, const InSituScanner& scanner) {
  const std::vector<Eigen::Vector2d> pixels = line_pixels(frame, scanner);
  const Eigen::Isometry3d bed_from_camera = scanner.mount.bed_from_camera(pose.camera_in_bed_mm());
  FramePoints result;
  result.rows = frame.rows;
  result.rows_with_line = static_cast<int>(pixels.size());
  result.points_mm.reserve(pixels.size());
  for (const Eigen::Vector2d& pixel : pixels) {
    const auto point = scanner.triangulator.point_in_camera(pixel.x(), pixel.y());
    if (!point || point->z() <= 0.0) {
      ++result.rows_rejected;
      continue;
    }
    const Eigen::Vector3d bed = bed_from_camera * *point;
    if (!(bed.z() >= scanner.min_height_mm && bed.z() <= scanner.max_height_mm)) {
      ++result.rows_rejected;
      continue;
    }
    result.points_mm.push_back(bed);
  }
  return result;
}

GridGeometry GridLattice::grid_for(const Eigen::Vector2d& min_mm, const Eigen::Vector2d& max_mm, int& rows,
                                   int& columns) const {
  LAYERSCAN_CHECK(cell_mm > 0, "grid lattice: cell_mm must be > 0 (the profile reader checks it)");
  const double first_x = std::floor(min_mm.x() / cell_mm);
  const double first_y = std::floor(min_mm.y() / cell_mm);
  const double column_count = std::max(1.0, std::ceil(max_mm.x() / cell_mm) - first_x + 1);
  const double row_count = std::max(1.0, std::ceil(max_mm.y() / cell_mm) - first_y + 1);
  check_grid_size(column_count, row_count, "grid lattice at cell_mm " + std::to_string(cell_mm));
  columns = static_cast<int>(column_count);
  rows = static_cast<int>(row_count);
  GridGeometry grid;
  grid.origin_mm = Eigen::Vector2d(first_x, first_y) * cell_mm;
  grid.cell_mm = cell_mm;
  return grid;
}

// ---------------------------------------------------------------------------------------------------------------

BedReference BedReference::fit(const std::vector<Eigen::Vector3d>& points_mm, double map_cell_mm) {
  if (points_mm.size() < 100) {
    throw DataError("reference scan: only " + std::to_string(points_mm.size()) +
                    " bed points were measured (at least 100 are needed); is the laser line visible on the bed?");
  }
  LAYERSCAN_CHECK(map_cell_mm > 0, "reference scan: map_cell_mm must be > 0");
  BedReference reference;
  std::vector<bool> use(points_mm.size(), true);
  Eigen::Vector3d plane = fit_plane(points_mm, use);
  double spread = 0.0;
  for (int iteration = 0; iteration < 4; ++iteration) {
    std::vector<double> residuals(points_mm.size());
    for (std::size_t i = 0; i < points_mm.size(); ++i) {
      residuals[i] = points_mm[i].z() - (plane[0] + plane[1] * points_mm[i].x() + plane[2] * points_mm[i].y());
    }
    std::vector<double> absolute(residuals.size());
    std::transform(residuals.begin(), residuals.end(), absolute.begin(), [](double r) { return std::abs(r); });
    spread = 1.4826 * median_of(absolute);
    const double limit = 3.0 * spread + 0.02;
    std::size_t kept = 0;
    for (std::size_t i = 0; i < residuals.size(); ++i) {
      use[i] = std::abs(residuals[i]) <= limit;
      kept += use[i] ? 1 : 0;
    }
    if (kept < 50) break;
    plane = fit_plane(points_mm, use);
  }
  if (spread > 1.0) {
    std::ostringstream message;
    message << "reference scan: the bed points do not lie on a plane (robust spread " << spread
            << " mm); was something on the bed?";
    throw DataError(message.str());
  }
  reference.valid_ = true;
  reference.plane_ = plane;
  reference.spread_mm_ = spread;
  reference.point_count_ = points_mm.size();

  // Coarse correction map: the median residual per cell, for beds that are not quite planar.
  Eigen::Vector2d low(std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity());
  Eigen::Vector2d high = -low;
  for (const auto& p : points_mm) {
    low = low.cwiseMin(p.head<2>());
    high = high.cwiseMax(p.head<2>());
  }
  reference.map_cell_mm_ = map_cell_mm;
  reference.map_origin_mm_ = (low / map_cell_mm).array().floor().matrix() * map_cell_mm;
  const double column_count = std::ceil((high.x() - reference.map_origin_mm_.x()) / map_cell_mm) + 1;
  const double row_count = std::ceil((high.y() - reference.map_origin_mm_.y()) / map_cell_mm) + 1;
  check_grid_size(column_count, row_count, "bed reference map at cell_mm " + std::to_string(map_cell_mm));
  const int columns = static_cast<int>(column_count);
  const int rows = static_cast<int>(row_count);
  std::vector<std::vector<double>> residuals(static_cast<std::size_t>(rows) * static_cast<std::size_t>(columns));
  for (std::size_t i = 0; i < points_mm.size(); ++i) {
    if (!use[i]) continue;
    const auto& p = points_mm[i];
    const int column = static_cast<int>((p.x() - reference.map_origin_mm_.x()) / map_cell_mm);
    const int row = static_cast<int>((p.y() - reference.map_origin_mm_.y()) / map_cell_mm);
    if (row < 0 || column < 0 || row >= rows || column >= columns) continue;
    residuals[static_cast<std::size_t>(row) * columns + column].push_back(
        p.z() - (plane[0] + plane[1] * p.x() + plane[2] * p.y()));
  }
  reference.correction_mm_ = cv::Mat1f(rows, columns, kNaN);
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      auto& values = residuals[static_cast<std::size_t>(row) * columns + column];
      if (values.size() >= 5) reference.correction_mm_(row, column) = static_cast<float>(median_of(values));
    }
  }
  return reference;
}

double BedReference::height_at(double x_mm, double y_mm) const {
  if (!valid_) return 0.0;
  double height = plane_[0] + plane_[1] * x_mm + plane_[2] * y_mm;
  const int column = static_cast<int>(std::floor((x_mm - map_origin_mm_.x()) / map_cell_mm_));
  const int row = static_cast<int>(std::floor((y_mm - map_origin_mm_.y()) / map_cell_mm_));
  if (row >= 0 && column >= 0 && row < correction_mm_.rows && column < correction_mm_.cols) {
    const float correction = correction_mm_(row, column);
    if (std::isfinite(correction)) height += correction;
  }
  return height;
}

double BedReference::tilt_mm_per_100mm() const { return 100.0 * std::hypot(plane_[1], plane_[2]); }

std::string BedReference::brief() const {
  if (!valid_) return "no reference";
  std::ostringstream text;
  text.precision(3);
  text << std::fixed << point_count_ << " bed points, plane at " << plane_[0] << " mm, tilt " << tilt_mm_per_100mm()
       << " mm/100 mm, spread " << spread_mm_ << " mm";
  return text.str();
}

nlohmann::json BedReference::to_json() const {
  nlohmann::json values = nlohmann::json::array();
  for (int row = 0; row < correction_mm_.rows; ++row) {
    for (int column = 0; column < correction_mm_.cols; ++column) {
      const float value = correction_mm_(row, column);
      values.push_back(std::isfinite(value) ? nlohmann::json(std::round(value * 1e5) / 1e5) : nlohmann::json());
    }
  }
  return {{"format", "layerscan-bed-reference-1"},
          {"plane", {plane_[0], plane_[1], plane_[2]}},
          {"spread_mm", spread_mm_},
          {"points", point_count_},
          {"map",
           {{"origin_mm", {map_origin_mm_.x(), map_origin_mm_.y()}},
            {"cell_mm", map_cell_mm_},
            {"rows", correction_mm_.rows},
            {"columns", correction_mm_.cols},
            {"correction_mm", values}}}};
}

BedReference BedReference::from_json(const nlohmann::json& json, const std::string& origin) {
  try {
    if (json.value("format", std::string()) != "layerscan-bed-reference-1") {
      throw DataError(origin + ": not a layerscan bed reference (field \"format\")");
    }
    BedReference reference;
    const auto& plane = json.at("plane");
    reference.plane_ = Eigen::Vector3d(plane.at(0).get<double>(), plane.at(1).get<double>(), plane.at(2).get<double>());
    reference.spread_mm_ = json.at("spread_mm").get<double>();
    reference.point_count_ = json.at("points").get<std::size_t>();
    const auto& map = json.at("map");
    reference.map_origin_mm_ =
        Eigen::Vector2d(map.at("origin_mm").at(0).get<double>(), map.at("origin_mm").at(1).get<double>());
    reference.map_cell_mm_ = map.at("cell_mm").get<double>();
    const int rows = map.at("rows").get<int>();
    const int columns = map.at("columns").get<int>();
    const auto& values = map.at("correction_mm");
    if (rows < 0 || columns < 0 || !(reference.map_cell_mm_ > 0) ||
        values.size() != static_cast<std::size_t>(rows) * static_cast<std::size_t>(columns)) {
      throw DataError(origin + ": field \"map\" is inconsistent (rows x columns != values, or cell_mm <= 0)");
    }
    reference.correction_mm_ = cv::Mat1f(rows, columns, kNaN);
    for (int i = 0; i < rows * columns; ++i) {
      if (!values[static_cast<std::size_t>(i)].is_null()) {
        reference.correction_mm_(i / columns, i % columns) = values[static_cast<std::size_t>(i)].get<float>();
      }
    }
    reference.valid_ = true;
    return reference;
  } catch (const nlohmann::json::exception& error) {
    throw DataError(origin + ": bad bed reference: " + error.what());
  }
}

// ---------------------------------------------------------------------------------------------------------------

SurfaceSampler::SurfaceSampler(const GridGeometry& grid, int rows, int columns, double step_mm, BedAxis scan_axis,
                               double edge_mm)
    : grid_(grid), rows_(rows), columns_(columns), step_mm_(step_mm), scan_axis_(scan_axis), edge_mm_(edge_mm) {
  if (rows <= 0 || columns <= 0 || !(grid.cell_mm > 0) || !(step_mm > 0) || !(edge_mm > 0)) {
    throw DataError("surface sampler: bad grid, step or edge height");
  }
  lines_.resize(static_cast<std::size_t>(scan_axis == BedAxis::kX ? rows : columns));
}

void SurfaceSampler::add(const std::vector<Eigen::Vector3d>& points_mm) {
  const int across = index_of(layerscan::across(scan_axis_));
  for (const auto& p : points_mm) {
    const int index = static_cast<int>(std::lround((p[across] - grid_.origin_mm[across]) / grid_.cell_mm));
    if (index < 0 || index >= static_cast<int>(lines_.size())) continue;
    lines_[static_cast<std::size_t>(index)].push_back({static_cast<float>(p[index_of(scan_axis_)]),
                                                       static_cast<float>(p.x()), static_cast<float>(p.y()),
                                                       static_cast<float>(p.z())});
    ++point_count_;
  }
  resolved_ = false;
}

void SurfaceSampler::resolve() const {
  if (resolved_) return;
  // Samples of one profile that fall in the same line of cells are within this distance along the scan.
  constexpr double kSameProfileMm = 0.05;
  z_mm_ = cv::Mat1f(rows_, columns_, kNaN);
  x_mm_ = cv::Mat1f(rows_, columns_, kNaN);
  y_mm_ = cv::Mat1f(rows_, columns_, kNaN);
  edge_cells_ = 0;
  const int along_cells = scan_axis_ == BedAxis::kX ? columns_ : rows_;
  const double origin = grid_.origin_mm[index_of(scan_axis_)];
  std::vector<Group> groups;
  for (std::size_t line = 0; line < lines_.size(); ++line) {
    std::vector<Sample> samples = lines_[line];
    if (samples.empty()) continue;
    std::sort(samples.begin(), samples.end(), [](const Sample& a, const Sample& b) { return a.along_mm < b.along_mm; });
    groups.clear();
    for (std::size_t first = 0; first < samples.size();) {
      std::size_t last = first;
      while (last + 1 < samples.size() && samples[last + 1].along_mm - samples[first].along_mm <= kSameProfileMm)
        ++last;
      Group group;
      group.min_z_mm = std::numeric_limits<double>::infinity();
      group.max_z_mm = -group.min_z_mm;
      for (std::size_t i = first; i <= last; ++i) {
        group.along_mm += samples[i].along_mm;
        group.x_mm += samples[i].x_mm;
        group.y_mm += samples[i].y_mm;
        group.z_mm += samples[i].z_mm;
        group.min_z_mm = std::min<double>(group.min_z_mm, samples[i].z_mm);
        group.max_z_mm = std::max<double>(group.max_z_mm, samples[i].z_mm);
      }
      const double count = static_cast<double>(last - first + 1);
      group.along_mm /= count;
      group.x_mm /= count;
      group.y_mm /= count;
      group.z_mm /= count;
      groups.push_back(group);
      first = last + 1;
    }
    std::size_t next = 0;  // first group at or beyond the cell centre
    for (int cell = 0; cell < along_cells; ++cell) {
      const double centre = origin + cell * grid_.cell_mm;
      while (next < groups.size() && groups[next].along_mm < centre) ++next;
      const Group* before = next > 0 ? &groups[next - 1] : nullptr;
      const Group* after = next < groups.size() ? &groups[next] : nullptr;
      const Group* nearest = before;
      const Group* other = after;
      if (!before || (after && after->along_mm - centre < centre - before->along_mm)) std::swap(nearest, other);
      if (!nearest || std::abs(nearest->along_mm - centre) > step_mm_ / 2.0 + 1e-6) continue;
      const bool wall = nearest->max_z_mm - nearest->min_z_mm > edge_mm_;
      const bool edge = other && std::abs(other->along_mm - centre) <= step_mm_ + 1e-6 &&
                        std::abs(other->z_mm - nearest->z_mm) > edge_mm_;
      const int row = scan_axis_ == BedAxis::kX ? static_cast<int>(line) : cell;
      const int column = scan_axis_ == BedAxis::kX ? cell : static_cast<int>(line);
      if (wall || edge) {
        ++edge_cells_;
        continue;
      }
      z_mm_(row, column) = static_cast<float>(nearest->z_mm);
      x_mm_(row, column) = static_cast<float>(nearest->x_mm);
      y_mm_(row, column) = static_cast<float>(nearest->y_mm);
    }
  }
  resolved_ = true;
}

std::size_t SurfaceSampler::edge_cells() const {
  resolve();
  return edge_cells_;
}

cv::Mat1f SurfaceSampler::heights(const BedReference* bed) const {
  resolve();
  cv::Mat1f heights = z_mm_.clone();
  if (bed == nullptr) return heights;
  for (int row = 0; row < rows_; ++row) {
    for (int column = 0; column < columns_; ++column) {
      if (std::isfinite(heights(row, column))) {
        heights(row, column) -= static_cast<float>(bed->height_at(x_mm_(row, column), y_mm_(row, column)));
      }
    }
  }
  return heights;
}

cv::Mat2f SurfaceSampler::sample_positions() const {
  resolve();
  cv::Mat2f positions(rows_, columns_, cv::Vec2f(kNaN, kNaN));
  for (int row = 0; row < rows_; ++row) {
    for (int column = 0; column < columns_; ++column) {
      if (std::isfinite(z_mm_(row, column))) positions(row, column) = cv::Vec2f(x_mm_(row, column), y_mm_(row, column));
    }
  }
  return positions;
}

// ---------------------------------------------------------------------------------------------------------------

ToolpathRaster::ToolpathRaster(const GridGeometry& grid, int rows, int columns) : grid_(grid) {
  if (rows <= 0 || columns <= 0 || !(grid.cell_mm > 0)) throw DataError("toolpath raster: bad grid");
  top_mm_ = cv::Mat1f(rows, columns, kNaN);
}

void ToolpathRaster::add_segment(const Eigen::Vector2d& a_mm, const Eigen::Vector2d& b_mm, double top_z_mm,
                                 double width_mm) {
  const double radius = std::max(width_mm, grid_.cell_mm) / 2.0;
  const Eigen::Vector2d low = a_mm.cwiseMin(b_mm) - Eigen::Vector2d::Constant(radius);
  const Eigen::Vector2d high = a_mm.cwiseMax(b_mm) + Eigen::Vector2d::Constant(radius);
  const int first_column = std::max(0, static_cast<int>(std::ceil((low.x() - grid_.origin_mm.x()) / grid_.cell_mm)));
  const int last_column =
      std::min(top_mm_.cols - 1, static_cast<int>(std::floor((high.x() - grid_.origin_mm.x()) / grid_.cell_mm)));
  const int first_row = std::max(0, static_cast<int>(std::ceil((low.y() - grid_.origin_mm.y()) / grid_.cell_mm)));
  const int last_row =
      std::min(top_mm_.rows - 1, static_cast<int>(std::floor((high.y() - grid_.origin_mm.y()) / grid_.cell_mm)));
  const Eigen::Vector2d direction = b_mm - a_mm;
  const double length_squared = direction.squaredNorm();
  const float top = static_cast<float>(top_z_mm);
  for (int row = first_row; row <= last_row; ++row) {
    float* cells = top_mm_.ptr<float>(row);
    for (int column = first_column; column <= last_column; ++column) {
      const Eigen::Vector2d centre = grid_.centre_of(row, column);
      const double t = length_squared > 0 ? std::clamp((centre - a_mm).dot(direction) / length_squared, 0.0, 1.0) : 0.0;
      if ((centre - (a_mm + t * direction)).squaredNorm() > radius * radius) continue;
      if (!(cells[column] >= top)) cells[column] = top;
    }
  }
}

double ToolpathRaster::top_at(double x_mm, double y_mm) const {
  const int column = static_cast<int>(std::lround((x_mm - grid_.origin_mm.x()) / grid_.cell_mm));
  const int row = static_cast<int>(std::lround((y_mm - grid_.origin_mm.y()) / grid_.cell_mm));
  if (row < 0 || column < 0 || row >= top_mm_.rows || column >= top_mm_.cols) return kNaN;
  return top_mm_(row, column);
}

namespace {

// A sample at `at` (of cell row, column) lies off the model: its signed distance along `axis` (0: X, 1: Y) from
// the nearest wall within options.beyond_wall_mm (> 0: the sample is on the wall's + side), NaN if there is none.
// The nearer side's wall is found on the cell-centre map `centre_top`, then placed by bisection on the model; a
// wall nearer along the other axis than along this one does not count (NaN).
double distance_beyond_wall(const Model& model, const cv::Mat1f& centre_top, const GridGeometry& grid, int row,
                            int column, const Eigen::Vector2d& at, double z_printed_mm,
                            const ExpectedLayerOptions& options, int axis) {
  const int reach = static_cast<int>(std::ceil(options.beyond_wall_mm / grid.cell_mm)) + 1;
  const auto material = [&](const Eigen::Vector2d& point) {
    return model.top_at(point.x(), point.y(), z_printed_mm + 1e-6).has_value();
  };
  double best = kNaN;
  for (const int direction : {-1, 1}) {
    for (int n = 0; n <= reach; ++n) {
      const int r = axis == 0 ? row : row + direction * n;
      const int c = axis == 0 ? column + direction * n : column;
      if (r < 0 || c < 0 || r >= centre_top.rows || c >= centre_top.cols) break;
      if (!std::isfinite(centre_top(r, c))) continue;
      // Material at this cell's centre: the wall lies between the sample and it.
      Eigen::Vector2d off = at;
      Eigen::Vector2d on = at;
      on[axis] = grid.centre_of(r, c)[axis];
      if (!material(on)) break;  // a sliver the centre map shows but the model does not: no wall to measure
      for (int i = 0; i < 8; ++i) {
        Eigen::Vector2d middle = (off + on) / 2.0;
        (material(middle) ? on : off) = middle;
      }
      const double distance = (at[axis] - (off[axis] + on[axis]) / 2.0);
      if (std::abs(distance) <= options.beyond_wall_mm && !(std::abs(distance) >= std::abs(best))) best = distance;
      break;
    }
  }
  // Only a wall that faces the axis more than the other one: near a round wall's tangent to the axis a sample off
  // it by a hair across is far off along.
  if (std::isfinite(best)) {
    for (const int direction : {-1, 1}) {
      Eigen::Vector2d across = at;
      across[1 - axis] += direction * std::abs(best);
      if (material(across)) return kNaN;
    }
  }
  return best;
}

// The model's slope along the scan axis at `at` (its top 0.1 mm either side), NaN where either side is off it.
double slope_along_scan_axis(const Model& model, const Eigen::Vector2d& at, double z_printed_mm, int axis) {
  constexpr double kDelta = 0.1;
  Eigen::Vector2d before = at, after = at;
  before[axis] -= kDelta;
  after[axis] += kDelta;
  const auto low = model.top_at(before.x(), before.y(), z_printed_mm + 1e-6);
  const auto high = model.top_at(after.x(), after.y(), z_printed_mm + 1e-6);
  return low && high ? (*high - *low) / (2 * kDelta) : kNaN;
}

}  // namespace

ExpectedLayer expected_for_layer(const Model& model, const ToolpathRaster& toolpaths, const GridGeometry& grid,
                                 const cv::Mat2f& sample_positions, double z_printed_mm, double layer_height_mm,
                                 const ExpectedLayerOptions& options) {
  LAYERSCAN_CHECK(!sample_positions.empty(), "expected layer: empty grid");
  const int rows = sample_positions.rows;
  const int columns = sample_positions.cols;
  ExpectedLayer expected;
  expected.expected_mm = cv::Mat1f(rows, columns, kNaN);
  expected.footprint = cv::Mat1b::zeros(rows, columns);
  expected.not_judged = cv::Mat1b::zeros(rows, columns);
  expected.excess_only = cv::Mat1b::zeros(rows, columns);
  expected.beyond_wall_mm = cv::Mat1f(rows, columns, kNaN);
  expected.beyond_wall_across_mm = cv::Mat1f(rows, columns, kNaN);
  expected.model_slope = cv::Mat1f(rows, columns, kNaN);
  expected.laid_top = cv::Mat1b::zeros(rows, columns);
  const double gap = std::max(options.gap_tolerance_mm, 1.5 * layer_height_mm);
  // The model's top at the cell centres (0 where there is no material), to find its outlines: a sample within
  // edge_tolerance_mm of a step in the model cannot say which side it belongs to.
  const cv::Mat1f centre_top = model.expected_heights(grid.origin_mm, grid.cell_mm, columns, rows, z_printed_mm + 1e-6);
  cv::Mat1f top_or_bed;
  cv::patchNaNs(top_or_bed = centre_top.clone(), 0.0);
  // Along the scan axis a sample is placed only to within half a step; across it, to within a cell.
  const int along = std::max(1, static_cast<int>(std::lround(options.edge_tolerance_mm / grid.cell_mm)));
  const int rx = options.scan_axis == BedAxis::kX ? along : 1;
  const int ry = options.scan_axis == BedAxis::kX ? 1 : along;
  const cv::Mat kernel = cv::Mat::ones(2 * ry + 1, 2 * rx + 1, CV_8U);
  cv::Mat1f highest, lowest;
  cv::dilate(top_or_bed, highest, kernel);
  cv::erode(top_or_bed, lowest, kernel);
  // Where the toolpaths lay the model's top as a surface at least solid_width_mm wide (solid layers, bands of
  // perimeters): a lone infill line, or two meeting, is too thin for the scan to judge, since the sheet finds
  // its flanks as often as its top.
  cv::Mat1b laid_solid = cv::Mat1b::zeros(rows, columns);
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      const float top = centre_top(row, column);
      if (!std::isfinite(top)) continue;
      const Eigen::Vector2d centre = grid.centre_of(row, column);
      const double laid = toolpaths.top_at(centre.x(), centre.y());
      if (std::isfinite(laid) && std::abs(laid - top) <= gap) laid_solid(row, column) = 255;
    }
  }
  const int solid_radius = std::max(1, static_cast<int>(std::lround(options.solid_width_mm / 2.0 / grid.cell_mm)));
  cv::Mat1b wide;
  cv::morphologyEx(laid_solid, wide, cv::MORPH_OPEN,
                   cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(2 * solid_radius + 1, 2 * solid_radius + 1)));
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      const cv::Vec2f sample = sample_positions(row, column);
      const Eigen::Vector2d at =
          std::isfinite(sample[0]) ? Eigen::Vector2d(sample[0], sample[1]) : grid.centre_of(row, column);
      const bool near_edge = highest(row, column) - lowest(row, column) > gap;
      const std::optional<double> model_top = model.top_at(at.x(), at.y(), z_printed_mm + 1e-6);
      const double laid = toolpaths.top_at(at.x(), at.y());
      if (!model_top) {
        if (std::isfinite(sample[0]) && options.beyond_wall_mm > 0) {
          expected.beyond_wall_mm(row, column) = static_cast<float>(distance_beyond_wall(
              model, centre_top, grid, row, column, at, z_printed_mm, options, index_of(options.scan_axis)));
          expected.beyond_wall_across_mm(row, column) = static_cast<float>(distance_beyond_wall(
              model, centre_top, grid, row, column, at, z_printed_mm, options, index_of(across(options.scan_axis))));
        }
        if (std::isfinite(laid)) {
          expected.expected_mm(row, column) = static_cast<float>(laid);
          ++expected.toolpath_only_cells;
        }
        if (near_edge) expected.not_judged(row, column) = 255;
        continue;
      }
      ++expected.model_cells;
      expected.footprint(row, column) = 255;
      if (std::isfinite(laid) && std::abs(laid - *model_top) <= gap) expected.laid_top(row, column) = 255;
      if (std::isfinite(sample[0])) {
        expected.model_slope(row, column) =
            static_cast<float>(slope_along_scan_axis(model, at, z_printed_mm, index_of(options.scan_axis)));
      }
      if (near_edge) {
        expected.expected_mm(row, column) = static_cast<float>(*model_top);
        expected.not_judged(row, column) = 255;
      } else if (wide(row, column) != 0 && std::isfinite(laid) && laid >= *model_top - gap &&
                 laid <= *model_top + gap) {
        expected.expected_mm(row, column) = static_cast<float>(laid);  // where the slicer put the layer's top
      } else {
        expected.expected_mm(row, column) = static_cast<float>(*model_top);
        expected.excess_only(row, column) = 255;
      }
    }
  }
  return expected;
}

ExpectedLayer expected_from_toolpaths(const ToolpathRaster& toolpaths, const GridGeometry& grid,
                                      const cv::Mat2f& sample_positions, double layer_height_mm,
                                      const ExpectedLayerOptions& options, double gap_close_mm) {
  LAYERSCAN_CHECK(!sample_positions.empty(), "expected layer: empty grid");
  const int rows = sample_positions.rows;
  const int columns = sample_positions.cols;
  ExpectedLayer expected;
  expected.expected_mm = cv::Mat1f(rows, columns, kNaN);
  expected.not_judged = cv::Mat1b::zeros(rows, columns);
  expected.excess_only = cv::Mat1b::zeros(rows, columns);
  cv::Mat1b laid = cv::Mat1b::zeros(rows, columns);
  cv::Mat1f centre_top(rows, columns, 0.0f);  // the toolpaths' top at the cell centres, 0 (the bed) where none
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      const Eigen::Vector2d centre = grid.centre_of(row, column);
      const double top = toolpaths.top_at(centre.x(), centre.y());
      if (std::isfinite(top)) centre_top(row, column) = static_cast<float>(top);
      const cv::Vec2f sample = sample_positions(row, column);
      const Eigen::Vector2d at = std::isfinite(sample[0]) ? Eigen::Vector2d(sample[0], sample[1]) : centre;
      const double sampled = toolpaths.top_at(at.x(), at.y());
      if (!std::isfinite(sampled)) continue;
      expected.expected_mm(row, column) = static_cast<float>(sampled);
      laid(row, column) = 255;
      ++expected.toolpath_only_cells;
    }
  }
  // The printed region: what was laid, with the gaps between lines closed.
  const int radius = std::max(1, static_cast<int>(std::lround(gap_close_mm / 2.0 / grid.cell_mm)));
  const cv::Mat kernel = cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(2 * radius + 1, 2 * radius + 1));
  cv::morphologyEx(laid, expected.footprint, cv::MORPH_CLOSE, kernel);

  // The same two rules as against a model (expected_for_layer), with the toolpaths' own top as the surface:
  // a sample within edge_tolerance_mm along the scan axis of a step (an outline, a hole, the edge of a lower top)
  // cannot say which side it belongs to; and only a top laid at least solid_width_mm wide is judged for missing
  // material (a lone infill line, or two meeting, the sheet finds as often by its flanks as by its top).
  const double gap = std::max(options.gap_tolerance_mm, 1.5 * layer_height_mm);
  const int along = std::max(1, static_cast<int>(std::lround(options.edge_tolerance_mm / grid.cell_mm)));
  const int rx = options.scan_axis == BedAxis::kX ? along : 1;
  const int ry = options.scan_axis == BedAxis::kX ? 1 : along;
  cv::Mat1f highest, lowest;
  cv::dilate(centre_top, highest, cv::Mat::ones(2 * ry + 1, 2 * rx + 1, CV_8U));
  cv::erode(centre_top, lowest, cv::Mat::ones(2 * ry + 1, 2 * rx + 1, CV_8U));
  const int solid_radius = std::max(1, static_cast<int>(std::lround(options.solid_width_mm / 2.0 / grid.cell_mm)));
  const cv::Mat disk =
      cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(2 * solid_radius + 1, 2 * solid_radius + 1));
  cv::Mat1f local_top;
  cv::dilate(centre_top, local_top, disk);
  cv::Mat1b upper = cv::Mat1b::zeros(rows, columns), wide;  // cells at the top of their neighbourhood
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      if (laid(row, column) != 0 && local_top(row, column) - centre_top(row, column) <= gap) upper(row, column) = 255;
    }
  }
  cv::morphologyEx(upper, wide, cv::MORPH_OPEN, disk);
  expected.laid_top = upper;
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      if (highest(row, column) - lowest(row, column) > gap) {
        expected.not_judged(row, column) = 255;
      } else if (expected.footprint(row, column) != 0 && (laid(row, column) == 0 || wide(row, column) == 0)) {
        expected.excess_only(row, column) = 255;
      }
    }
  }
  return expected;
}

}  // namespace layerscan::inspect
