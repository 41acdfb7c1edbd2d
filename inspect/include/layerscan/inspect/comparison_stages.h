// The stages of compare_layer (deviation.h), in the order it runs them. Each takes what the stages before it
// found and is tested on its own (tests/inspect/comparison_stages_test.cc).
//
//   judgement_masks      which cells are part, checked, judged, and which take part in each registration
//   find_layer_shift     registration strategies: whole or ledge model (register_shift), the ledge off the walls
//                        (ledge_off_walls), the slope fit (fit_shift_on_slopes)
//   deviation_statistics measured - expected after the shift, coverage, medians, the solid surface
//   detached_part        the bare bed showing through most of the part
//   classify_regions     connected regions beyond the thresholds: missing, excess, warping (or the part itself)
//   under_extrusion      wide shallow dips, and a whole top reading low against the baseline
//   height_drift         a uniform offset of the part that no region explains
#pragma once

#include <Eigen/Core>
#include <opencv2/core.hpp>
#include <optional>
#include <vector>

#include "layerscan/inspect/deviation.h"
#include "layerscan/inspect/grid.h"
#include "layerscan/inspect/levels.h"

namespace layerscan::inspect {

// Judgement masks (255 = yes), all of the maps' size.
struct JudgementMasks {
  cv::Mat1b part;              // the footprint, or where the expected surface is above 0.05 mm
  cv::Mat1b checked_or_not;    // the part and its outside margin (DefectOptions::outside_margin_mm)
  cv::Mat1b checked;           // checked_or_not less the not-judged cells (LayerComparison::checked)
  cv::Mat1b judged;            // checked less the excess-only cells: judged for missing material too
  cv::Mat1b registered;        // the cells the whole-model registration compares (slopes, away from steps)
  cv::Mat1b ledge_registered;  // the cells the ledge-model registration compares
};
JudgementMasks judgement_masks(const ComparisonMaps& maps, const GridGeometry& grid, const DefectOptions& options);

// What the camera sees of the part if its layers are shifted by (dx, dy) cells. Whole: the expected surface moved
// (on a cone or a pyramid the layers below the top are its slopes, and they are what shows). Ledge: only the layers
// below are moved, and the new ones stand where they belong (the camera lost the steps with the nozzle), so on a
// prismatic part the old layers stick out as a ledge along the walls facing away from the shift.
enum class ShiftModel { kWhole, kLedge };

struct Registration {
  ShiftModel model = ShiftModel::kWhole;
  int dx_cells = 0;  // the best integer cell shift of the expected surface onto the measured one
  int dy_cells = 0;
  double cost_mm = 0.0;        // mean |measured - shifted expected| (clipped at 2 mm) at that shift
  double explained_mm3 = 0.0;  // how much misfit the shift explains against none
  bool accepted = false;       // large enough, explains enough (and for the ledge model: its ledge is seen)
};
// One registration strategy over `cells`, searched within DefectOptions::max_shift_mm.
Registration register_shift(const ComparisonMaps& maps, const cv::Mat1b& cells, ShiftModel model,
                            const GridGeometry& grid, const DefectOptions& options);

// A layer shift along `axis`, seen by the ledge the layers below leave along the walls facing that
// axis (see DefectOptions::min_ledge_mm); `beyond_wall_mm` holds the samples' distances off those walls along it.
// Its lines: those across the part (rows for X) that hold a sample off the model by at least min_ledge_mm, at
// least min_excess_mm above what is expected there (the bed, or a brim the toolpaths laid). Returns the offset
// along the axis, signed towards the ledge (the median over those lines of the widest ledge seen on each: the
// shift is at least that), or 0 when there is no such ledge.
double ledge_off_walls(const cv::Mat1f& measured, const cv::Mat1f& expected, const cv::Mat1b& part,
                       const cv::Mat1b& checked, const cv::Mat1f& beyond_wall_mm, BedAxis axis,
                       const DefectOptions& options);

// A shift s along the scan axis fitted on slopes, where the measured surface reads expected - slope * s: least
// squares over `cells` that are measured and slope by at least min_fit_slope (deviations clipped at 2 mm), with
// the mean |deviation| before and after it.
struct SlopeFit {
  double shift_mm = 0.0;
  double cost_before = 0.0;
  double cost_after = 0.0;
  int cells = 0;
};
SlopeFit fit_shift_on_slopes(const cv::Mat1f& measured, const cv::Mat1f& expected, const cv::Mat1b& cells,
                             const cv::Mat1f& model_slope, const DefectOptions& options);

// The layer's shift: a registration if one is accepted (the ledge model's when it explains more), else the ledge
// off the walls facing the scan axis, else the slope fit, else the ledge off the walls across it.
struct LayerShift {
  Registration registration;          // the registration chosen (accepted or not): the deviation is taken after it
  bool shifted = false;               // a layer shift is reported
  Eigen::Vector2d shift_mm{0, 0};     // LayerComparison::shift_mm (the registration's offset when not shifted)
  std::optional<BedAxis> ledge_axis;  // seen by its ledge off the walls facing this axis (none: not by a ledge)
  double ledge_offset_mm = 0.0;       // that ledge's offset along ledge_axis, signed towards the ledge
  // The distances off the walls the ledge was seen on (ComparisonMaps::beyond_wall_mm or beyond_wall_across_mm);
  // empty unless seen by a ledge.
  const cv::Mat1f& ledge_beyond(const ComparisonMaps& maps, const DefectOptions& options) const;
};
LayerShift find_layer_shift(const ComparisonMaps& maps, const JudgementMasks& masks, const GridGeometry& grid,
                            const DefectOptions& options);

// Deviation after the shift (so a shifted layer is not also reported as missing + excess crescents) and its
// statistics (LayerComparison's fields of the same names).
struct DeviationStatistics {
  cv::Mat1f deviation_mm;  // measured - shifted expected on the measured checked cells, NaN elsewhere
  double coverage = 0.0;
  RobustStats part;  // of the deviations of the judged, measured part cells
  double median_abs_deviation_mm = 0.0;
  double measured_part_area_mm2 = 0.0;  // of those cells
  cv::Mat1b surface;                    // the solid surface: judged part cells at least 1 mm inside
  double surface_median_abs_deviation_mm = 0.0;
  double surface_median_deviation_mm = 0.0;
  double surface_spread_mm = 0.0;  // robust spread (1.4826 MAD about the median): the surface's own texture
  double surface_area_mm2 = 0.0;
};
DeviationStatistics deviation_statistics(const ComparisonMaps& maps, const JudgementMasks& masks,
                                         const Registration& registration, const GridGeometry& grid);

// The layer shift as a defect: over the part's box, centred on it moved by the shift.
Defect layer_shift_defect(const cv::Mat1b& part, const Eigen::Vector2d& shift_mm, const GridGeometry& grid);

// A detached part: the bare bed (measured at most bed_level_mm, min_depth_mm low) shows through at least
// detached_fraction of the part's measured footprint, the cells of sparse infill included (a gap in it never
// reaches the bed), over at least min_area_mm2.
std::optional<Defect> detached_part(const ComparisonMaps& maps, const JudgementMasks& masks,
                                    const cv::Mat1f& deviation_mm, const GridGeometry& grid,
                                    const DefectOptions& options);

// Connected regions beyond the thresholds: `low` (judged part cells min_depth_mm low: missing material, or, over
// detached_fraction of the measured part, a detached part or a height drift; not reported when `detached`) and
// `high` (checked cells min_excess_mm high: excess, or warping along the outline; the ledge of a shift seen by
// its ledge is that shift).
struct ThresholdRegions {
  cv::Mat1b low;
  cv::Mat1b high;
  std::vector<Defect> defects;  // the low regions' first, then the high ones'
};
// Missing material where the toolpaths laid the top too thin to judge cell by cell (DefectOptions::
// min_thin_depth_mm): regions of laid_top cells, neither judged nor in `found`, whose highest reading within the
// window is that far below what is expected; max_deviation_mm is the deepest such shortfall.
std::vector<Defect> missing_thin_material(const ComparisonMaps& maps, const cv::Mat1b& found, const GridGeometry& grid,
                                          const DefectOptions& options);

ThresholdRegions classify_regions(const ComparisonMaps& maps, const JudgementMasks& masks,
                                  const DeviationStatistics& statistics, const LayerShift& shift, bool detached,
                                  const GridGeometry& grid, const DefectOptions& options);

// Under-extrusion: a wide, shallow dip of the judged part, taken against the part's median (a uniform offset is
// a height drift), away from `away` (the holes and excess found: a dip around them is theirs, e.g. the gaps a
// bridge leaves over sparse infill, and a blob's foot is not under-extruded); where there is none and the part's
// median is short of a drift, a whole solid top reading under_extrusion_mm below DefectOptions::surface_baseline_mm.
std::vector<Defect> under_extrusion(const cv::Mat1f& deviation_mm, const JudgementMasks& masks, const cv::Mat1b& away,
                                    const DeviationStatistics& statistics, const GridGeometry& grid,
                                    const DefectOptions& options);

// A uniform offset of the whole part (its median at least drift_threshold_mm, over at least min_area_mm2) that no
// defect already `found` explains (a detached part, a height drift, a region of half the measured part).
std::optional<Defect> height_drift(const std::vector<Defect>& found, const DeviationStatistics& statistics,
                                   const cv::Mat1b& part, const GridGeometry& grid, const DefectOptions& options);

}  // namespace layerscan::inspect
