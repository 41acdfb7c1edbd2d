// Height maps. Unmeasured cells are never zero: they carry NaN and a state that says why.
//  * StepHeightMap: one row of cells per scan step, one cell per image row (what a legacy folder gives).
//  * BedHeightMap: a grid in bed millimetres, filled from 3-D points, for when geometry and step are known.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

namespace layerscan::inspect {

// Grids in bed millimetres (height maps, expected heights, registration fields) hold at most this many cells: a
// 220 mm bed at 0.05 mm is 19.4 million. Sizes come from profiles and models, so they are checked before allocating.
inline constexpr double kMaxGridCells = 20e6;

// Throws DataError("<what>: a grid of C x R cells is more than ...") unless 0 <= columns, rows and
// columns * rows <= kMaxGridCells. Takes doubles so that sizes are checked before any narrowing to int.
void check_grid_size(double columns, double rows, const std::string& what);

enum class CellState : std::uint8_t {
  kValid = 0,
  kOccluded = 1,     // the reference saw the laser on this row but the scan did not (laser shadow, camera occlusion)
  kNoReference = 2,  // the reference itself had no line on this row: nothing to measure against
  kRejected = 3,     // a line was found but failed a plausibility check (ambiguous peak, height out of range)
};

std::string to_string(CellState state);

struct StepHeightMap {
  double step_mm = 1.0;
  cv::Mat1f height_mm;        // steps x image rows; NaN unless Valid
  cv::Mat1f displacement_px;  // drift-corrected displacement; NaN unless Valid
  cv::Mat1b state;            // CellState per cell

  StepHeightMap() = default;
  StepHeightMap(int steps, int rows, double step_mm);
  int steps() const { return height_mm.rows; }
  int image_rows() const { return height_mm.cols; }
  int count(CellState cell_state) const;
  double valid_fraction() const;
};

struct BedHeightMap {
  Eigen::Vector2d origin_mm{0, 0};  // bed coordinates of the centre of cell (0, 0)
  double cell_mm = 1.0;
  cv::Mat1f height_mm;  // NaN where no point fell
  cv::Mat1w samples;    // points averaged into each cell

  // A grid covering the points' XY extent (plus half a cell) at `cell_mm`; empty when there are no points.
  static BedHeightMap from_points(const std::vector<Eigen::Vector3d>& points_mm, double cell_mm);
  double coverage() const;  // fraction of cells with at least one sample
};

struct ColourScale {
  double min_mm = 0.0;
  double max_mm = 1.0;
};

// A colour picture of a height field with a scale bar in mm. `column_scale` / `row_scale` stretch each cell to
// keep physical proportions (nearest neighbour: no invented detail). Invalid cells are drawn dark grey.
// `cells` is indexed [row][column] of the picture (for a StepHeightMap pass its transpose: steps across).
cv::Mat render_height_image(const cv::Mat1f& cells, double column_scale, double row_scale, const ColourScale& scale,
                            const std::string& title);

// Robust range for a colour scale: [percentile 1, percentile 99] of the finite values, widened to at least 1 mm.
ColourScale robust_colour_scale(const cv::Mat1f& values);

}  // namespace layerscan::inspect
