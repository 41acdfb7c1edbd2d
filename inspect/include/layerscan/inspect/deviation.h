// Comparing a measured height map with the expected one and flagging defects.
//
// Deviation = measured - expected on the cells of the part (plus a margin outside it, to catch blobs and
// spaghetti). Unmeasured cells count neither as good nor as bad: they lower the coverage. Connected regions
// beyond the thresholds become defects, classified as missing material, under-extrusion, excess, layer shift,
// warping, detached part or height drift.
#pragma once

#include <Eigen/Core>
#include <array>
#include <limits>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "layerscan/common/bed_axis.h"
#include "layerscan/inspect/grid.h"

namespace layerscan::inspect {

enum class DefectType {
  kMissingMaterial,
  kUnderExtrusion,
  kExcess,
  kLayerShift,
  kWarping,
  kDetachedPart,
  kHeightDrift
};

std::string to_string(DefectType type);

struct DefectOptions {
  double min_depth_mm = 0.4;  // missing material: measured lower than expected by at least this
  // Missing material where the toolpaths laid the top too thin to judge cell by cell (walls, sparse infill: a
  // clog in the middle of a print): measured cells of ComparisonMaps::laid_top whose highest reading within
  // thin_window_mm (at least scan_step_mm) each way is at least min_thin_depth_mm below what is expected
  // there, in regions of at least min_thin_area_mm2. Material anywhere in the window raises the highest reading,
  // so where a sample lands cannot fake it; deeper and wider than a cell-by-cell defect, since a sagging infill
  // line or a rounded wall edge reads a little low over a line's width.
  // The low lines of a patch are joined over the gaps between them (up to thin_join_mm, sparse infill's spacing)
  // into one region, of which at least min_thin_laid_mm2 are low laid cells.
  double min_thin_depth_mm = 0.6;
  double min_thin_area_mm2 = 4.0;
  double thin_window_mm = 0.4;
  double thin_join_mm = 3.0;
  double min_thin_laid_mm2 = 1.0;
  double min_excess_mm = 0.4;      // excess: higher by at least this
  double min_area_mm2 = 2.0;       // smaller regions are noise
  double outside_margin_mm = 3.0;  // cells this close outside the part are checked for excess
  double max_shift_mm = 3.0;       // layer-shift search range
  double min_shift_mm = 0.3;       // a registration offset at least this large is a layer shift
  // A shift along the scan axis leaves the layers below sticking out of the walls facing it by less than a step,
  // where registration cannot place them. It shows instead as samples off the model (beyond_wall_mm) by at least
  // min_ledge_mm, min_excess_mm above the bed (or brim), on at least min_ledge_share of the lines across the part along
  // one side and on at most a fifth as many on the other (a clean wall's rounded edge stays within a few hundredths of
  // a mm of the model's; a blob or a seam covers a few lines). Across the scan axis, where registration failed (a
  // part so small that the cells near its walls, which registration leaves out, are all that moved), likewise.
  double min_ledge_mm = 0.1;
  double min_ledge_share = 0.2;
  // On the slopes of a cone or a sphere such a shift is fitted from the model's slope along the axis at the
  // samples (model_slope), over the judged-or-not part cells that slope by at least min_fit_slope (on shallower
  // ones the staircase of the layers weighs more than the shift); it must pass a registration's tests.
  double min_fit_slope = 0.3;
  // The profiles are scan_step_mm apart along scan_axis (0: X, 1: Y); 0 means one cell. Along that axis an edge is
  // placed only to within a step, so an offset along it counts as a shift only from one step on.
  double scan_step_mm = 0.0;
  BedAxis scan_axis = BedAxis::kX;
  // Cells not judged take part in the registration where the expected surface is a slope: no two neighbouring
  // cells within step_clearance_mm differ by more than max_slope_step_mm (nearer a step, the scan cannot say
  // which side of it a sample is on).
  double max_slope_step_mm = 0.5;
  double step_clearance_mm = 0.4;
  double drift_threshold_mm = 0.25;  // a uniform offset of the whole part at least this large is height drift
  double detached_fraction = 0.6;    // missing over this share of the part's measured area: detached part
  // A cell of the part measured at most this high is the bare bed showing through: never an infill gap (the
  // bottom layers are below every gap), so it counts for a detached part even where only excess is judged.
  double bed_level_mm = 0.1;
  // Under-extrusion: thin beads leave grooves narrower than a scan's cell, so few cells reach min_depth_mm but the
  // surface reads low on average. A region of the judged part whose mean deviation over a window of
  // under_extrusion_window_mm, taken against the part's median, is at most -under_extrusion_mm, over at least
  // min_under_extrusion_area_mm2 (larger than min_area_mm2: a shallow dip must be wide to be told from noise), seen
  // on two profiles at least and over a window across them (a profile that runs along the groove between two beads
  // reads low all along; a row of pits along one bead is a line, not a thin layer).
  // A real printed top has texture of its own (bead ridges, pillowing, speckle: the study's real staircase reads a
  // robust spread of 0.046-0.061 mm on its flat levels): a dip must also be under_extrusion_texture_factor times the
  // robust spread of the layer's solid-surface deviations deep to be told from it (0: the fixed threshold only).
  double under_extrusion_mm = 0.06;
  double under_extrusion_texture_factor = 2.5;
  double under_extrusion_window_mm = 2.0;
  double min_under_extrusion_area_mm2 = 9.0;
  // A part whose whole top is thin has no dip against its own median. Its solid surface reads low instead, against
  // what the same part's solid surface read on earlier layers: surface_baseline_mm, the median deviation of its
  // first solid surface without a defect (LayerComparison::surface_median_deviation_mm), set by the job; NaN: none. A
  // median at least under_extrusion_mm below it, over at least half min_under_extrusion_area_mm2, is an
  // under-extrusion of the whole top. A uniform offset from the start (a Z offset, the bed reference) is no
  // defect; past drift_threshold_mm it is a height drift.
  double surface_baseline_mm = std::numeric_limits<double>::quiet_NaN();

  std::string check() const;
};

struct Defect {
  DefectType type = DefectType::kMissingMaterial;
  std::array<double, 4> bbox_mm{0, 0, 0, 0};  // xmin, ymin, xmax, ymax in bed coordinates
  double area_mm2 = 0.0;
  double max_deviation_mm = 0.0;  // signed, largest magnitude in the region
  double mean_deviation_mm = 0.0;
  Eigen::Vector2d centroid_mm{0, 0};
  Eigen::Vector2d shift_mm{0, 0};  // LayerShift: the offset of the measured footprint
  int track_id = 0;                // DefectTracker: the physical defect this sighting is of (0: not tracked)
};

struct LayerComparison {
  cv::Mat1f deviation_mm;  // measured - expected; NaN where unmeasured or outside part + margin
  cv::Mat1b checked;       // 255 where the cell belongs to the part or its margin (judged, or checked for excess)
  double coverage = 0.0;   // measured share of the checked cells
  double median_deviation_mm = 0.0;
  double median_abs_deviation_mm = 0.0;
  // Height accuracy on solid surfaces: the median |deviation| over the judged part cells at least 1 mm inside the
  // judged region (the flanks of the beads at an outline, or a lone band of perimeters, are no surface), and the
  // area of those cells (0 when the layer has no such surface), and their median signed deviation.
  double surface_median_abs_deviation_mm = 0.0;
  double surface_median_deviation_mm = 0.0;
  double surface_area_mm2 = 0.0;
  Eigen::Vector2d shift_mm{0, 0};  // best registration offset of the measured part onto the expected
  std::vector<Defect> defects;
};

// The maps of one layer that compare_layer judges, all of one size on one grid (the optional ones may be empty).
// `measured_mm` and `expected_mm`: NaN marks unmeasured (measured) / no material (expected). `footprint` (255 =
// part) defaults to the cells where expected is finite and above zero. `not_judged` (255 = skip) removes cells from
// the check altogether (e.g. cells on a wall the scan cannot place): they count neither for coverage nor for defects
// (those on a slope, away from any step of `expected`, still take part in the layer-shift registration).
// `excess_only` marks cells whose expected height is uncertain, e.g. the gaps a slicer leaves in sparse infill:
// they are checked for excess (a blob is a blob) but never for missing material, and take no part in the
// registration or the statistics. `beyond_wall_mm` (NaN elsewhere): for measured cells whose sample lies off the
// model near a wall facing the scan axis, the sample's signed distance from that wall along the axis (> 0: on the
// wall's + side; ExpectedLayer::beyond_wall_mm). `model_slope` (NaN elsewhere): for measured cells on the model,
// its slope along the scan axis at the sample (ExpectedLayer::model_slope). They find the shifts along that axis
// that registration, which moves whole cells, cannot place to within a step. `beyond_wall_across_mm`: the same
// distances across the scan axis (ExpectedLayer::beyond_wall_across_mm), for a shift of a part too small for
// registration to see.
struct ComparisonMaps {
  cv::Mat1f measured_mm;
  cv::Mat1f expected_mm;
  cv::Mat1b footprint;
  cv::Mat1b not_judged;
  cv::Mat1b excess_only;
  cv::Mat1f beyond_wall_mm;
  cv::Mat1f model_slope;
  cv::Mat1f beyond_wall_across_mm;
  // ExpectedLayer::laid_top: where the toolpaths laid this layer's top however thin (empty: not judged there).
  cv::Mat1b laid_top;

  std::string check() const;  // "" or what does not fit
};

// The comparison of one layer, in named stages (comparison_stages.h): judgement masks, registration, deviation
// statistics, detached part, region classification, under-extrusion, height drift.
// Throws DataError on size mismatch or bad options.
LayerComparison compare_layer(const ComparisonMaps& maps, const GridGeometry& grid, const DefectOptions& options);

// The same with the maps as positional arguments (ComparisonMaps in that order).
LayerComparison compare_layer(const cv::Mat1f& measured, const cv::Mat1f& expected, const GridGeometry& grid,
                              const DefectOptions& options, const cv::Mat1b& expected_footprint = cv::Mat1b(),
                              const cv::Mat1b& not_judged = cv::Mat1b(), const cv::Mat1b& excess_only = cv::Mat1b(),
                              const cv::Mat1f& beyond_wall_mm = cv::Mat1f(), const cv::Mat1f& model_slope = cv::Mat1f(),
                              const cv::Mat1f& beyond_wall_across_mm = cv::Mat1f());

// What a compared layer gives as DefectOptions::surface_baseline_mm for the layers after it: its solid surface's
// median deviation, if it has no defect and enough solid surface to judge a whole top by; NaN otherwise.
double surface_baseline_of(const LayerComparison& comparison, const DefectOptions& options);

}  // namespace layerscan::inspect
