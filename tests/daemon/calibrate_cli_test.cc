// `layerscan calibrate camera` end to end: synthetic boards that determine the camera, the study's boards that
// do not, and the errors a user sees.
#include <catch2/catch.hpp>

#include <filesystem>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "chessboard_renderer.h"
#include "layerscan/common/atomic_file.h"
#include "temp_folder.h"

using Catch::Matchers::Contains;
using layerscan::testing::run_command;
using layerscan::testing::TempFolder;

namespace {

const std::string kLayerscan = LAYERSCAN_BINARY_PATH;

std::string quoted(const std::filesystem::path& path) {
  std::string text(1, '\'');  // appended piecewise: GCC 12 misreports "'" + string as -Wrestrict
  text += path.string();
  text += '\'';
  return text;
}

nlohmann::json read_json(const std::filesystem::path& path) {
  return nlohmann::json::parse(layerscan::read_file(path));
}

// Boards tilted 20-35 degrees in six directions, seen by an fx = 850 px camera.
void write_tilted_boards(const std::filesystem::path& folder) {
  struct Pose {
    double tilt_deg, axis_deg, spin_deg;
    Eigen::Vector3d centre;
  };
  const Pose poses[] = {{0, 0, 0, {0, 0, 100}},     {25, 0, 10, {-8, 4, 105}},    {30, 90, -15, {6, -5, 110}},
                        {35, 45, 30, {0, 0, 115}},  {28, 135, -30, {10, 6, 108}}, {20, 180, 5, {-12, -6, 95}},
                        {32, 270, 20, {5, 8, 112}}, {25, 225, -10, {-6, -8, 100}}};
  int index = 0;
  for (const Pose& pose : poses) {
    layerscan::testing::ChessboardScene scene;
    scene.camera.cx_px = 321.0;
    scene.camera.cy_px = 241.0;
    scene.camera_from_board_rotation = layerscan::testing::board_rotation(pose.tilt_deg, pose.axis_deg, pose.spin_deg);
    layerscan::testing::centre_board_at(scene, pose.centre);
    scene.noise_sigma = 1.0;
    scene.noise_seed = ++index;
    REQUIRE(cv::imwrite((folder / ("board" + std::to_string(index) + ".png")).string(),
                        layerscan::testing::render_chessboard(scene)));
  }
}

}  // namespace

TEST_CASE("calibrate camera on tilted synthetic boards writes the camera", "[cli][calibrate]") {
  TempFolder images("layerscan-boards");
  write_tilted_boards(images.path());
  TempFolder out;
  std::string output;
  const int status = run_command(kLayerscan + " calibrate camera --images " + quoted(images.path()) +
                                     " --board 5x5 --square-mm 5 --json -o " + quoted(out / "calibration.json"),
                                 output);
  INFO(output);
  REQUIRE(status == 0);
  const nlohmann::json result = nlohmann::json::parse(output.substr(output.find('{')));
  CHECK(result["verdict"]["focal_length_determined"] == true);
  CHECK(result["views_used"] == 8);
  CHECK(result["fitted"]["fx_px"].get<double>() == Approx(850.0).epsilon(0.01));

  const nlohmann::json calibration = read_json(out / "calibration.json");
  CHECK(calibration["format"] == "layerscan-calibration");
  REQUIRE(calibration.contains("camera"));
  CHECK(calibration["camera"]["fx_px"].get<double>() == Approx(850.0).epsilon(0.01));
  CHECK(calibration["camera"]["cx_px"].get<double>() == Approx(321.0).margin(3.0));
  CHECK(calibration["reverse_geometry"]["pixels_per_mm"].get<double>() == result["pixels_per_mm"].get<double>());
  CHECK(calibration["provenance"]["tool"] == "layerscan calibrate camera");
}

TEST_CASE("calibrate camera on the study's boards: px/mm written, camera not", "[cli][calibrate][shared]") {
  const std::filesystem::path shared = layerscan::testing::shared_data_dir();
  const std::filesystem::path folder = shared / "calibration" / "seed-report-chessboard";
  if (shared.empty() || !std::filesystem::is_directory(folder)) {
    WARN("SKIPPED: shared chessboard images not found under " << LAYERSCAN_SHARED_DATA_DIR);
    return;
  }
  TempFolder out;
  std::string output;
  const int status =
      run_command(kLayerscan + " calibrate camera --images " + quoted(folder) + " --config " + LAYERSCAN_SOURCE_DIR +
                      "/configs/seed-report.json -o " + quoted(out / "calibration.json"),
                  output);
  INFO(output);
  REQUIRE(status == 0);
  CHECK_THAT(output, Contains("focal length: NOT DETERMINED") && Contains("Snap_011.jpg") &&
                         Contains("camera intrinsics not written"));
  const nlohmann::json calibration = read_json(out / "calibration.json");
  CHECK_FALSE(calibration.contains("camera"));
  CHECK(calibration["reverse_geometry"]["pixels_per_mm"].get<double>() == Approx(10.6277).margin(0.02));
  CHECK(calibration["reverse_geometry"]["camera_to_bed_mm"].get<double>() == 80.0);
  CHECK(calibration["reverse_geometry"]["baseline_mm"].get<double>() == 37.3);
  CHECK(calibration["provenance"]["verdict"]["focal_length_determined"] == false);
}

TEST_CASE("calibrate camera reports bad input and exits 1", "[cli][calibrate]") {
  TempFolder empty("layerscan-empty");
  std::string output;
  CHECK(run_command(kLayerscan + " calibrate camera --images " + quoted(empty.path()), output) == 1);
  CHECK_THAT(output, Contains(empty.path().string()) && Contains("no images"));

  CHECK(run_command(kLayerscan + " calibrate camera --images " + quoted(empty.path()) + " --board 5by5", output) == 1);
  CHECK_THAT(output, Contains("--board") && Contains("5by5"));

  CHECK(run_command(kLayerscan + " calibrate camera --images " + quoted(empty.path()) + " --config " +
                        quoted(empty / "missing.json"),
                    output) == 1);
  CHECK_THAT(output, Contains("missing.json"));

  CHECK(run_command(kLayerscan + " calibrate camera --images " + quoted(empty / "nowhere"), output) != 0);
  CHECK_THAT(output, Contains("nowhere"));
}
