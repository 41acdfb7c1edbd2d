// The grid of a layer's height maps, in bed millimetres.
#pragma once

#include <Eigen/Core>

namespace layerscan::inspect {

// A grid in bed millimetres shared by the measured and expected maps: cell (row, column) has its centre at
// origin + (column, row) * cell_mm.
struct GridGeometry {
  Eigen::Vector2d origin_mm{0, 0};
  double cell_mm = 0.2;

  Eigen::Vector2d centre_of(int row, int column) const { return origin_mm + Eigen::Vector2d(column, row) * cell_mm; }
};

}  // namespace layerscan::inspect
