#include "layerscan/inspect/layer_inspector.h"

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <utility>

#include "layerscan/common/error.h"
#include "layerscan/common/text.h"
#include "layerscan/inspect/model.h"

namespace layerscan::inspect {

cv::Mat1b wall_cells(const cv::Mat1f& expected_mm, double step_mm) {
  cv::Mat1f surface = expected_mm.clone();
  cv::patchNaNs(surface, 0.0);
  cv::Mat1f highest, lowest;
  const cv::Mat kernel = cv::getStructuringElement(cv::MORPH_RECT, cv::Size(3, 3));
  cv::dilate(surface, highest, kernel, cv::Point(-1, -1), 1, cv::BORDER_REPLICATE);
  cv::erode(surface, lowest, kernel, cv::Point(-1, -1), 1, cv::BORDER_REPLICATE);
  return (highest - lowest) > step_mm;
}

ExpectedLayer expected_from_heights(const cv::Mat1f& expected_mm, double wall_step_mm, int scan_band_cells,
                                    BedAxis scan_axis) {
  ExpectedLayer expected;
  expected.expected_mm = expected_mm;
  expected.not_judged = wall_cells(expected_mm, wall_step_mm);
  if (scan_band_cells > 0) {
    const int span = 2 * scan_band_cells + 1;
    const cv::Size along = scan_axis == BedAxis::kX ? cv::Size(span, 1) : cv::Size(1, span);
    cv::dilate(expected.not_judged, expected.not_judged, cv::getStructuringElement(cv::MORPH_RECT, along));
  }
  return expected;
}

std::vector<bool> DefectTracker::add(const LayerResult& layer) {
  std::vector<bool> started;
  last_ids_.clear();
  if (layer.id.is_reference()) return started;  // the bare bed is not judged
  const auto overlap = [](const std::array<double, 4>& a, const std::array<double, 4>& b) {
    return a[0] <= b[2] && b[0] <= a[2] && a[1] <= b[3] && b[1] <= a[3];
  };
  for (const Defect& defect : layer.comparison.defects) {
    const std::string type = to_string(defect.type);
    auto track = std::find_if(tracks_.begin(), tracks_.end(), [&](const DefectTrack& t) {
      return t.type == type && (t.centroid_mm - defect.centroid_mm).norm() <= radius_mm_;
    });
    if (track == tracks_.end()) {
      track = std::find_if(tracks_.begin(), tracks_.end(), [&](const DefectTrack& t) {
        return t.type == type && overlap(t.last_bbox_mm, defect.bbox_mm);
      });
    }
    started.push_back(track == tracks_.end());
    if (track == tracks_.end()) {
      DefectTrack fresh;
      fresh.id = static_cast<int>(tracks_.size()) + 1;
      fresh.type = type;
      fresh.first_layer = layer.id.index();
      fresh.first_z_mm = layer.z_mm;
      fresh.extent_mm = defect.bbox_mm;
      tracks_.push_back(fresh);
      track = tracks_.end() - 1;
    }
    if (track->last_layer != layer.id.index() || track->layers == 0) {
      ++track->layers;
      track->seen_on.push_back(layer.id.index());
    }
    track->last_layer = layer.id.index();
    track->centroid_mm = defect.centroid_mm;
    track->last_bbox_mm = defect.bbox_mm;
    last_ids_.push_back(track->id);
    if (defect.area_mm2 > track->max_area_mm2) {
      track->max_area_mm2 = defect.area_mm2;
      track->largest_on = layer.id.index();
    }
    for (int i = 0; i < 2; ++i) {
      track->extent_mm[i] = std::min(track->extent_mm[i], defect.bbox_mm[i]);
      track->extent_mm[i + 2] = std::max(track->extent_mm[i + 2], defect.bbox_mm[i + 2]);
    }
    if (std::abs(defect.max_deviation_mm) > std::abs(track->worst_deviation_mm)) {
      track->worst_deviation_mm = defect.max_deviation_mm;
    }
  }
  return started;
}

std::string LayerInspectorOptions::check() const {
  if (auto problem = defects.check(); !problem.empty()) return problem;
  if (std::isnan(bed_drift_limit_mm)) return "inspection: bed_drift_limit_mm must be a number";
  if (!(track_radius_mm >= 0)) return "inspection: track_radius_mm must be >= 0";
  return {};
}

LayerInspector::LayerInspector(LayerInspectorOptions options)
    : options_(std::move(options)),
      surface_baseline_mm_(options_.defects.surface_baseline_mm),
      tracker_(options_.track_radius_mm) {
  if (auto problem = options_.check(); !problem.empty()) throw DataError(problem);
}

ExpectedLayer LayerInspector::expected_surface(const Model* model, const ToolpathRaster& toolpaths,
                                               const MeasuredSurface& measured, double z_printed_mm,
                                               double layer_height_mm) const {
  if (model == nullptr) {
    return expected_from_toolpaths(toolpaths, measured.grid, measured.sample_positions_mm, layer_height_mm,
                                   options_.expected);
  }
  return expected_for_layer(*model, toolpaths, measured.grid, measured.sample_positions_mm, z_printed_mm,
                            layer_height_mm, options_.expected);
}

namespace {

// The median of the measured cells of the bare bed around the part (no material expected, off the footprint),
// when there are more than 50 of them.
std::optional<double> bare_bed_median_mm(const cv::Mat1f& measured_mm, const ExpectedLayer& expected) {
  std::vector<double> bed_cells;
  for (int row = 0; row < measured_mm.rows; ++row) {
    for (int column = 0; column < measured_mm.cols; ++column) {
      if (std::isfinite(measured_mm(row, column)) && !std::isfinite(expected.expected_mm(row, column)) &&
          (expected.footprint.empty() || expected.footprint(row, column) == 0)) {
        bed_cells.push_back(measured_mm(row, column));
      }
    }
  }
  if (bed_cells.size() <= 50) return std::nullopt;
  std::nth_element(bed_cells.begin(), bed_cells.begin() + static_cast<std::ptrdiff_t>(bed_cells.size() / 2),
                   bed_cells.end());
  return bed_cells[bed_cells.size() / 2];
}

double median_in_place(std::vector<double>& values) {
  const auto middle = values.begin() + static_cast<std::ptrdiff_t>(values.size() / 2);
  std::nth_element(values.begin(), middle, values.end());
  return *middle;
}

constexpr int kFlipMinCells = 100;
constexpr double kFlipMinExpectedMm = 0.15;    // a first layer is 0.2 mm or more; below, noise could decide
constexpr double kFlipResidualRatio = 0.5;     // flipped residual below half the direct one ...
constexpr double kFlipMarginOfExpected = 0.5;  // ... and lower by at least half the expected height

}  // namespace

ImageFlipCheck check_image_flip(const cv::Mat1f& measured_mm, const ExpectedLayer& expected) {
  ImageFlipCheck check;
  const cv::Mat1f& expected_mm = expected.expected_mm;
  if (measured_mm.empty() || measured_mm.size() != expected_mm.size()) return check;
  const auto marked = [](const cv::Mat1b& mask, int row, int column) {
    return !mask.empty() && mask(row, column) != 0;
  };
  if (const std::optional<double> bed = bare_bed_median_mm(measured_mm, expected)) check.bed_mm = *bed;
  std::vector<double> heights, readings, direct, flipped;
  for (int row = 0; row < measured_mm.rows; ++row) {
    for (int column = 0; column < measured_mm.cols; ++column) {
      const float e = expected_mm(row, column);
      const float m = measured_mm(row, column);
      if (!std::isfinite(e) || !(e > 0.0f) || !std::isfinite(m)) continue;
      if (marked(expected.not_judged, row, column) || marked(expected.excess_only, row, column)) continue;
      const double height = m - check.bed_mm;
      heights.push_back(e);
      readings.push_back(height);
      direct.push_back(std::abs(height - e));
      flipped.push_back(std::abs(-height - e));
    }
  }
  check.cells = static_cast<int>(heights.size());
  if (check.cells == 0) return check;
  check.expected_mm = median_in_place(heights);
  check.measured_mm = median_in_place(readings);
  check.direct_residual_mm = median_in_place(direct);
  check.flipped_residual_mm = median_in_place(flipped);
  check.conclusive = check.cells >= kFlipMinCells && check.expected_mm >= kFlipMinExpectedMm;
  check.flipped = check.conclusive && check.flipped_residual_mm < kFlipResidualRatio * check.direct_residual_mm &&
                  check.direct_residual_mm - check.flipped_residual_mm >= kFlipMarginOfExpected * check.expected_mm;
  return check;
}

void LayerInspector::check_image_flip_once(const MeasuredSurface& measured, const ExpectedLayer& expected) {
  if (!options_.detect_image_flip || image_flip_checked_) return;
  const ImageFlipCheck flip = check_image_flip(measured.height_mm, expected);
  image_flip_checked_ = flip.conclusive;
  if (!flip.flipped) return;
  setup_error_ = "the camera image looks mirrored (flipped left to right): where the part should stand " +
                 format_trimmed(flip.expected_mm, 2) + " mm above the bed it reads " +
                 format_trimmed(flip.measured_mm, 2) + " mm (median residual " +
                 format_trimmed(flip.direct_residual_mm, 3) + " mm, " + format_trimmed(flip.flipped_residual_mm, 3) +
                 " mm sign-reversed); set camera.mount.mirrored the other way in the scanner profile";
}

std::vector<bool> LayerInspector::inspect(const MeasuredSurface& measured, const ExpectedLayer& expected,
                                          LayerResult& layer) {
  layer.grid = measured.grid;
  layer.measured_mm = measured.height_mm;
  layer.expected_mm = expected.expected_mm;
  // Hatched in the pictures: not judged for missing material.
  layer.not_judged = expected.excess_only.empty() ? expected.not_judged : (expected.not_judged | expected.excess_only);
  DefectOptions defect_options = options_.defects;
  defect_options.surface_baseline_mm = surface_baseline_mm_;
  layer.comparison =
      compare_layer(ComparisonMaps{measured.height_mm, expected.expected_mm, expected.footprint, expected.not_judged,
                                   expected.excess_only, expected.beyond_wall_mm, expected.model_slope,
                                   expected.beyond_wall_across_mm, expected.laid_top},
                    measured.grid, defect_options);
  check_image_flip_once(measured, expected);
  if (!setup_error_.empty()) {  // the measurement is known wrong: no defects, no baseline from it
    layer.setup_error = setup_error_;
    layer.comparison.defects.clear();
  } else if (!std::isfinite(surface_baseline_mm_)) {
    surface_baseline_mm_ = surface_baseline_of(layer.comparison, defect_options);
  }

  if (std::isfinite(options_.bed_drift_limit_mm)) {
    const std::optional<double> bed_offset = bare_bed_median_mm(measured.height_mm, expected);
    if (bed_offset && std::abs(*bed_offset) > options_.bed_drift_limit_mm) {
      layer.notes.push_back("the bare bed around the part reads " + format_trimmed(*bed_offset, 3) +
                            " mm: the bed reference may have drifted (re-scan it)");
    }
  }
  std::vector<bool> started = tracker_.add(layer);
  for (std::size_t i = 0; i < layer.comparison.defects.size() && i < tracker_.last_ids().size(); ++i) {
    layer.comparison.defects[i].track_id = tracker_.last_ids()[i];
  }
  return started;
}

}  // namespace layerscan::inspect
