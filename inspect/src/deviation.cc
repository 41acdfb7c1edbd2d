#include "layerscan/inspect/deviation.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <optional>

#include "layerscan/common/error.h"
#include "layerscan/inspect/comparison_stages.h"
#include "layerscan/inspect/levels.h"

namespace layerscan::inspect {

std::string to_string(DefectType type) {
  switch (type) {
    case DefectType::kMissingMaterial:
      return "missing_material";
    case DefectType::kUnderExtrusion:
      return "under_extrusion";
    case DefectType::kExcess:
      return "excess";
    case DefectType::kLayerShift:
      return "layer_shift";
    case DefectType::kWarping:
      return "warping";
    case DefectType::kDetachedPart:
      return "detached_part";
    case DefectType::kHeightDrift:
      return "height_drift";
  }
  return "unknown";
}

std::string DefectOptions::check() const {
  if (!(min_depth_mm > 0) || !(min_excess_mm > 0)) return "defects: min_depth_mm and min_excess_mm must be > 0";
  if (!(min_area_mm2 >= 0)) return "defects: min_area_mm2 must be >= 0";
  if (!(outside_margin_mm >= 0)) return "defects: outside_margin_mm must be >= 0";
  if (!(max_shift_mm >= 0) || !(min_shift_mm > 0)) return "defects: max_shift_mm >= 0 and min_shift_mm > 0 required";
  if (!(max_slope_step_mm > 0) || !(step_clearance_mm >= 0)) {
    return "defects: max_slope_step_mm > 0 and step_clearance_mm >= 0 required";
  }
  if (!(min_ledge_mm > 0) || !(min_ledge_share > 0 && min_ledge_share <= 1) || !(min_fit_slope > 0)) {
    return "defects: min_ledge_mm > 0, min_ledge_share in (0, 1] and min_fit_slope > 0 required";
  }
  if (!(drift_threshold_mm > 0)) return "defects: drift_threshold_mm must be > 0";
  if (!(detached_fraction > 0 && detached_fraction <= 1)) return "defects: detached_fraction must be in (0, 1]";
  if (!(bed_level_mm >= 0)) return "defects: bed_level_mm must be >= 0";
  if (!(scan_step_mm >= 0)) {
    return "defects: scan_step_mm must be >= 0";
  }
  if (!(min_thin_depth_mm > 0) || !(min_thin_area_mm2 >= 0) || !(thin_window_mm >= 0) || !(thin_join_mm >= 0) ||
      !(min_thin_laid_mm2 >= 0)) {
    return "defects: min_thin_depth_mm > 0; min_thin_area_mm2, min_thin_laid_mm2, thin_window_mm and thin_join_mm "
           ">= 0 required";
  }
  if (!(under_extrusion_texture_factor >= 0)) return "defects: under_extrusion_texture_factor must be >= 0";
  if (!(under_extrusion_mm > 0) || !(under_extrusion_window_mm > 0) || !(min_under_extrusion_area_mm2 >= 0)) {
    return "defects: under_extrusion_mm > 0, under_extrusion_window_mm > 0 and min_under_extrusion_area_mm2 >= 0 "
           "required";
  }
  return {};
}

namespace {

cv::Mat1b disc(int radius_cells) {
  const int size = 2 * std::max(radius_cells, 0) + 1;
  return cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(size, size));
}

// Expected height with the bare bed (0) where the model has no material.
float expected_or_bed(const cv::Mat1f& expected, int row, int column) {
  if (row < 0 || column < 0 || row >= expected.rows || column >= expected.cols) return 0.0f;
  const float value = expected(row, column);
  return std::isfinite(value) ? value : 0.0f;
}

float shifted_expected(const cv::Mat1f& expected, int row, int column, int dx, int dy, ShiftModel model) {
  const float moved = expected_or_bed(expected, row - dy, column - dx);
  return model == ShiftModel::kWhole ? moved : std::max(moved, expected_or_bed(expected, row, column));
}

// Mean of |measured - shifted expected|, clipped at 2 mm, over checked measured cells.
double registration_cost(const cv::Mat1f& measured, const cv::Mat1f& expected, const cv::Mat1b& checked, int dx, int dy,
                         ShiftModel model, int* cells = nullptr) {
  double sum = 0.0;
  int count = 0;
  for (int row = 0; row < measured.rows; ++row) {
    const float* m = measured.ptr<float>(row);
    const std::uint8_t* c = checked.ptr<std::uint8_t>(row);
    for (int column = 0; column < measured.cols; ++column) {
      if (c[column] == 0 || !std::isfinite(m[column])) continue;
      sum += std::min(
          2.0, static_cast<double>(std::abs(m[column] - shifted_expected(expected, row, column, dx, dy, model))));
      ++count;
    }
  }
  if (cells != nullptr) *cells = count;
  return count > 0 ? sum / count : std::numeric_limits<double>::infinity();
}

struct Shift {
  int dx = 0;
  int dy = 0;
  double cost = 0.0;
};

// Coarse-to-fine search of the integer cell shift that best maps the expected map onto the measured one.
Shift best_shift(const cv::Mat1f& measured, const cv::Mat1f& expected, const cv::Mat1b& checked, int range,
                 ShiftModel model) {
  const auto cost_at = [&](int dx, int dy) { return registration_cost(measured, expected, checked, dx, dy, model); };
  Shift best{0, 0, cost_at(0, 0)};
  const int coarse = std::max(1, range / 6);
  for (int dy = -range; dy <= range; dy += coarse) {
    for (int dx = -range; dx <= range; dx += coarse) {
      const double cost = cost_at(dx, dy);
      if (cost < best.cost) best = {dx, dy, cost};
    }
  }
  for (int step = coarse; step >= 1; step /= 2) {
    bool improved = true;
    while (improved) {
      improved = false;
      for (const auto& [ddx, ddy] : {std::pair{step, 0}, {-step, 0}, {0, step}, {0, -step}}) {
        const int dx = best.dx + ddx;
        const int dy = best.dy + ddy;
        if (std::abs(dx) > range || std::abs(dy) > range) continue;
        const double cost = cost_at(dx, dy);
        if (cost < best.cost - 1e-12) {
          best = {dx, dy, cost};
          improved = true;
        }
      }
    }
    if (step == 1) break;
  }
  return best;
}

cv::Rect region_box(const cv::Mat& region_stats, int label) {
  return {region_stats.at<int>(label, cv::CC_STAT_LEFT), region_stats.at<int>(label, cv::CC_STAT_TOP),
          region_stats.at<int>(label, cv::CC_STAT_WIDTH), region_stats.at<int>(label, cv::CC_STAT_HEIGHT)};
}

std::array<double, 4> bbox_of(const cv::Rect& cells, const GridGeometry& grid) {
  const Eigen::Vector2d low = grid.centre_of(cells.y, cells.x) - Eigen::Vector2d::Constant(grid.cell_mm / 2);
  const Eigen::Vector2d high = grid.centre_of(cells.y + cells.height - 1, cells.x + cells.width - 1) +
                               Eigen::Vector2d::Constant(grid.cell_mm / 2);
  return {low.x(), low.y(), high.x(), high.y()};
}

// A defect of the whole of `cells` (the part, its solid surface): their bounding box, centred on it.
Defect over_box_of(const cv::Mat1b& cells, DefectType type, const GridGeometry& grid) {
  Defect defect;
  defect.type = type;
  const cv::Rect box = cv::boundingRect(cells);
  defect.bbox_mm = bbox_of(box, grid);
  defect.centroid_mm = grid.centre_of(box.y + box.height / 2, box.x + box.width / 2);
  return defect;
}

// The finite values of `map` on the cells of `mask`.
std::vector<double> finite_values(const cv::Mat1f& map, const cv::Mat1b& mask) {
  std::vector<double> values;
  for (int row = 0; row < mask.rows; ++row) {
    for (int column = 0; column < mask.cols; ++column) {
      if (mask(row, column) != 0 && std::isfinite(map(row, column))) values.push_back(map(row, column));
    }
  }
  return values;
}

// A defect for connected region `label` of connectedComponentsWithStats: its box, area and centroid.
// The 8-connected regions of `mask` of at least `min_area_mm2`, each as a defect of `type` with its box, area and
// centroid filled in, and the cells that make it up.
struct Region {
  Defect defect;
  std::vector<cv::Point> cells;  // (x = column, y = row)
};

std::vector<Region> regions_of(const cv::Mat1b& mask, double min_area_mm2, DefectType type, const GridGeometry& grid) {
  cv::Mat labels, region_stats, centroids;
  const int count = cv::connectedComponentsWithStats(mask, labels, region_stats, centroids, 8, CV_32S);
  std::vector<Region> regions(static_cast<std::size_t>(std::max(count, 1)));
  for (int label = 1; label < count; ++label) {
    Defect& defect = regions[static_cast<std::size_t>(label)].defect;
    defect.type = type;
    defect.bbox_mm = bbox_of(region_box(region_stats, label), grid);
    defect.area_mm2 = region_stats.at<int>(label, cv::CC_STAT_AREA) * grid.cell_mm * grid.cell_mm;
    defect.centroid_mm =
        grid.origin_mm + Eigen::Vector2d(centroids.at<double>(label, 0), centroids.at<double>(label, 1)) * grid.cell_mm;
  }
  for (int row = 0; row < labels.rows; ++row) {
    for (int column = 0; column < labels.cols; ++column) {
      const int label = labels.at<int>(row, column);
      if (label > 0) regions[static_cast<std::size_t>(label)].cells.emplace_back(column, row);
    }
  }
  std::vector<Region> large;
  for (int label = 1; label < count; ++label) {
    if (regions[static_cast<std::size_t>(label)].defect.area_mm2 >= min_area_mm2)
      large.push_back(std::move(regions[static_cast<std::size_t>(label)]));
  }
  return large;
}

// For under_extrusion_regions: where the profiles read low along themselves. At each cell, whether more than one
// profile's width of the window along the scan axis (more than step_mm) holds cells whose mean over the window's
// length along their profile (over their eligible cells, at least 40 % of it) is at most `low`.
cv::Mat1b low_on_two_profiles(const cv::Mat1f& sum, const cv::Mat1f& weight, int window, double low, double step_mm,
                              const GridGeometry& grid, BedAxis scan_axis) {
  const cv::Size along_profile = scan_axis == BedAxis::kX ? cv::Size(1, window) : cv::Size(window, 1);
  const cv::Size along_scan = scan_axis == BedAxis::kX ? cv::Size(window, 1) : cv::Size(1, window);
  cv::Mat1f line_sum, line_weight;
  cv::boxFilter(sum, line_sum, -1, along_profile, cv::Point(-1, -1), false, cv::BORDER_CONSTANT);
  cv::boxFilter(weight, line_weight, -1, along_profile, cv::Point(-1, -1), false, cv::BORDER_CONSTANT);
  cv::Mat1f low_line(sum.size(), 0.0f);
  for (int row = 0; row < sum.rows; ++row) {
    for (int column = 0; column < sum.cols; ++column) {
      const float w = line_weight(row, column);
      if (w >= 0.4f * static_cast<float>(window) && line_sum(row, column) / w <= low) low_line(row, column) = 1.0f;
    }
  }
  cv::Mat1f low_cells;
  cv::boxFilter(low_line, low_cells, -1, along_scan, cv::Point(-1, -1), false, cv::BORDER_CONSTANT);
  const float more_than_one = static_cast<float>(std::floor(step_mm / grid.cell_mm + 1e-9) + 1.0);
  return low_cells >= std::min(more_than_one, static_cast<float>(window));
}

// The under-extrusion regions: cells of `eligible` where the mean of (deviation - median) over a square window of
// under_extrusion_window_mm (over the eligible cells in it, at least 40 % of the window) is at most
// -under_extrusion_mm and more than one profile reads at least half that low along the window's length, in
// connected regions of at least min_under_extrusion_area_mm2 whose cells at least half that low span 1.5 scan
// steps along the scan axis and a window across it. (One profile that falls into a groove, the seam between the
// perimeters and the infill, say, drags a window's mean down with it; a thin layer lowers every profile.)
std::vector<Defect> under_extrusion_regions(const cv::Mat1f& deviation, const cv::Mat1b& eligible, double median,
                                            const GridGeometry& grid, const DefectOptions& options) {
  cv::Mat1f sum(deviation.size(), 0.0f);
  cv::Mat1f weight(deviation.size(), 0.0f);
  for (int row = 0; row < deviation.rows; ++row) {
    for (int column = 0; column < deviation.cols; ++column) {
      if (eligible(row, column) == 0) continue;
      sum(row, column) = static_cast<float>(deviation(row, column) - median);
      weight(row, column) = 1.0f;
    }
  }
  const int window = std::max(1, static_cast<int>(std::lround(options.under_extrusion_window_mm / grid.cell_mm))) | 1;
  const double step_mm = options.scan_step_mm > 0 ? options.scan_step_mm : grid.cell_mm;
  const cv::Mat1b profiles_low =
      low_on_two_profiles(sum, weight, window, -options.under_extrusion_mm / 2, step_mm, grid, options.scan_axis);
  cv::boxFilter(sum, sum, -1, cv::Size(window, window), cv::Point(-1, -1), false, cv::BORDER_CONSTANT);
  cv::boxFilter(weight, weight, -1, cv::Size(window, window), cv::Point(-1, -1), false, cv::BORDER_CONSTANT);
  const float least_weight = 0.4f * static_cast<float>(window * window);
  cv::Mat1b dip(deviation.size(), static_cast<std::uint8_t>(0));
  for (int row = 0; row < deviation.rows; ++row) {
    for (int column = 0; column < deviation.cols; ++column) {
      if (eligible(row, column) != 0 && weight(row, column) >= least_weight &&
          sum(row, column) / weight(row, column) <= -options.under_extrusion_mm && profiles_low(row, column) != 0)
        dip(row, column) = 255;
    }
  }
  // The cells at least half that low must span two profiles along the scan axis (a profile that happens to run
  // along the groove between two beads of a wall parallel to it reads low all along) and a window across it (a
  // row of pits along one bead, or a seam, is narrower): a thin layer lowers a surface, not a line.
  const int least_along = std::max(2, static_cast<int>(std::ceil(1.5 * step_mm / grid.cell_mm - 1e-9)));
  const int least_across = std::max(2, static_cast<int>(std::lround(options.under_extrusion_window_mm / grid.cell_mm)));
  std::vector<Defect> defects;
  for (Region& region : regions_of(dip, options.min_under_extrusion_area_mm2, DefectType::kUnderExtrusion, grid)) {
    Defect& defect = region.defect;
    double total = 0.0;
    cv::Point low_from(std::numeric_limits<int>::max(), std::numeric_limits<int>::max());
    cv::Point low_to(std::numeric_limits<int>::min(), std::numeric_limits<int>::min());
    for (const cv::Point& cell : region.cells) {
      const float value = deviation(cell.y, cell.x);
      total += value;
      if (value < defect.max_deviation_mm) defect.max_deviation_mm = value;
      if (value - median <= -options.under_extrusion_mm / 2) {
        low_from = {std::min(low_from.x, cell.x), std::min(low_from.y, cell.y)};
        low_to = {std::max(low_to.x, cell.x), std::max(low_to.y, cell.y)};
      }
    }
    const cv::Point span = low_to - low_from + cv::Point(1, 1);
    const int along = options.scan_axis == BedAxis::kX ? span.x : span.y;
    const int across = options.scan_axis == BedAxis::kX ? span.y : span.x;
    if (along < least_along || across < least_across) continue;
    defect.mean_deviation_mm = total / std::max<std::size_t>(region.cells.size(), 1);
    defects.push_back(defect);
  }
  return defects;
}

// The least solid surface a whole top is judged by (and a baseline taken from): a median over a surface is steadier
// than a window's mean, so half the least dip's area.
double least_whole_surface_mm2(const DefectOptions& options) { return 0.5 * options.min_under_extrusion_area_mm2; }

// Under-extrusion of the whole top: the median deviation over the `surface` cells (the solid surface, away from
// holes and excess) at least under_extrusion_mm below the baseline of earlier layers, over at least
// least_whole_surface_mm2. Its box is the surface's.
std::optional<Defect> whole_surface_dip(const cv::Mat1f& deviation, const cv::Mat1b& surface, const GridGeometry& grid,
                                        const DefectOptions& options) {
  if (!std::isfinite(options.surface_baseline_mm)) return std::nullopt;
  const std::vector<double> values = finite_values(deviation, surface);
  const double area = static_cast<double>(values.size()) * grid.cell_mm * grid.cell_mm;
  if (values.empty() || area < least_whole_surface_mm2(options)) return std::nullopt;
  const double median = robust_stats(values).median;
  if (median - options.surface_baseline_mm > -options.under_extrusion_mm) return std::nullopt;
  Defect defect = over_box_of(surface, DefectType::kUnderExtrusion, grid);
  defect.area_mm2 = area;
  defect.max_deviation_mm = *std::min_element(values.begin(), values.end());
  defect.mean_deviation_mm = median;
  return defect;
}
}  // namespace

double ledge_off_walls(const cv::Mat1f& measured, const cv::Mat1f& expected, const cv::Mat1b& part,
                       const cv::Mat1b& checked, const cv::Mat1f& beyond_wall_mm, BedAxis axis,
                       const DefectOptions& options) {
  const bool rows_are_lines = axis == BedAxis::kX;
  const int lines = rows_are_lines ? measured.rows : measured.cols;
  const int length = rows_are_lines ? measured.cols : measured.rows;
  int part_lines = 0;
  std::vector<double> widths[2];  // per side (0: the wall's - side, 1: its + side), the widest ledge of each line
  for (int line = 0; line < lines; ++line) {
    bool on_part = false;
    double widest[2] = {0.0, 0.0};
    for (int i = 0; i < length; ++i) {
      const int row = rows_are_lines ? line : i;
      const int column = rows_are_lines ? i : line;
      if (part(row, column) != 0) on_part = true;
      const float beyond = beyond_wall_mm(row, column);
      const float value = measured(row, column);
      if (checked(row, column) == 0 || !std::isfinite(beyond) || !std::isfinite(value)) continue;
      if (part(row, column) != 0 || value < expected_or_bed(expected, row, column) + options.min_excess_mm) continue;
      if (std::abs(beyond) < options.min_ledge_mm || std::abs(beyond) > options.max_shift_mm) continue;
      double& side = widest[beyond > 0 ? 1 : 0];
      side = std::max(side, static_cast<double>(std::abs(beyond)));
    }
    if (on_part) ++part_lines;
    for (int side = 0; side < 2; ++side) {
      if (widest[side] > 0) widths[side].push_back(widest[side]);
    }
  }
  if (part_lines == 0) return 0.0;
  const int side = widths[1].size() > widths[0].size() ? 1 : 0;
  const std::size_t seen = widths[side].size();
  if (seen < options.min_ledge_share * part_lines || widths[1 - side].size() * 5 > seen) return 0.0;
  std::vector<double>& found = widths[side];
  std::nth_element(found.begin(), found.begin() + static_cast<std::ptrdiff_t>(seen / 2), found.end());
  return (side == 1 ? 1.0 : -1.0) * found[seen / 2];
}

SlopeFit fit_shift_on_slopes(const cv::Mat1f& measured, const cv::Mat1f& expected, const cv::Mat1b& cells,
                             const cv::Mat1f& model_slope, const DefectOptions& options) {
  std::vector<std::pair<double, double>> samples;  // (deviation, slope)
  double dot = 0.0, norm = 0.0;
  for (int row = 0; row < measured.rows; ++row) {
    for (int column = 0; column < measured.cols; ++column) {
      const float slope = model_slope(row, column);
      const float value = measured(row, column);
      if (cells(row, column) == 0 || !std::isfinite(slope) || !std::isfinite(value)) continue;
      if (std::abs(slope) < options.min_fit_slope) continue;
      const double deviation =
          std::clamp(static_cast<double>(value - expected_or_bed(expected, row, column)), -2.0, 2.0);
      samples.emplace_back(deviation, slope);
      dot += deviation * slope;
      norm += static_cast<double>(slope) * slope;
    }
  }
  SlopeFit fit;
  fit.cells = static_cast<int>(samples.size());
  if (samples.empty() || !(norm > 0)) return fit;
  fit.shift_mm = -dot / norm;
  for (const auto& [deviation, slope] : samples) {
    fit.cost_before += std::abs(deviation);
    fit.cost_after += std::abs(deviation + slope * fit.shift_mm);
  }
  fit.cost_before /= fit.cells;
  fit.cost_after /= fit.cells;
  return fit;
}

std::string ComparisonMaps::check() const {
  if (measured_mm.size() != expected_mm.size() || measured_mm.empty()) {
    return "compare_layer: measured and expected maps must have the same, non-empty size";
  }
  const auto fits = [&](const cv::Mat& map) { return map.empty() || map.size() == expected_mm.size(); };
  if (!fits(footprint)) return "compare_layer: the footprint must have the size of the maps";
  if (!fits(not_judged) || !fits(excess_only)) {
    return "compare_layer: the not-judged and excess-only masks must have the size of the maps";
  }
  if (!fits(beyond_wall_mm) || !fits(model_slope) || !fits(beyond_wall_across_mm)) {
    return "compare_layer: the beyond-wall and slope maps must have the size of the maps";
  }
  if (!fits(laid_top)) return "compare_layer: the laid-top mask must have the size of the maps";
  return {};
}

std::vector<Defect> missing_thin_material(const ComparisonMaps& maps, const cv::Mat1b& found, const GridGeometry& grid,
                                          const DefectOptions& options) {
  if (maps.laid_top.empty()) return {};
  // The highest reading within the window around each cell (unmeasured cells do not count), at least one scan step
  // each way: the profiles cross a diagonal infill line once per step, not at every cell of it, and the readings at
  // a narrow bead's flanks are low.
  const double reach_mm = std::max(options.thin_window_mm, options.scan_step_mm);
  const int reach = std::max(1, static_cast<int>(std::lround(reach_mm / grid.cell_mm)));
  cv::Mat1f readings = maps.measured_mm.clone();
  cv::patchNaNs(readings, -1e6);
  cv::Mat1f highest;
  cv::dilate(readings, highest, cv::Mat::ones(2 * reach + 1, 2 * reach + 1, CV_8U));
  cv::Mat1b low = cv::Mat1b::zeros(maps.measured_mm.size());
  for (int row = 0; row < low.rows; ++row) {
    for (int column = 0; column < low.cols; ++column) {
      // Only where the cell itself was measured: an unmeasured one (a wall's shadow) says nothing.
      if (maps.laid_top(row, column) == 0 || found(row, column) != 0 || !std::isfinite(maps.measured_mm(row, column)))
        continue;
      const bool judged = (maps.not_judged.empty() || maps.not_judged(row, column) == 0) &&
                          (maps.excess_only.empty() || maps.excess_only(row, column) == 0);
      const float expected = maps.expected_mm(row, column);
      if (judged || !std::isfinite(expected)) continue;  // judged cells are classify_regions' to report
      if (expected - highest(row, column) >= options.min_thin_depth_mm) low(row, column) = 255;
    }
  }
  // Lines of sparse infill lie apart: the low lines of one patch are one region, closed over the gaps between
  // them (thin_join_mm) within the part, and it is as large as the patch; at least min_thin_laid_mm2 of it must be
  // low laid cells, so that a few scattered ones joined by the closing do not make a defect.
  const int join = std::max(1, static_cast<int>(std::lround(options.thin_join_mm / grid.cell_mm)));
  cv::Mat1b joined;
  cv::morphologyEx(low, joined, cv::MORPH_CLOSE, cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(join, join)));
  cv::Mat1b part = maps.expected_mm == maps.expected_mm;  // finite: where material is expected
  joined &= part | low;
  std::vector<Defect> defects;
  const double cell_area = grid.cell_mm * grid.cell_mm;
  for (Region& region : regions_of(joined, options.min_thin_area_mm2, DefectType::kMissingMaterial, grid)) {
    double deepest = 0.0;
    int laid = 0;
    for (const cv::Point& cell : region.cells) {
      if (low(cell) == 0) continue;
      ++laid;
      deepest = std::min(deepest, static_cast<double>(highest(cell) - maps.expected_mm(cell)));
    }
    if (laid * cell_area < options.min_thin_laid_mm2) continue;
    region.defect.max_deviation_mm = region.defect.mean_deviation_mm = deepest;
    defects.push_back(region.defect);
  }
  return defects;
}

JudgementMasks judgement_masks(const ComparisonMaps& maps, const GridGeometry& grid, const DefectOptions& options) {
  const cv::Mat1f& expected = maps.expected_mm;
  JudgementMasks masks;
  masks.part = maps.footprint.clone();
  if (masks.part.empty()) {
    masks.part = cv::Mat1b(expected.size(), static_cast<std::uint8_t>(0));
    for (int row = 0; row < expected.rows; ++row) {
      for (int column = 0; column < expected.cols; ++column) {
        const float value = expected(row, column);
        if (std::isfinite(value) && value > 0.05f) masks.part(row, column) = 255;
      }
    }
  }
  cv::dilate(masks.part, masks.checked, disc(static_cast<int>(std::lround(options.outside_margin_mm / grid.cell_mm))));
  masks.checked_or_not = masks.checked.clone();  // the part and its margin, not-judged cells too
  if (!maps.not_judged.empty()) masks.checked.setTo(0, maps.not_judged);
  // Excess-only cells are checked for excess (a blob over sparse infill is a blob), never for missing material,
  // and they take no part in the registration or the part's statistics.
  masks.judged = masks.checked.clone();
  if (!maps.excess_only.empty()) masks.judged.setTo(0, maps.excess_only);

  // Registration: a layer shift moves what the camera sees of the part against the expected surface, found by
  // trying both shift models over the cells that can tell. Whole: cells not judged on a slope take part (on a cone
  // or a pyramid the slopes below the top are where a shift shows); cells near a step of the expected surface do
  // not (the scan places a step to within half a step_mm, and either side is off by its height), nor do the gaps
  // of sparse infill (their expected height is unknown). Ledge: the ledge lies along the walls, so cells near a
  // wall across the scan axis take part from one cell away (the scan places those walls to within a cell); near
  // a wall along it they do not, out to half a scan step more than for the whole model.
  masks.registered = masks.checked.clone();
  masks.ledge_registered = cv::Mat1b(expected.size(), static_cast<std::uint8_t>(0));
  cv::Mat1f surface = expected.clone();
  cv::patchNaNs(surface, 0.0);
  cv::Mat1f jump_x(surface.size(), 0.0f);  // steps between neighbouring columns: walls facing along X
  cv::Mat1f jump_y(surface.size(), 0.0f);  // steps between neighbouring rows: walls facing along Y
  for (int row = 0; row < surface.rows; ++row) {
    for (int column = 0; column < surface.cols; ++column) {
      const float here = surface(row, column);
      if (column + 1 < surface.cols) {
        const float step = std::abs(surface(row, column + 1) - here);
        jump_x(row, column) = std::max(jump_x(row, column), step);
        jump_x(row, column + 1) = std::max(jump_x(row, column + 1), step);
      }
      if (row + 1 < surface.rows) {
        const float step = std::abs(surface(row + 1, column) - here);
        jump_y(row, column) = std::max(jump_y(row, column), step);
        jump_y(row + 1, column) = std::max(jump_y(row + 1, column), step);
      }
    }
  }
  const int reach = std::max(1, static_cast<int>(std::lround(options.step_clearance_mm / grid.cell_mm)));
  cv::Mat1f jump = cv::max(jump_x, jump_y);
  cv::dilate(jump, jump, cv::Mat::ones(2 * reach + 1, 2 * reach + 1, CV_8U));
  cv::Mat1f& along = options.scan_axis == BedAxis::kX ? jump_x : jump_y;
  const cv::Mat1f& across = options.scan_axis == BedAxis::kX ? jump_y : jump_x;
  // Along the scan axis a wall is placed to within half a step: the clearance grows by that much.
  const int reach_along = std::max(
      reach, static_cast<int>(std::lround((options.step_clearance_mm + options.scan_step_mm / 2) / grid.cell_mm)));
  cv::dilate(along, along,
             options.scan_axis == BedAxis::kX ? cv::Mat::ones(1, 2 * reach_along + 1, CV_8U)
                                              : cv::Mat::ones(2 * reach_along + 1, 1, CV_8U));
  for (int row = 0; row < surface.rows; ++row) {
    for (int column = 0; column < surface.cols; ++column) {
      if (masks.checked_or_not(row, column) == 0) continue;
      if (jump(row, column) <= options.max_slope_step_mm) masks.registered(row, column) = 255;
      if (std::max(along(row, column), across(row, column)) <= options.max_slope_step_mm)
        masks.ledge_registered(row, column) = 255;
    }
  }
  if (!maps.excess_only.empty()) {
    masks.registered.setTo(0, maps.excess_only);
    masks.ledge_registered.setTo(0, maps.excess_only);
  }
  return masks;
}

namespace {

// The ledge adds material and takes none away, so it can explain any excess along a wall unless the cells it
// adds are seen: most of them measured (not in the shadow of the wall), and most of those nearer the ledge than
// the bed.
bool ledge_is_seen(const ComparisonMaps& maps, const cv::Mat1b& cells, const Registration& registration,
                   const DefectOptions& options) {
  const cv::Mat1f& measured = maps.measured_mm;
  const cv::Mat1f& expected = maps.expected_mm;
  int ledge_cells = 0, seen = 0, fitting = 0;
  for (int row = 0; row < measured.rows; ++row) {
    for (int column = 0; column < measured.cols; ++column) {
      if (cells(row, column) == 0) continue;
      const float here = expected_or_bed(expected, row, column);
      const float ledge =
          shifted_expected(expected, row, column, registration.dx_cells, registration.dy_cells, registration.model);
      if (ledge - here < options.min_depth_mm) continue;
      ++ledge_cells;
      const float value = measured(row, column);
      if (!std::isfinite(value)) continue;
      ++seen;
      if (std::abs(value - ledge) < std::abs(value - here)) ++fitting;
    }
  }
  return seen >= 0.5 * ledge_cells && fitting >= 0.5 * seen;
}

}  // namespace

Registration register_shift(const ComparisonMaps& maps, const cv::Mat1b& cells, ShiftModel model,
                            const GridGeometry& grid, const DefectOptions& options) {
  const cv::Mat1f& measured = maps.measured_mm;
  const cv::Mat1f& expected = maps.expected_mm;
  const int range = static_cast<int>(std::lround(options.max_shift_mm / grid.cell_mm));
  Registration registration;
  registration.model = model;
  int registered_cells = 0;
  const Shift unshifted{0, 0, registration_cost(measured, expected, cells, 0, 0, model, &registered_cells)};
  const Shift shift = range > 0 ? best_shift(measured, expected, cells, range, model) : unshifted;
  registration.dx_cells = shift.dx;
  registration.dy_cells = shift.dy;
  registration.cost_mm = shift.cost;
  // A shift must explain a misfit at least the size of the smallest defect (min_area_mm2 at min_depth_mm), not
  // just a share of the noise of a layer that already fits. It need not explain most of the misfit: after a
  // shift the new layers are where they should be in the camera's view and only the layers below are off.
  registration.explained_mm3 = (unshifted.cost - shift.cost) * registered_cells * (grid.cell_mm * grid.cell_mm);
  const Eigen::Vector2d offset = Eigen::Vector2d(shift.dx, shift.dy) * grid.cell_mm;
  // Along the scan axis the map holds one profile per step: an offset under a step is where the samples fell.
  const double along = std::abs(options.scan_axis == BedAxis::kX ? offset.x() : offset.y());
  const double across = std::abs(options.scan_axis == BedAxis::kX ? offset.y() : offset.x());
  const bool large_enough =
      offset.norm() >= options.min_shift_mm &&
      (across >= options.min_shift_mm || along >= std::max(options.min_shift_mm, options.scan_step_mm) - 1e-6);
  registration.accepted = large_enough && shift.cost < 0.9 * unshifted.cost &&
                          registration.explained_mm3 >= options.min_area_mm2 * options.min_depth_mm;
  if (registration.accepted && model == ShiftModel::kLedge)
    registration.accepted = ledge_is_seen(maps, cells, registration, options);
  return registration;
}

const cv::Mat1f& LayerShift::ledge_beyond(const ComparisonMaps& maps, const DefectOptions& options) const {
  static const cv::Mat1f none;
  if (!ledge_axis) return none;
  return *ledge_axis == options.scan_axis ? maps.beyond_wall_mm : maps.beyond_wall_across_mm;
}

LayerShift find_layer_shift(const ComparisonMaps& maps, const JudgementMasks& masks, const GridGeometry& grid,
                            const DefectOptions& options) {
  const Registration whole = register_shift(maps, masks.registered, ShiftModel::kWhole, grid, options);
  const Registration ledge = register_shift(maps, masks.ledge_registered, ShiftModel::kLedge, grid, options);
  const bool by_ledge = ledge.accepted && (!whole.accepted || ledge.explained_mm3 > whole.explained_mm3);
  LayerShift shift;
  shift.registration = by_ledge ? ledge : whole;
  shift.shift_mm = Eigen::Vector2d(shift.registration.dx_cells, shift.registration.dy_cells) * grid.cell_mm;
  shift.shifted = shift.registration.accepted;
  // Registration moves whole cells, and along the scan axis a cell is placed only to within a step: a shift along
  // it by less than a step shows instead as the ledge just off the walls facing the axis, or on slopes as the
  // model's slope times the shift. The deviation stays unshifted: neither the ledge nor such slopes are judged.
  const auto on_axis = [](BedAxis axis, double offset) {
    return axis == BedAxis::kX ? Eigen::Vector2d(offset, 0.0) : Eigen::Vector2d(0.0, offset);
  };
  const auto try_ledge = [&](const cv::Mat1f& beyond, BedAxis axis) {
    if (shift.shifted || beyond.empty()) return;
    shift.ledge_offset_mm =
        ledge_off_walls(maps.measured_mm, maps.expected_mm, masks.part, masks.checked_or_not, beyond, axis, options);
    if (shift.ledge_offset_mm == 0.0) return;
    shift.shifted = true;
    shift.ledge_axis = axis;
    shift.shift_mm = on_axis(axis, shift.ledge_offset_mm);
  };
  try_ledge(maps.beyond_wall_mm, options.scan_axis);
  if (!shift.shifted && !maps.model_slope.empty()) {
    const double cell_area = grid.cell_mm * grid.cell_mm;
    cv::Mat1b on_part = masks.part.clone();  // judged or not
    if (!maps.excess_only.empty()) on_part.setTo(0, maps.excess_only);
    const SlopeFit fit = fit_shift_on_slopes(maps.measured_mm, maps.expected_mm, on_part, maps.model_slope, options);
    // It must explain the slopes: most of their misfit, to within half the depth threshold, over at least five
    // times the smallest defect's area (a few cells on the flanks of an outline misfit by anything).
    const double explained_mm3 = (fit.cost_before - fit.cost_after) * fit.cells * cell_area;
    if (std::abs(fit.shift_mm) >= options.min_shift_mm && std::abs(fit.shift_mm) <= options.max_shift_mm &&
        fit.cells * cell_area >= 5 * options.min_area_mm2 && fit.cost_after < 0.5 * fit.cost_before &&
        fit.cost_after <= 0.5 * options.min_depth_mm && explained_mm3 >= options.min_area_mm2 * options.min_depth_mm) {
      shift.shifted = true;
      shift.shift_mm = on_axis(options.scan_axis, fit.shift_mm);
    }
  }
  // Across the scan axis registration places a shift to within a cell, but on a small part the cells near its walls,
  // which it leaves out, are most of what changed: the ledge off the walls facing that axis is then the shift.
  try_ledge(maps.beyond_wall_across_mm, across(options.scan_axis));
  return shift;
}

DeviationStatistics deviation_statistics(const ComparisonMaps& maps, const JudgementMasks& masks,
                                         const Registration& registration, const GridGeometry& grid) {
  const cv::Mat1f& measured = maps.measured_mm;
  const double cell_area = grid.cell_mm * grid.cell_mm;
  const int use_dx = registration.accepted ? registration.dx_cells : 0;
  const int use_dy = registration.accepted ? registration.dy_cells : 0;
  DeviationStatistics statistics;
  statistics.deviation_mm = cv::Mat1f(measured.size(), std::numeric_limits<float>::quiet_NaN());
  int checked_cells = 0;
  int measured_cells = 0;
  std::vector<double> part_deviations;
  for (int row = 0; row < measured.rows; ++row) {
    for (int column = 0; column < measured.cols; ++column) {
      if (masks.checked(row, column) == 0) continue;
      ++checked_cells;
      if (!std::isfinite(measured(row, column))) continue;
      ++measured_cells;
      const float deviation =
          measured(row, column) - shifted_expected(maps.expected_mm, row, column, use_dx, use_dy, registration.model);
      statistics.deviation_mm(row, column) = deviation;
      if (masks.part(row, column) != 0 && masks.judged(row, column) != 0) part_deviations.push_back(deviation);
    }
  }
  statistics.coverage = checked_cells > 0 ? static_cast<double>(measured_cells) / checked_cells : 0.0;
  statistics.part = robust_stats(part_deviations);
  std::vector<double> absolute = part_deviations;
  for (auto& value : absolute) value = std::abs(value);
  statistics.median_abs_deviation_mm = absolute.empty() ? 0.0 : robust_stats(absolute).median;
  statistics.measured_part_area_mm2 = static_cast<double>(part_deviations.size()) * cell_area;
  statistics.surface = masks.part & masks.judged;  // the solid surface: judged part cells at least 1 mm inside
  cv::erode(statistics.surface, statistics.surface, disc(static_cast<int>(std::lround(1.0 / grid.cell_mm))));
  std::vector<double> on_surface = finite_values(statistics.deviation_mm, statistics.surface);
  statistics.surface_area_mm2 = static_cast<double>(on_surface.size()) * cell_area;
  if (!on_surface.empty()) {
    const RobustStats signed_stats = robust_stats(on_surface);
    statistics.surface_median_deviation_mm = signed_stats.median;
    statistics.surface_spread_mm = signed_stats.spread;
    for (double& value : on_surface) value = std::abs(value);
    statistics.surface_median_abs_deviation_mm = robust_stats(on_surface).median;
  }
  return statistics;
}

Defect layer_shift_defect(const cv::Mat1b& part, const Eigen::Vector2d& shift_mm, const GridGeometry& grid) {
  Defect defect = over_box_of(part, DefectType::kLayerShift, grid);
  defect.shift_mm = shift_mm;
  defect.area_mm2 = cv::countNonZero(part) * (grid.cell_mm * grid.cell_mm);
  defect.max_deviation_mm = shift_mm.norm();
  defect.mean_deviation_mm = shift_mm.norm();
  defect.centroid_mm += shift_mm;
  return defect;
}

std::optional<Defect> detached_part(const ComparisonMaps& maps, const JudgementMasks& masks,
                                    const cv::Mat1f& deviation_mm, const GridGeometry& grid,
                                    const DefectOptions& options) {
  const cv::Mat1f& measured = maps.measured_mm;
  const double cell_area = grid.cell_mm * grid.cell_mm;
  cv::Mat1b on_bed(measured.size(), static_cast<std::uint8_t>(0));
  int footprint_measured = 0;
  for (int row = 0; row < measured.rows; ++row) {
    for (int column = 0; column < measured.cols; ++column) {
      if (masks.part(row, column) == 0 || masks.checked(row, column) == 0) continue;
      const float deviation = deviation_mm(row, column);
      if (!std::isfinite(deviation)) continue;
      ++footprint_measured;
      if (measured(row, column) <= options.bed_level_mm && deviation <= -options.min_depth_mm)
        on_bed(row, column) = 255;
    }
  }
  const int on_bed_cells = cv::countNonZero(on_bed);
  if (!(on_bed_cells * cell_area >= options.min_area_mm2 &&
        on_bed_cells >= options.detached_fraction * footprint_measured))
    return std::nullopt;
  Defect defect;
  defect.type = DefectType::kDetachedPart;
  const cv::Rect box = cv::boundingRect(on_bed);
  defect.bbox_mm = bbox_of(box, grid);
  defect.area_mm2 = on_bed_cells * cell_area;
  const cv::Moments moments = cv::moments(on_bed, true);
  defect.centroid_mm =
      grid.origin_mm + Eigen::Vector2d(moments.m10 / moments.m00, moments.m01 / moments.m00) * grid.cell_mm;
  double sum = 0.0;
  for (int row = box.y; row < box.y + box.height; ++row) {
    for (int column = box.x; column < box.x + box.width; ++column) {
      if (on_bed(row, column) == 0) continue;
      const float deviation = deviation_mm(row, column);
      sum += deviation;
      if (deviation < defect.max_deviation_mm) defect.max_deviation_mm = deviation;
    }
  }
  defect.mean_deviation_mm = sum / on_bed_cells;
  return defect;
}

namespace {

// One region beyond a threshold as a defect of its kind; nullopt for the ledge of a shift (`ledge_beyond`, signed
// towards the ledge by `ledge_offset_mm`), which is reported as that shift.
std::optional<Defect> classified(Region& region, bool missing, const ComparisonMaps& maps, const cv::Mat1b& part,
                                 const cv::Mat1b& inner, const cv::Mat1f& deviation_mm, const cv::Mat1f& ledge_beyond,
                                 double ledge_offset_mm, double measured_part_area_mm2, const DefectOptions& options) {
  Defect& defect = region.defect;
  double sum = 0.0;
  double measured_sum = 0.0;
  const int cells = static_cast<int>(region.cells.size());
  int on_edge = 0;
  int inside = 0;
  int ledge_cells = 0;  // off the model on the side of a shift's ledge
  const bool by_ledge = !ledge_beyond.empty();
  for (const cv::Point& cell : region.cells) {
    const float deviation = deviation_mm(cell.y, cell.x);
    sum += deviation;
    measured_sum += maps.measured_mm(cell.y, cell.x);
    if (std::abs(deviation) > std::abs(defect.max_deviation_mm)) defect.max_deviation_mm = deviation;
    if (part(cell.y, cell.x) != 0) {
      ++inside;
      if (inner(cell.y, cell.x) == 0) ++on_edge;
    } else if (by_ledge) {
      const float beyond = ledge_beyond(cell.y, cell.x);
      if (std::isfinite(beyond) && beyond * ledge_offset_mm > 0 && std::abs(beyond) <= options.max_shift_mm)
        ++ledge_cells;
    }
  }
  defect.mean_deviation_mm = sum / std::max(cells, 1);
  if (missing && defect.area_mm2 >= options.detached_fraction * measured_part_area_mm2) {
    // Most of the part is low: gone (the bed shows through) or uniformly too low.
    defect.type = measured_sum / std::max(cells, 1) <= 0.5 ? DefectType::kDetachedPart : DefectType::kHeightDrift;
  } else if (missing) {
    defect.type = DefectType::kMissingMaterial;
  } else if (by_ledge && ledge_cells >= 0.8 * cells) {
    return std::nullopt;  // the ledge of the shift, reported as that
  } else {
    // Lifted edges: excess that lies inside the part, along its outline.
    const bool along_edge = inside >= 0.8 * cells && on_edge >= 0.6 * cells;
    defect.type = along_edge ? DefectType::kWarping : DefectType::kExcess;
  }
  return defect;
}

}  // namespace

ThresholdRegions classify_regions(const ComparisonMaps& maps, const JudgementMasks& masks,
                                  const DeviationStatistics& statistics, const LayerShift& shift, bool detached,
                                  const GridGeometry& grid, const DefectOptions& options) {
  const cv::Mat1f& deviation_mm = statistics.deviation_mm;
  ThresholdRegions regions;
  regions.low = cv::Mat1b(deviation_mm.size(), static_cast<std::uint8_t>(0));
  regions.high = cv::Mat1b(deviation_mm.size(), static_cast<std::uint8_t>(0));
  for (int row = 0; row < deviation_mm.rows; ++row) {
    for (int column = 0; column < deviation_mm.cols; ++column) {
      const float deviation = deviation_mm(row, column);
      if (!std::isfinite(deviation)) continue;
      if (deviation <= -options.min_depth_mm && masks.part(row, column) != 0 && masks.judged(row, column) != 0)
        regions.low(row, column) = 255;
      if (deviation >= options.min_excess_mm) regions.high(row, column) = 255;
    }
  }
  cv::Mat1b inner;
  cv::erode(masks.part, inner, disc(static_cast<int>(std::lround(1.5 / grid.cell_mm))));
  const cv::Mat1f& ledge_beyond = shift.ledge_beyond(maps, options);
  const auto add_regions = [&](const cv::Mat1b& mask, bool missing) {
    for (Region& region : regions_of(mask, options.min_area_mm2, DefectType::kMissingMaterial, grid)) {
      if (auto defect = classified(region, missing, maps, masks.part, inner, deviation_mm, ledge_beyond,
                                   shift.ledge_offset_mm, statistics.measured_part_area_mm2, options))
        regions.defects.push_back(*defect);
    }
  };
  if (!detached) add_regions(regions.low, true);
  add_regions(regions.high, false);
  return regions;
}

std::vector<Defect> under_extrusion(const cv::Mat1f& deviation_mm, const JudgementMasks& masks, const cv::Mat1b& away,
                                    const DeviationStatistics& statistics, const GridGeometry& grid,
                                    const DefectOptions& options) {
  cv::Mat1b eligible(deviation_mm.size(), static_cast<std::uint8_t>(0));
  for (int row = 0; row < deviation_mm.rows; ++row) {
    for (int column = 0; column < deviation_mm.cols; ++column) {
      if (masks.part(row, column) != 0 && masks.judged(row, column) != 0 && std::isfinite(deviation_mm(row, column)))
        eligible(row, column) = 255;
    }
  }
  cv::Mat1b near_away;
  cv::dilate(away, near_away, disc(static_cast<int>(std::lround(options.under_extrusion_window_mm / grid.cell_mm))));
  eligible.setTo(0, near_away);
  DefectOptions textured = options;
  textured.under_extrusion_mm =
      std::max(options.under_extrusion_mm, options.under_extrusion_texture_factor * statistics.surface_spread_mm);
  std::vector<Defect> dips = under_extrusion_regions(deviation_mm, eligible, statistics.part.median, grid, textured);
  // A part whose whole top is thin has no dip against its own median; its solid surface reads low against the
  // earlier layers' instead (short of a height drift, which the whole part's median reaches).
  if (dips.empty() && std::abs(statistics.part.median) < options.drift_threshold_mm) {
    if (auto whole = whole_surface_dip(deviation_mm, statistics.surface & eligible, grid, options))
      dips.push_back(*whole);
  }
  return dips;
}

std::optional<Defect> height_drift(const std::vector<Defect>& found, const DeviationStatistics& statistics,
                                   const cv::Mat1b& part, const GridGeometry& grid, const DefectOptions& options) {
  const double measured_part_area = statistics.measured_part_area_mm2;
  const double median = statistics.part.median;
  const bool region_explains = std::any_of(found.begin(), found.end(), [&](const Defect& d) {
    return d.type == DefectType::kDetachedPart || d.type == DefectType::kHeightDrift ||
           d.area_mm2 >= 0.5 * measured_part_area;
  });
  // Judged over at least min_area_mm2, like any region: the median of a few cells is no drift of the part.
  if (!(statistics.part.count > 0 && measured_part_area >= options.min_area_mm2 &&
        std::abs(median) >= options.drift_threshold_mm && !region_explains))
    return std::nullopt;
  Defect defect = over_box_of(part, DefectType::kHeightDrift, grid);
  defect.area_mm2 = measured_part_area;
  defect.max_deviation_mm = median;
  defect.mean_deviation_mm = median;
  return defect;
}

LayerComparison compare_layer(const ComparisonMaps& maps, const GridGeometry& grid, const DefectOptions& options) {
  if (const auto problem = options.check(); !problem.empty()) throw DataError(problem);
  if (const auto problem = maps.check(); !problem.empty()) throw DataError(problem);
  if (!(grid.cell_mm > 0)) throw DataError("compare_layer: cell_mm must be > 0");

  const JudgementMasks masks = judgement_masks(maps, grid, options);
  const LayerShift shift = find_layer_shift(maps, masks, grid, options);
  const DeviationStatistics statistics = deviation_statistics(maps, masks, shift.registration, grid);
  LayerComparison comparison;
  comparison.deviation_mm = statistics.deviation_mm;
  comparison.checked = masks.checked;
  comparison.coverage = statistics.coverage;
  comparison.median_deviation_mm = statistics.part.count > 0 ? statistics.part.median : 0.0;
  comparison.median_abs_deviation_mm = statistics.median_abs_deviation_mm;
  comparison.surface_median_abs_deviation_mm = statistics.surface_median_abs_deviation_mm;
  comparison.surface_median_deviation_mm = statistics.surface_median_deviation_mm;
  comparison.surface_area_mm2 = statistics.surface_area_mm2;
  comparison.shift_mm = shift.shift_mm;

  std::vector<Defect>& defects = comparison.defects;
  if (shift.shifted) defects.push_back(layer_shift_defect(masks.part, shift.shift_mm, grid));
  // A detached part: then the missing regions are that one defect.
  const std::optional<Defect> detached = detached_part(maps, masks, statistics.deviation_mm, grid, options);
  if (detached) defects.push_back(*detached);
  const ThresholdRegions regions =
      classify_regions(maps, masks, statistics, shift, detached.has_value(), grid, options);
  defects.insert(defects.end(), regions.defects.begin(), regions.defects.end());
  if (!detached && !shift.shifted) {
    cv::Mat1b found = cv::Mat1b::zeros(maps.measured_mm.size());
    if (!regions.low.empty()) found |= regions.low;
    if (!regions.high.empty()) found |= regions.high;
    const std::vector<Defect> thin = missing_thin_material(maps, found, grid, options);
    defects.insert(defects.end(), thin.begin(), thin.end());
  }
  if (!detached && statistics.part.count > 0) {
    const std::vector<Defect> dips =
        under_extrusion(statistics.deviation_mm, masks, regions.low | regions.high, statistics, grid, options);
    defects.insert(defects.end(), dips.begin(), dips.end());
  }
  // A uniform offset over the whole part that no region explains: the part grows too low or too high.
  if (auto drift = height_drift(defects, statistics, masks.part, grid, options)) defects.push_back(*drift);
  return comparison;
}

LayerComparison compare_layer(const cv::Mat1f& measured, const cv::Mat1f& expected, const GridGeometry& grid,
                              const DefectOptions& options, const cv::Mat1b& expected_footprint,
                              const cv::Mat1b& not_judged, const cv::Mat1b& excess_only,
                              const cv::Mat1f& beyond_wall_mm, const cv::Mat1f& model_slope,
                              const cv::Mat1f& beyond_wall_across_mm) {
  return compare_layer(ComparisonMaps{measured, expected, expected_footprint, not_judged, excess_only, beyond_wall_mm,
                                      model_slope, beyond_wall_across_mm, cv::Mat1b()},
                       grid, options);
}

double surface_baseline_of(const LayerComparison& comparison, const DefectOptions& options) {
  if (!comparison.defects.empty() || comparison.surface_area_mm2 < least_whole_surface_mm2(options))
    return std::numeric_limits<double>::quiet_NaN();
  return comparison.surface_median_deviation_mm;
}

}  // namespace layerscan::inspect
