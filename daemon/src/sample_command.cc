// `layerscan sample`: renders a bundled-free sample scan (a reference of the bare bed and a scan of a
// three-level staircase with the study's heights) with the virtual scanner's renderer, so the replay can be
// tried on a fresh clone without any captured data. The truth is written next to the frames.
#include <spdlog/spdlog.h>

#include <cmath>
#include <nlohmann/json.hpp>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/progress_bar.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/inspect/scanner_profile.h"
#include "layerscan/sim/laser_scene.h"

namespace layerscan::daemon {
namespace {

struct SampleArguments {
  std::string out;
  std::string config;
  unsigned seed = 1;
  double drift_px = 10.0;
  double drift_per_step_px = 0.1;
  double noise = 1.5;
  int jpeg_quality = 90;
};

// The staircase: three 12 mm treads of the study's levels, 24 mm wide, starting 16 mm into the scan.
constexpr double kLevels[3] = {4.69, 9.63, 14.55};
constexpr double kStairStart_mm = 16.0;
constexpr double kTread_mm = 12.0;
constexpr double kHalfWidth_mm = 12.0;

double staircase_height(double x_mm, double y_mm) {
  if (std::abs(y_mm) > kHalfWidth_mm) return 0.0;
  const double along = x_mm - kStairStart_mm;
  if (along < 0.0 || along >= 3 * kTread_mm) return 0.0;
  return kLevels[static_cast<int>(along / kTread_mm)];
}

void write_frame(const std::filesystem::path& path, const cv::Mat& frame, int quality) {
  write_image_file(path, frame, quality);
}

void run(const SampleArguments& arguments) {
  inspect::ScannerProfile profile;
  if (!arguments.config.empty()) profile = inspect::load_scanner_profile(arguments.config);
  log_profile_warnings(profile);
  sim::LaserCamera camera;
  camera.width_px = profile.camera.width_px;
  camera.height_px = profile.camera.height_px;
  camera.focal_length_px = profile.geometry.pixels_per_mm * profile.geometry.camera_to_bed_mm;
  camera.cx_px = profile.camera.cx_px;
  camera.cy_px = profile.camera.cy_px;
  camera.mount = profile.mount;
  camera.baseline_mm = profile.geometry.baseline_mm;
  camera.sheet_angle_deg = std::atan(profile.geometry.camera_to_bed_mm / profile.geometry.baseline_mm) * 180.0 / M_PI;
  sim::LaserAppearance appearance;
  appearance.noise_sigma = arguments.noise;
  appearance.jpeg_quality = 0;  // the frames are written as JPEG once, below

  const std::filesystem::path out = arguments.out;
  std::error_code error;
  for (const char* folder : {"reference", "scan"}) {
    std::filesystem::create_directories(out / folder, error);
    if (error) throw FileError((out / folder).string() + ": cannot create folder: " + error.message());
  }
  const sim::HeightField bare_bed{[](double, double) { return 0.0; }, 0.0};
  const sim::HeightField staircase{staircase_height, kLevels[2]};
  constexpr int kSteps = 65;
  ProgressBar progress("sample");
  for (int step = 0; step < kSteps; ++step) {
    sim::CameraPose pose;
    pose.x_mm = step * profile.step_mm;
    pose.height_mm = profile.geometry.camera_to_bed_mm;
    char name[64];
    std::snprintf(name, sizeof(name), "frame%04d.jpg", step);
    sim::LaserCamera reference_camera = camera;
    write_frame(out / "reference" / name,
                sim::render_laser_frame(bare_bed, pose, reference_camera, appearance, arguments.seed * 1000 + step),
                arguments.jpeg_quality);
    // The scan's image drifts against the reference's (the camera turned slightly on its mount), growing along
    // the scan as in the study's captures: the bare bed then reads below zero until re-registered.
    sim::LaserCamera scan_camera = camera;
    scan_camera.cx_px += arguments.drift_px + arguments.drift_per_step_px * step;
    write_frame(out / "scan" / name,
                sim::render_laser_frame(staircase, pose, scan_camera, appearance, arguments.seed * 1000 + 500 + step),
                arguments.jpeg_quality);
    progress.update(static_cast<std::size_t>(step + 1), kSteps);
  }
  progress.finish();
  const nlohmann::json truth = {{"object", "three-level staircase"},
                                {"levels_mm", {kLevels[0], kLevels[1], kLevels[2]}},
                                {"tread_mm", kTread_mm},
                                {"width_mm", 2 * kHalfWidth_mm},
                                {"start_mm", kStairStart_mm},
                                {"steps", kSteps},
                                {"step_mm", profile.step_mm},
                                {"drift_px", arguments.drift_px},
                                {"drift_per_step_px", arguments.drift_per_step_px},
                                {"noise", arguments.noise},
                                {"jpeg_quality", arguments.jpeg_quality},
                                {"seed", arguments.seed}};
  write_file_atomically(out / "truth.json", truth.dump(2) + "\n");
  std::printf("sample scan written to %s (reference/, scan/, truth.json): staircase of %.2f / %.2f / %.2f mm\n",
              out.c_str(), kLevels[0], kLevels[1], kLevels[2]);
}

}  // namespace

void add_sample_command(CLI::App& app) {
  auto arguments = std::make_shared<SampleArguments>();
  CLI::App* command =
      app.add_subcommand("sample", "Render a sample stepped scan (bare-bed reference + staircase) to try replay on");
  command->add_option("--out,-o", arguments->out, "Output folder")->required();
  command->add_option("--config", arguments->config, "Scanner profile whose geometry the frames follow");
  command->add_option("--seed", arguments->seed, "Noise seed");
  command->add_option("--drift-px", arguments->drift_px,
                      "Image shift of the scan against the reference at the first step (px)");
  command->add_option("--drift-per-step-px", arguments->drift_per_step_px, "Growth of that shift per step (px)");
  command->add_option("--noise", arguments->noise, "Sensor noise (grey levels)")->check(CLI::Range(0.0, 50.0));
  command->add_option("--jpeg-quality", arguments->jpeg_quality, "JPEG quality")->check(CLI::Range(10, 100));
  command->callback([arguments] { run(*arguments); });
}

}  // namespace layerscan::daemon
