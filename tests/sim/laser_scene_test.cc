// The virtual scanner's renderer and the inspection agree on geometry: a block of known height, rendered and
// measured with the same camera and laser model, reads its height.
#include <catch2/catch.hpp>

#include <cmath>

#include "layerscan/inspect/laser_line.h"
#include "layerscan/inspect/triangulation.h"
#include "layerscan/sim/laser_scene.h"

using namespace layerscan;

namespace {

// A 10 mm block, 20 x 30 mm, its near edge 2 mm into the sheet's path.
double block(double x, double y) { return (x >= 2.0 && x < 22.0 && std::abs(y) < 15.0) ? 10.0 : 0.0; }

sim::LaserAppearance appearance() {
  sim::LaserAppearance looks;
  looks.noise_sigma = 2.0;
  looks.jpeg_quality = 90;
  return looks;
}

}  // namespace

TEST_CASE("rendered block reads 10 mm through the study's reverse geometry", "[scene]") {
  const sim::LaserCamera camera;  // the study's optics: 850 px, 37.3 mm baseline, 65 degrees, 80 mm
  const sim::HeightField bed{[](double, double) { return 0.0; }, 0.0};
  const sim::HeightField scene{block, 10.0};
  sim::CameraPose pose;
  pose.x_mm = 10.0;  // the sheet meets the bed under the camera; the block top is lit at x = 10 - 4.66
  const cv::Mat reference = sim::render_laser_frame(bed, pose, camera, appearance(), 1);
  const cv::Mat scan = sim::render_laser_frame(scene, pose, camera, appearance(), 2);

  inspect::LineExtractionOptions options;
  const auto reference_line = inspect::extract_laser_line(reference, options);
  const auto scan_line = inspect::extract_laser_line(scan, options);
  const inspect::ReverseGeometry geometry{80.0, 37.3, 850.2 / 80.0};
  int top_rows = 0;
  int bed_rows = 0;
  for (int row = 0; row < 480; ++row) {
    const auto& r = reference_line.rows[static_cast<std::size_t>(row)];
    const auto& s = scan_line.rows[static_cast<std::size_t>(row)];
    REQUIRE(r.valid);
    if (!s.valid) continue;
    const double height = geometry.height_mm(r.column_px - s.column_px);
    const double y_at_top = (row - camera.cy_px) * (80.0 - 10.0) / 850.2;
    if (std::abs(y_at_top) < 14.0) {
      CHECK(height == Approx(10.0).margin(0.05));
      ++top_rows;
    } else if (std::abs(y_at_top) > 15.5) {
      CHECK(height == Approx(0.0).margin(0.05));
      ++bed_rows;
    }
  }
  CHECK(top_rows > 300);
  CHECK(bed_rows > 20);
}

TEST_CASE("the camera rides on the head: the pinhole + laser-plane model reads the block at any head height",
          "[scene]") {
  const sim::LaserCamera camera;
  const sim::HeightField scene{block, 10.0};
  const inspect::ReverseGeometry geometry{80.0, 37.3, 850.2 / 80.0};
  const auto triangulator =
      inspect::triangulator_from_reverse_geometry(geometry, 640, 480, camera.cx_px, camera.cy_px, camera.cx_px);
  // The sheet crosses the optical axis 80 mm below the camera, so a surface is in view when it lies roughly
  // 55 to 100 mm below it.
  for (const double camera_height : {70.0, 90.0, 100.0}) {
    INFO("camera height " << camera_height);
    sim::CameraPose pose;
    pose.height_mm = camera_height;
    // Put the lit line on the block top: the sheet reaches z = 10 at x = -37.3 + (H - 10) / tan(65 deg).
    pose.x_mm = 12.0 + 37.3 - (camera_height - 10.0) / std::tan(65.0 * M_PI / 180.0);
    const auto line = inspect::extract_laser_line(sim::render_laser_frame(scene, pose, camera, appearance(), 3),
                                                  inspect::LineExtractionOptions{});
    int measured = 0;
    for (int row = 100; row < 380; ++row) {
      const auto& s = line.rows[static_cast<std::size_t>(row)];
      if (!s.valid) continue;
      const auto height = triangulator.height_mm(s.column_px, row, camera_height);
      REQUIRE(height);
      if (std::abs((row - camera.cy_px) * (camera_height - 10.0) / 850.2) < 14.0) {
        CHECK(*height == Approx(10.0).margin(0.05));
        ++measured;
      }
    }
    CHECK(measured > 200);
  }
}

TEST_CASE("a lit wall hidden from the camera is unmeasured, not a height", "[scene]") {
  const sim::LaserCamera camera;
  const sim::HeightField scene{block, 10.0};
  double x, y, z, column;
  sim::CameraPose pose;
  // With the camera at x = 5 the sheet strikes the block's near wall (x = 2) at z = 6.4; the block's top edge
  // stands between that point and the camera.
  pose.x_mm = 5.0;
  CHECK_FALSE(sim::lit_point_for_row(scene, pose, camera, 240.0, x, y, z, column));
  // At x = 12 the sheet lights the top at 10 mm, nearer the emitter than under the camera.
  pose.x_mm = 12.0;
  REQUIRE(sim::lit_point_for_row(scene, pose, camera, 240.0, x, y, z, column));
  CHECK(z == Approx(10.0).margin(1e-9));
  CHECK(x == Approx(12.0 - 10.0 * 37.3 / 80.0).margin(0.01));
  CHECK(column < camera.cx_px - 50.0);
  // Far from the block the bed is lit under the camera.
  pose.x_mm = 60.0;
  REQUIRE(sim::lit_point_for_row(scene, pose, camera, 240.0, x, y, z, column));
  CHECK(z == Approx(0.0).margin(1e-9));
  CHECK(x == Approx(60.0).margin(0.01));
  CHECK(column == Approx(camera.cx_px).margin(0.1));  // 80 / tan(65 deg) = 37.305, not quite 37.3
}

TEST_CASE("the lit point does not depend on the tallest thing elsewhere on the bed", "[scene]") {
  // A fin 0.02 mm wide and 3 mm tall: the sheet runs through it over 0.02 mm of height only. A pillar far
  // off the sheet's path sets the scene's tallest point; whatever its height, the fin's top is lit.
  const sim::LaserCamera camera;
  const double cot = 1.0 / std::tan(camera.sheet_angle_deg * 3.14159265358979323846 / 180.0);
  sim::CameraPose pose;
  pose.x_mm = 2.01 + 3.0 * cot;  // the sheet meets z = 3 at x = 2.01
  for (const double pillar : {3.0, 3.013, 3.027, 3.041, 4.0, 5.5}) {
    INFO("pillar " << pillar << " mm");
    const sim::HeightField scene{[pillar](double x, double) {
                                   if (x >= 2.0 && x <= 2.02) return 3.0;
                                   return (x >= 40.0 && x <= 41.0) ? pillar : 0.0;
                                 },
                                 pillar};
    double x, y, z, column;
    REQUIRE(sim::lit_point_for_row(scene, pose, camera, 240.0, x, y, z, column));
    CHECK(z == Approx(3.0).margin(1e-9));
    CHECK(x == Approx(2.01).margin(0.02));
  }
}
