// `layerscan calibrate camera`: chessboard calibration that reports what the views determine and writes only that.
// `layerscan calibrate phantom` lives in calibrate_phantom_command.cc.
#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <ctime>
#include <iostream>
#include <memory>
#include <regex>

#include "layerscan/common/error.h"
#include "layerscan/daemon/calibrate_phantom.h"
#include "layerscan/daemon/calibrate_z_steps.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/camera_calibration.h"
#include "layerscan/inspect/scanner_profile.h"

namespace layerscan::daemon {
namespace {

struct CameraArguments {
  std::string images;
  std::string board = "5x5";
  double square_mm = 5.0;
  std::string config;
  std::string out;
  bool json = false;
  bool fix_k3 = false;
  bool zero_tangential = false;
};

void parse_board(const std::string& text, inspect::CameraCalibrationOptions& options) {
  static const std::regex pattern(R"(^\s*(\d{1,3})\s*[xX]\s*(\d{1,3})\s*$)");
  std::smatch match;
  if (!std::regex_match(text, match, pattern)) {
    throw ConfigError("--board: expected COLUMNSxROWS of inner corners, e.g. 5x5, got \"" + text + "\"");
  }
  options.board_columns = std::stoi(match[1]);
  options.board_rows = std::stoi(match[2]);
}

std::string utc_now() {
  const std::time_t now = std::chrono::system_clock::to_time_t(std::chrono::system_clock::now());
  std::tm utc{};
  gmtime_r(&now, &utc);
  char text[32];
  std::strftime(text, sizeof(text), "%Y-%m-%dT%H:%M:%SZ", &utc);
  return text;
}

// What the chessboards determined, as a calibration file: px/mm always (D and d from the profile, which the
// chessboards cannot measure), the camera only when its focal length, distortion and principal point are determined.
inspect::Calibration determined_calibration(const inspect::CameraCalibrationResult& result,
                                            const inspect::ScannerProfile& profile, const CameraArguments& arguments) {
  inspect::Calibration calibration;
  inspect::ReverseGeometry geometry = profile.geometry;
  geometry.pixels_per_mm = result.pixels_per_mm;
  calibration.reverse_geometry = geometry;
  const inspect::CalibrationVerdict& verdict = result.verdict;
  const bool camera_determined =
      verdict.focal_length_determined && verdict.distortion_determined && verdict.principal_point_determined;
  if (camera_determined) calibration.camera = result.intrinsics;
  const std::string profile_source =
      arguments.config.empty() ? "built-in defaults (the study's nominal geometry)" : "profile " + arguments.config;
  calibration.provenance = {
      {"tool", "layerscan calibrate camera"},
      {"created_utc", utc_now()},
      {"images", arguments.images},
      {"board_inner_corners", arguments.board},
      {"square_mm", arguments.square_mm},
      {"views_used", result.views_used},
      {"views", result.views.size()},
      {"rms_reprojection_error_px", result.rms_reprojection_error_px},
      {"pixels_per_mm_source", "chessboard corner spacing"},
      {"pixels_per_mm_std", result.pixels_per_mm_std},
      {"pixels_per_mm_along_image_x", result.pixels_per_mm_x},
      {"pixels_per_mm_along_image_y", result.pixels_per_mm_y},
      {"camera_to_bed_mm_source", profile_source},
      {"baseline_mm_source", profile_source},
      {"camera", camera_determined ? "determined by the chessboards"
                                   : "not written: not determined by the chessboards (see verdict)"},
      {"verdict",
       {{"focal_length_determined", verdict.focal_length_determined},
        {"distortion_determined", verdict.distortion_determined},
        {"principal_point_determined", verdict.principal_point_determined},
        {"reasons", verdict.reasons}}},
      {"principal_point_region",
       {{"columns_px", {result.principal_point.min_column_px, result.principal_point.max_column_px}},
        {"rows_px", {result.principal_point.min_row_px, result.principal_point.max_row_px}},
        {"bounded_by", result.principal_point.bounded_by}}},
  };
  return calibration;
}

void run_camera(const CameraArguments& arguments) {
  inspect::CameraCalibrationOptions options;
  parse_board(arguments.board, options);
  options.square_mm = arguments.square_mm;
  options.fix_k3 = arguments.fix_k3;
  options.zero_tangential = arguments.zero_tangential;
  if (const std::string error = options.check(); !error.empty()) throw ConfigError("calibrate camera: " + error);
  const inspect::ScannerProfile profile =
      arguments.config.empty() ? inspect::ScannerProfile{} : inspect::load_scanner_profile(arguments.config);
  log_profile_warnings(profile);

  spdlog::info("calibrating from {} ({} board, {} mm squares)", arguments.images, arguments.board, arguments.square_mm);
  const inspect::CameraCalibrationResult result = inspect::calibrate_camera_from_folder(arguments.images, options);
  if (result.image_size.width != profile.camera.width_px || result.image_size.height != profile.camera.height_px) {
    spdlog::warn("images are {}x{}, the profile's camera is {}x{}", result.image_size.width, result.image_size.height,
                 profile.camera.width_px, profile.camera.height_px);
  }
  const double profile_scale = profile.geometry.pixels_per_mm;
  const double scale_change_percent = 100.0 * (result.pixels_per_mm - profile_scale) / profile_scale;

  if (!arguments.out.empty()) {
    inspect::save_calibration(arguments.out, determined_calibration(result, profile, arguments));
  }
  if (arguments.json) {
    nlohmann::json json = result.to_json();
    json["profile_pixels_per_mm"] = profile_scale;
    if (!arguments.out.empty()) json["calibration_file"] = arguments.out;
    std::cout << json.dump(2) << "\n";
    return;
  }
  std::cout << result.full_report();
  std::printf("pixel scale vs the profile's %.4f px/mm: %+.2f %%\n", profile_scale, scale_change_percent);
  if (!arguments.out.empty()) {
    std::printf("wrote %s: pixels_per_mm %.4f%s\n", arguments.out.c_str(), result.pixels_per_mm,
                result.verdict.focal_length_determined && result.verdict.distortion_determined &&
                        result.verdict.principal_point_determined
                    ? " and the camera intrinsics"
                    : " (camera intrinsics not written: not determined)");
  }
}

}  // namespace

void add_calibrate_command(CLI::App& app) {
  CLI::App* calibrate =
      app.add_subcommand("calibrate", "Calibrate the camera (chessboard) or the geometry (phantom, z-steps)");
  calibrate->require_subcommand(1);

  auto camera_arguments = std::make_shared<CameraArguments>();
  CLI::App* camera = calibrate->add_subcommand(
      "camera", "Chessboard calibration: px/mm at the bed, and the intrinsics when the views determine them");
  camera->add_option("--images", camera_arguments->images, "Folder of chessboard images")
      ->required()
      ->check(CLI::ExistingDirectory);
  camera->add_option("--board", camera_arguments->board, "Inner corners, COLUMNSxROWS")->capture_default_str();
  camera->add_option("--square-mm", camera_arguments->square_mm, "Chessboard square size in mm")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  camera->add_option("--config", camera_arguments->config,
                     "Scanner profile (configs/*.json): D and d for the calibration file; default: the study's");
  camera->add_option("-o,--out", camera_arguments->out, "Write a calibration file with what was determined");
  camera->add_flag("--json", camera_arguments->json, "Print the result as JSON on stdout");
  camera->add_flag("--fix-k3", camera_arguments->fix_k3, "Do not fit k3");
  camera->add_flag("--zero-tangential", camera_arguments->zero_tangential, "Do not fit p1, p2");
  camera->callback([camera_arguments] { run_camera(*camera_arguments); });

  add_calibrate_phantom_subcommand(*calibrate);
  add_calibrate_z_steps_subcommand(*calibrate);
}

}  // namespace layerscan::daemon
