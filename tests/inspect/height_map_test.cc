#include "layerscan/inspect/height_map.h"

#include <catch2/catch.hpp>
#include <vector>

#include "layerscan/common/error.h"

using layerscan::inspect::BedHeightMap;

TEST_CASE("bed height map: points average into their cells", "[height_map]") {
  const std::vector<Eigen::Vector3d> points{{0.0, 0.0, 1.0}, {0.1, 0.0, 3.0}, {1.0, 2.0, 5.0}};
  const BedHeightMap map = BedHeightMap::from_points(points, 1.0);
  REQUIRE(map.height_mm.cols == 2);
  REQUIRE(map.height_mm.rows == 3);
  CHECK(map.height_mm(0, 0) == Approx(2.0));
  CHECK(map.height_mm(2, 1) == Approx(5.0));
  CHECK(map.samples(0, 0) == 2);
}

// Issue 15, case 11: a grid is bounded before it is allocated (cell_mm 1e-6 made OpenCV try 23 PB).
TEST_CASE("bed height map: a grid beyond the cell cap is refused before allocating", "[height_map][badarg]") {
  const std::vector<Eigen::Vector3d> points{{0.0, 0.0, 0.0}, {60.0, 40.0, 0.0}};
  CHECK_THROWS_AS(BedHeightMap::from_points(points, 1e-6), layerscan::DataError);
  CHECK_THROWS_WITH(BedHeightMap::from_points(points, 1e-6), Catch::Contains("cell_mm") && Catch::Contains("cells"));
  CHECK(BedHeightMap::from_points(points, 0.05).height_mm.total() == 1201u * 801u);
}
