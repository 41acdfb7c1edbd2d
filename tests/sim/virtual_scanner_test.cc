// The virtual scanner head and the inspection agree: a block deposited by the model, imaged from the head's pose
// with the profile's camera, laser and appearance, reads its height through inspect's triangulation; the frames
// reach an HTTP snapshot camera like a real printer's.
#include <catch2/catch.hpp>

#include <chrono>
#include <cmath>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/inspect/laser_line.h"
#include "layerscan/inspect/triangulation.h"
#include "layerscan/printer/camera.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/snapshot_server.h"
#include "layerscan/sim/virtual_scanner.h"

using namespace layerscan;
using namespace layerscan::printer;
using namespace layerscan::sim;

namespace {

constexpr double kPi = 3.14159265358979323846;

layerscan::ConfigNode profile() {
  return layerscan::load_config(std::string(LAYERSCAN_SOURCE_DIR) + "/configs/ender3-virtual.json");
}

// Deposits a 20 x 20 mm block (x, y in [100, 120]) of 0.2 mm layers up to `height_mm`, as the planner would report
// a slicer's rectilinear infill (cross-section = layer height x line spacing).
void deposit_block(DepositionModel& model, double height_mm) {
  const double spacing_mm = 20.0 / 49.0;
  const double filament_area = kPi * 1.75 * 1.75 / 4.0;
  const int layers = static_cast<int>(std::lround(height_mm / 0.2));
  double e = 0.0;
  for (int layer = 1; layer <= layers; ++layer) {
    const double z = layer * 0.2;
    for (int i = 0; i < 49; ++i) {
      const double y = 100.0 + (i + 0.5) * spacing_mm;
      PlannedMove travel;
      travel.from = {i % 2 == 0 ? 100.0 : 95.0, y - spacing_mm, z, e};
      travel.to = {i % 2 == 0 ? 100.0 : 120.0, y, z, e};
      model.on_move(travel);
      PlannedMove line;
      line.from = travel.to;
      line.to = {i % 2 == 0 ? 120.0 : 100.0, y, z, e + 20.0 * 0.2 * spacing_mm / filament_area};
      e = line.to.e_mm;
      model.on_move(line);
    }
  }
  PlannedMove lift;
  lift.from = {100.0, 120.0, height_mm, e};
  lift.to = {100.0, 120.0, height_mm + 5.0, e};
  model.on_move(lift);
}

}  // namespace

TEST_CASE("virtual scanner options come from the profile's camera, scanner and scan_plan sections",
          "[printer][scanner][config]") {
  const VirtualScannerOptions options = VirtualScannerOptions::from_config(profile());
  CHECK(options.camera.width_px == 640);
  CHECK(options.camera.height_px == 480);
  CHECK(options.camera.focal_length_px == 850.2);
  CHECK(options.camera.baseline_mm == 37.3);
  CHECK(options.camera.sheet_angle_deg == 65.0);
  CHECK(options.camera_offset_mm == std::array<double, 2>{40.0, 0.0});
  CHECK(options.camera_above_nozzle_mm == 75.0);
  CHECK(options.appearance.jpeg_quality > 0);
  CHECK(options.appearance.speckle_contrast > 0.0);

  const auto bad = layerscan::parse_config(R"({"virtual_printer": {"scanner": {"speckle_contrast": 3}}})", "bad.json");
  CHECK_THROWS_WITH(VirtualScannerOptions::from_config(bad),
                    Catch::Contains("bad.json: virtual_printer.scanner.speckle_contrast"));
  const auto above = layerscan::parse_config(R"({"scan_plan": {"camera_above_nozzle_mm": 60}})", "above.json");
  CHECK(VirtualScannerOptions::from_config(above).camera_above_nozzle_mm == 60.0);
}

TEST_CASE("the camera rides on the head: its pose follows the true nozzle position", "[printer][scanner]") {
  DepositionModel model(DepositionOptions{}, parse_print_defects("shift:z=1,dx=0.5,dy=-0.25"));
  const VirtualScanner scanner(model, VirtualScannerOptions{});
  PlannedMove move;
  move.to = {50.0, 60.0, 2.0, 0.0};
  model.on_move(move);
  const CameraPose pose = scanner.pose_for(model.head_position());
  CHECK(pose.x_mm == Approx(50.0 + 0.5 + 40.0));
  CHECK(pose.y_mm == Approx(60.0 - 0.25));
  CHECK(pose.height_mm == Approx(2.0 + 75.0));
}

TEST_CASE("a deposited 10 mm block, scanned from the head at the default profile, reads 10 mm through inspect",
          "[printer][scanner][inspect]") {
  DepositionModel bed(DepositionOptions{});
  DepositionModel model(DepositionOptions{});
  deposit_block(model, 10.0);
  REQUIRE(model.max_height_mm() == Approx(10.0).margin(0.01));
  const VirtualScannerOptions options = VirtualScannerOptions::from_config(profile());
  VirtualScanner scanner(model, options);
  VirtualScanner bed_scanner(bed, options);

  // The head stands 5 mm above the block (the scan clearance): the camera is 90 mm above the bed, and with the
  // camera over x = 110 the sheet meets the block top there.
  const AxesPosition nozzle{110.0 - 40.0, 110.0, 15.0, 0.0};
  const double camera_height = nozzle.z_mm + 75.0;
  const auto started = std::chrono::steady_clock::now();
  const cv::Mat frame = scanner.render_at(nozzle);
  const double render_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - started).count();
  REQUIRE(frame.size() == cv::Size(640, 480));
  REQUIRE(frame.type() == CV_8UC3);

  const inspect::ReverseGeometry geometry{80.0, 37.3, 850.2 / 80.0};
  const LaserCamera& camera = options.camera;
  const auto triangulator =
      inspect::triangulator_from_reverse_geometry(geometry, 640, 480, camera.cx_px, camera.cy_px, camera.cx_px);
  const auto line = inspect::extract_laser_line(frame, inspect::LineExtractionOptions{});
  const auto bed_line = inspect::extract_laser_line(bed_scanner.render_at(nozzle), inspect::LineExtractionOptions{});
  int top_rows = 0, bed_rows = 0;
  double worst_mm = 0.0;
  for (int row = 0; row < 480; ++row) {
    const auto& measured = line.rows[static_cast<std::size_t>(row)];
    // Rows run along -Y (camera_frame.h).
    const double y_at_top = nozzle.y_mm - (row - camera.cy_px) * (camera_height - 10.0) / camera.focal_length_px;
    if (!measured.valid) continue;
    const auto height = triangulator.height_mm(measured.column_px, row, camera_height);
    REQUIRE(height);
    if (std::abs(y_at_top - 110.0) < 9.0) {
      CHECK(*height == Approx(10.0).margin(0.05));
      worst_mm = std::max(worst_mm, std::abs(*height - 10.0));
      ++top_rows;
    } else if (std::abs(y_at_top - 110.0) > 11.0) {
      CHECK(*height == Approx(0.0).margin(0.05));
      ++bed_rows;
    }
  }
  INFO("render " << render_ms << " ms");
  CHECK(top_rows > 180);  // 18 mm of block at 80 mm from the camera
  CHECK(bed_rows > 20);
  // The bare bed reads 0 on every row.
  int bed_only_rows = 0;
  for (int row = 0; row < 480; ++row) {
    const auto& measured = bed_line.rows[static_cast<std::size_t>(row)];
    if (!measured.valid) continue;
    CHECK(*triangulator.height_mm(measured.column_px, row, camera_height) == Approx(0.0).margin(0.05));
    ++bed_only_rows;
  }
  CHECK(bed_only_rows > 450);
  WARN("virtual scanner: one 640x480 frame over the deposited block in " << render_ms << " ms; worst top error "
                                                                         << worst_mm << " mm");
}

TEST_CASE("scanner frames are fresh and reproducible per frame number", "[printer][scanner]") {
  DepositionModel model(DepositionOptions{});
  deposit_block(model, 2.0);
  VirtualScanner first(model, VirtualScannerOptions::from_config(profile()));
  VirtualScanner second(model, VirtualScannerOptions::from_config(profile()));
  const AxesPosition nozzle{70.0, 110.0, 7.0, 0.0};
  const cv::Mat a1 = first.render_at(nozzle), a2 = first.render_at(nozzle);
  const cv::Mat b1 = second.render_at(nozzle);
  CHECK(cv::norm(a1, b1, cv::NORM_INF) == 0.0);  // same seed, same frame number: same frame
  CHECK(cv::norm(a1, a2, cv::NORM_INF) > 0.0);   // the next frame has its own noise
  CHECK(first.frames_rendered() == 2);
}

TEST_CASE("the virtual scanner's frames are served as HTTP snapshots an http camera reads",
          "[printer][scanner][http]") {
  DepositionModel model(DepositionOptions{});
  deposit_block(model, 2.0);
  VirtualScanner scanner(model, VirtualScannerOptions::from_config(profile()));
  // The head after deposit_block: over (100, 120) at 7 mm; the camera 40 mm to the right over the bare bed.
  auto virtual_camera = open_camera("virtual", CameraOptions{}, [&] { return scanner.render(); });
  SnapshotServer server(*virtual_camera);
  auto camera = open_camera(server.snapshot_url(), CameraOptions{});
  const Snapshot snapshot = camera->capture();
  REQUIRE(snapshot.image.size() == cv::Size(640, 480));
  CHECK(server.served() == 1);
  CHECK(scanner.frames_rendered() == 1);
  // The laser line is where the scanner renders it: on the bed, the camera 7 + 75 mm up.
  const auto served = inspect::extract_laser_line(snapshot.image, inspect::LineExtractionOptions{});
  const auto direct = inspect::extract_laser_line(scanner.render(), inspect::LineExtractionOptions{});
  int compared = 0;
  for (int row = 0; row < 480; row += 10) {
    const auto& a = served.rows[static_cast<std::size_t>(row)];
    const auto& b = direct.rows[static_cast<std::size_t>(row)];
    if (!a.valid || !b.valid) continue;
    CHECK(a.column_px == Approx(b.column_px).margin(0.5));
    ++compared;
  }
  CHECK(compared > 40);
}

TEST_CASE("height jitter moves the bare bed's reading from frame to frame by about its spread", "[printer][scanner]") {
  DepositionModel bed(DepositionOptions{});
  VirtualScannerOptions options = VirtualScannerOptions::from_config(profile());
  options.height_jitter_mm = 0.02;
  VirtualScanner scanner(bed, options);
  const AxesPosition nozzle{70.0, 110.0, 5.0, 0.0};
  const double camera_height = nozzle.z_mm + 75.0;  // what the host believes
  const inspect::ReverseGeometry geometry{80.0, 37.3, 850.2 / 80.0};
  const LaserCamera& camera = options.camera;
  const auto triangulator =
      inspect::triangulator_from_reverse_geometry(geometry, 640, 480, camera.cx_px, camera.cy_px, camera.cx_px);
  std::vector<double> frame_medians;
  for (int frame = 0; frame < 40; ++frame) {
    const auto line = inspect::extract_laser_line(scanner.render_at(nozzle), inspect::LineExtractionOptions{});
    std::vector<double> heights;
    for (int row = 0; row < 480; ++row) {
      const auto& measured = line.rows[static_cast<std::size_t>(row)];
      if (measured.valid) heights.push_back(*triangulator.height_mm(measured.column_px, row, camera_height));
    }
    REQUIRE(heights.size() > 400);
    std::nth_element(heights.begin(), heights.begin() + heights.size() / 2, heights.end());
    frame_medians.push_back(heights[heights.size() / 2]);
  }
  double mean = 0.0, squares = 0.0;
  for (const double m : frame_medians) mean += m / frame_medians.size();
  for (const double m : frame_medians) squares += (m - mean) * (m - mean) / (frame_medians.size() - 1);
  // A frame whose camera stands higher sees the bed further away: lower.
  CHECK(std::sqrt(squares) == Approx(0.02).margin(0.008));
  CHECK(std::abs(mean) < 0.015);
}
