#include "layerscan/inspect/calibration_file.h"

#include <catch2/catch.hpp>
#include <filesystem>
#include <fstream>
#include <random>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"

namespace layerscan::inspect {
namespace {

using Catch::Matchers::Contains;
namespace fs = std::filesystem;

fs::path temp_file(const std::string& name) {
  std::random_device device;
  const fs::path directory = fs::temp_directory_path() / ("layerscan-calfile-" + std::to_string(device()));
  fs::create_directories(directory);
  return directory / name;
}

Calibration full_calibration() {
  Calibration calibration;
  calibration.reverse_geometry = ReverseGeometry{81.234567890123, 37.3000000001, 10.62771234};
  CameraIntrinsics camera;
  camera.width_px = 1280;
  camera.height_px = 720;
  camera.fx_px = 912.3456789;
  camera.fy_px = 913.000001;
  camera.cx_px = 641.25;
  camera.cy_px = 358.75;
  camera.distortion = {-0.281234, 0.0912, 1.5e-4, -2.25e-4, 0.0123};
  calibration.camera = camera;
  LaserPlane plane;
  plane.normal_in_camera = Eigen::Vector3d(0.9, 0.01, -0.42).normalized();
  plane.distance_mm = 33.3333333333;
  calibration.laser_plane = plane;
  calibration.camera_above_nozzle_mm = 76.2912345678;
  calibration.provenance = {{"tool", "layerscan calibrate camera"}, {"images", "seed-report-chessboard"}};
  return calibration;
}

std::string message_of_load(const std::string& text) {
  try {
    parse_calibration(text, "cal.json");
  } catch (const ConfigError& error) {
    return error.what();
  }
  return "(no exception)";
}

TEST_CASE("Calibration files round-trip exactly", "[calibration_file]") {
  const fs::path path = temp_file("calibration.json");
  const Calibration saved = full_calibration();
  save_calibration(path, saved);
  const Calibration loaded = load_calibration(path);

  REQUIRE(loaded.reverse_geometry.has_value());
  CHECK(loaded.reverse_geometry->camera_to_bed_mm == saved.reverse_geometry->camera_to_bed_mm);
  CHECK(loaded.reverse_geometry->baseline_mm == saved.reverse_geometry->baseline_mm);
  CHECK(loaded.reverse_geometry->pixels_per_mm == saved.reverse_geometry->pixels_per_mm);
  REQUIRE(loaded.camera.has_value());
  CHECK(loaded.camera->width_px == 1280);
  CHECK(loaded.camera->height_px == 720);
  CHECK(loaded.camera->fx_px == saved.camera->fx_px);
  CHECK(loaded.camera->fy_px == saved.camera->fy_px);
  CHECK(loaded.camera->cx_px == saved.camera->cx_px);
  CHECK(loaded.camera->cy_px == saved.camera->cy_px);
  CHECK(loaded.camera->distortion == saved.camera->distortion);
  REQUIRE(loaded.laser_plane.has_value());
  CHECK((loaded.laser_plane->normal_in_camera - saved.laser_plane->normal_in_camera).norm() < 1e-15);
  CHECK(loaded.laser_plane->distance_mm == saved.laser_plane->distance_mm);
  REQUIRE(loaded.camera_above_nozzle_mm.has_value());
  CHECK(*loaded.camera_above_nozzle_mm == *saved.camera_above_nozzle_mm);
  CHECK(loaded.provenance == saved.provenance);

  SECTION("the file says what it is") {
    const nlohmann::json json = nlohmann::json::parse(read_file(path));
    CHECK(json["format"] == "layerscan-calibration");
    CHECK(json["version"] == 1);
  }
  SECTION("saving again replaces the file whole, and leaves no temporary behind") {
    Calibration partial;
    partial.reverse_geometry = ReverseGeometry{};
    save_calibration(path, partial);
    const Calibration reloaded = load_calibration(path);
    CHECK(reloaded.reverse_geometry.has_value());
    CHECK_FALSE(reloaded.camera.has_value());
    CHECK_FALSE(reloaded.laser_plane.has_value());
    CHECK_FALSE(reloaded.camera_above_nozzle_mm.has_value());
    CHECK(reloaded.provenance.is_object());
    int files = 0;
    for ([[maybe_unused]] const auto& entry : fs::directory_iterator(path.parent_path())) ++files;
    CHECK(files == 1);
  }
  fs::remove_all(path.parent_path());
}

TEST_CASE("Only what was determined is written", "[calibration_file]") {
  Calibration calibration;
  calibration.reverse_geometry = ReverseGeometry{};
  const nlohmann::json json = calibration_to_json(calibration);
  CHECK(json.contains("reverse_geometry"));
  CHECK_FALSE(json.contains("camera"));
  CHECK_FALSE(json.contains("laser_plane"));
}

TEST_CASE("Bad calibration files are rejected naming the file and field", "[calibration_file]") {
  const std::string head = R"({"format": "layerscan-calibration", "version": 1, )";
  CHECK_THAT(message_of_load(head + R"("reverse_geometry": {"camera_to_bed_mm": 80, "pixels_per_mm": 10.6}})"),
             Contains("cal.json") && Contains("reverse_geometry.baseline_mm") && Contains("missing"));
  CHECK_THAT(message_of_load(head + R"("reverse_geometry": {"camera_to_bed_mm": -80, "baseline_mm": 37,
                                        "pixels_per_mm": 10.6}})"),
             Contains("reverse_geometry.camera_to_bed_mm") && Contains("outside"));
  CHECK_THAT(message_of_load(head + R"("camera": {"width_px": 640, "height_px": 480, "fx_px": 850, "fy_px": 850,
                                        "cx_px": 320, "cy_px": 240, "distortion": [0, 0, 0]}})"),
             Contains("camera.distortion") && Contains("5 numbers"));
  CHECK_THAT(message_of_load(head + R"("camera": {"width_px": 640, "height_px": 480, "fx_px": 850, "fy_px": 850,
                                        "cx_px": 320, "distortion": [0, 0, 0, 0, 0]}})"),
             Contains("camera.cy_px"));
  CHECK_THAT(message_of_load(head + R"("laser_plane": {"normal_in_camera": [1, 1, 0], "distance_mm": 3}})"),
             Contains("laser_plane.normal_in_camera") && Contains("unit vector"));
  CHECK_THAT(message_of_load(head + R"("head": {"camera_above_nozzle_mm": 0}})"),
             Contains("head.camera_above_nozzle_mm"));
  CHECK_THAT(message_of_load(head + R"("provenance": 3})"), Contains("provenance"));
  CHECK_THAT(message_of_load(R"({"format": "something-else", "version": 1})"), Contains("cal.json: format"));
  CHECK_THAT(message_of_load(R"({"format": "layerscan-calibration", "version": 2})"),
             Contains("cal.json: version") && Contains("version 2"));
  CHECK_THAT(message_of_load(R"({"version": 1})"), Contains("format") && Contains("missing"));
  CHECK_THAT(message_of_load(R"({"format": "layerscan-calibration", "version": 1,)"), Contains("not valid JSON"));
  CHECK_THAT(message_of_load(R"({"format": "layerscan-calibration", "version": 1})"), Contains("no exception"));

  const fs::path missing = fs::temp_directory_path() / "layerscan-no-such-calibration.json";
  CHECK_THROWS_WITH(load_calibration(missing), Contains(missing.string()));
}

}  // namespace
}  // namespace layerscan::inspect
