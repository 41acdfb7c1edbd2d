// fit_z_steps on synthetic frames of a known head: a sheet, camera height and bed slope other than the start's.
#include "layerscan/inspect/z_step_calibration.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <random>

#include "layerscan/common/error.h"

using namespace layerscan;
using namespace layerscan::inspect;

namespace {

struct Head {
  Eigen::Vector3d p;  // the sheet as p . X = 1
  double above_mm = 76.3;
  double slope = 0.0;  // bed height rises by slope per mm of bed X
};

LaserPlane sheet_of(double camera_to_bed_mm, double baseline_mm) {
  ReverseGeometry geometry;
  geometry.camera_to_bed_mm = camera_to_bed_mm;
  geometry.baseline_mm = baseline_mm;
  return triangulator_from_reverse_geometry(geometry, 640, 480, 319.5, 239.5, 319.5).plane;
}

// Frames at nozzle heights `heights`, `positions` head positions 1 mm apart along X, line columns with noise.
std::vector<ZStepFrame> frames_of(const Head& head, const std::vector<double>& heights, int positions, double noise_px,
                                  unsigned seed = 1) {
  const CameraIntrinsics camera;
  std::mt19937 random(seed);
  std::normal_distribution<double> noise(0.0, noise_px);
  std::vector<ZStepFrame> frames;
  for (const double z : heights) {
    for (int i = 0; i < positions; ++i) {
      ZStepFrame frame;
      frame.nozzle_mm = Eigen::Vector3d(70.0 + i, 110.0, z);
      const double camera_x = frame.nozzle_mm.x() + 40.0;
      for (int row = 0; row < camera.height_px; row += 2) {
        const double y = (row - camera.cy_px) / camera.fy_px;
        double t = z + head.above_mm - head.slope * camera_x, x = 0.0;
        for (int k = 0; k < 30; ++k) {  // the lit point: on the sheet and on the sloped bed
          x = (1.0 / t - head.p.y() * y - head.p.z()) / head.p.x();
          t = z + head.above_mm - head.slope * (camera_x + t * x);
        }
        frame.line_px.emplace_back(camera.cx_px + camera.fx_px * x + noise(random), row);
      }
      frames.push_back(frame);
    }
  }
  return frames;
}

ZStepFitOptions nominal_start() {
  ZStepFitOptions options;
  options.camera_offset_mm = Eigen::Vector2d(40.0, 0.0);
  options.start_plane = sheet_of(80.0, 37.3);
  options.start_camera_above_nozzle_mm = 75.0;
  return options;
}

}  // namespace

TEST_CASE("z-step fit recovers the sheet and the camera height of a head unlike the profile's", "[zsteps]") {
  Head head;
  head.p = sheet_as_p(sheet_of(82.0, 36.0));
  const ZStepFit fit = fit_z_steps(frames_of(head, {2, 5, 8, 11, 14, 17}, 6, 0.05), nominal_start());
  CHECK(fit.converged);
  REQUIRE(fit.slope_fitted);
  CHECK(std::abs(fit.bed_slope) < 2e-4);
  // Within three of its own standard deviations (the camera height trades against the sheet's distance).
  CHECK(fit.camera_above_nozzle_sigma_mm < 1.0);  // rows of one frame count as one observation: conservative
  CHECK(std::abs(fit.camera_above_nozzle_mm - 76.3) <= 3.0 * fit.camera_above_nozzle_sigma_mm);
  CHECK(fit.rms_residual_mm < 0.03);  // 0.05 px of noise is about 0.012 mm of depth here
  REQUIRE(fit.levels.size() == 6);
  CHECK(fit.levels.front().nozzle_z_mm == Approx(17.0));  // highest first
  double worst_start = 0.0;
  for (const ZStepLevel& level : fit.levels) {
    INFO("nozzle Z " << level.nozzle_z_mm);
    CHECK(level.known_height_mm == Approx(17.0 - level.nozzle_z_mm));
    CHECK(level.fitted_height_mm == Approx(level.known_height_mm).margin(0.01));
    worst_start = std::max(worst_start, std::abs(level.start_height_mm - level.known_height_mm));
  }
  CHECK(worst_start > 0.3);  // the profile's geometry misreads this head: there was something to calibrate
  CHECK(fit.min_depth_mm == Approx(2.0 + fit.camera_above_nozzle_mm));
  CHECK(fit.max_depth_mm == Approx(17.0 + fit.camera_above_nozzle_mm));
}

TEST_CASE("z-step fit takes out the bed's slope along the scan and states a growing uncertainty outside its range",
          "[zsteps]") {
  Head head;
  head.p = sheet_as_p(sheet_of(80.0, 37.3));
  head.slope = 0.004;
  const ZStepFit fit = fit_z_steps(frames_of(head, {2, 4.5, 7, 9.5, 12}, 6, 0.1), nominal_start());
  REQUIRE(fit.slope_fitted);
  CHECK(fit.bed_slope == Approx(0.004).margin(2e-4));
  for (const ZStepLevel& level : fit.levels) {
    CHECK(level.fitted_height_mm == Approx(level.known_height_mm).margin(0.01));
  }
  const CameraIntrinsics camera;
  const double inside = fit.height_sigma_mm(fit.max_depth_mm, 5.0, camera.cy_px, camera);
  const double edge = fit.height_sigma_mm(fit.max_depth_mm, 10.0, camera.cy_px, camera);
  const double beyond = fit.height_sigma_mm(fit.max_depth_mm, 30.0, camera.cy_px, camera);
  CHECK(inside > 0.0);
  CHECK(beyond > edge);
  CHECK(fit.covers_depth(fit.max_depth_mm - 10.0));
  CHECK_FALSE(fit.covers_depth(fit.max_depth_mm - 30.0));
}

TEST_CASE("z-step fit refuses data that cannot determine it", "[zsteps][badarg]") {
  Head head;
  head.p = sheet_as_p(sheet_of(80.0, 37.3));
  CHECK_THROWS_WITH(fit_z_steps(frames_of(head, {5, 10}, 1, 0.05), nominal_start()),
                    Catch::Contains("at least 3 nozzle heights"));
  CHECK_THROWS_WITH(fit_z_steps(frames_of(head, {5, 5.5, 6}, 1, 0.05), nominal_start()),
                    Catch::Contains("spanning 1 mm"));
  std::vector<ZStepFrame> frames = frames_of(head, {2, 6, 10}, 1, 0.05);
  frames[1].line_px.clear();
  CHECK_THROWS_WITH(fit_z_steps(frames, nominal_start()),
                    Catch::Contains("frame 2 (nozzle Z 6 mm) shows no laser line"));
  CHECK_THROWS_AS(fit_z_steps({}, nominal_start()), DataError);
  // One head position per height: nothing spans the scan axis, so the slope is not fitted (and not invented).
  CHECK_FALSE(fit_z_steps(frames_of(head, {2, 6, 10}, 1, 0.05), nominal_start()).slope_fitted);
}
