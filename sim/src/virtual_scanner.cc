#include "layerscan/sim/virtual_scanner.h"

#include <cmath>
#include <limits>
#include <nlohmann/json.hpp>

#include "layerscan/common/error.h"
#include "layerscan/inspect/scanner_profile.h"

namespace layerscan::sim {

std::string VirtualScannerOptions::check() const {
  if (std::string problem = camera.check(); !problem.empty()) return problem;
  if (!(camera_above_nozzle_mm > 1.0 && camera_above_nozzle_mm < 1000.0))
    return "camera_above_nozzle_mm must be in (1, 1000)";
  if (!(vibration_jitter_mm >= 0.0 && vibration_jitter_mm <= 5.0)) return "vibration_jitter_mm must be in [0, 5]";
  if (!(height_jitter_mm >= 0.0 && height_jitter_mm <= 1.0)) return "height_jitter_mm must be in [0, 1]";
  if (!(std::abs(camera_offset_mm[0]) <= 500.0 && std::abs(camera_offset_mm[1]) <= 500.0))
    return "camera_offset_mm must be within +-500";
  if (!(appearance.stripe_sigma_px > 0.0)) return "stripe_sigma_px must be > 0";
  if (!(appearance.noise_sigma >= 0.0)) return "noise_sigma must be >= 0";
  if (appearance.jpeg_quality < 0 || appearance.jpeg_quality > 100) return "jpeg_quality must be in [0, 100]";
  if (!(appearance.speckle_contrast >= 0.0 && appearance.speckle_contrast <= 1.0))
    return "speckle_contrast must be in [0, 1]";
  if (!(appearance.blur_sigma_px >= 0.0 && appearance.blur_sigma_px <= 20.0)) return "blur_sigma_px must be in [0, 20]";
  return {};
}

VirtualScannerOptions VirtualScannerOptions::from_config(const ConfigNode& root) {
  VirtualScannerOptions options;
  // The camera and the laser as the measurement reads them (one reader: inspect's scanner profile), plus the
  // sheet's mount error, which only the simulation has.
  const inspect::ScannerProfile profile = inspect::scanner_profile_from_config(root);
  LaserCamera& camera = options.camera;
  camera.width_px = profile.camera.width_px;
  camera.height_px = profile.camera.height_px;
  camera.cx_px = profile.camera.cx_px;
  camera.cy_px = profile.camera.cy_px;
  if (profile.camera.fx_px != profile.camera.fy_px) {
    root["camera"].fail("fy_px", "the virtual scanner renders with one focal length: fx_px and fy_px must agree");
  }
  camera.focal_length_px = profile.camera.fx_px;
  camera.mount = profile.mount;
  camera.baseline_mm = profile.geometry.baseline_mm;
  camera.sheet_angle_deg = profile.laser_angle_deg;
  camera.sheet_offset_mm = root["scanner"].number_in_or("sheet_offset_mm", -100.0, 100.0, camera.sheet_offset_mm);

  const ConfigNode plan = root["scan_plan"];
  if (const auto offset = plan.numbers_if("camera_offset_mm")) {
    if (offset->size() != 2) plan.fail("camera_offset_mm", "expected [x, y]");
    options.camera_offset_mm = {(*offset)[0], (*offset)[1]};
  }
  options.camera_above_nozzle_mm =
      plan.number_in_or("camera_above_nozzle_mm", 1.0, 1000.0, options.camera_above_nozzle_mm);

  const ConfigNode looks = root["virtual_printer"]["scanner"];
  // The head as built, which the measurement does not know: what a calibration has to find.
  if (looks.has("as_built")) {
    const ConfigNode built = looks["as_built"];
    camera.baseline_mm = built.number_in_or("baseline_mm", 1.0, 500.0, camera.baseline_mm);
    camera.sheet_angle_deg = built.number_in_or("laser_angle_deg", 5.0, 89.0, camera.sheet_angle_deg);
    options.camera_above_nozzle_mm =
        built.number_in_or("camera_above_nozzle_mm", 1.0, 1000.0, options.camera_above_nozzle_mm);
  }
  LaserAppearance& appearance = options.appearance;
  appearance.stripe_sigma_px = looks.number_in_or("stripe_sigma_px", 0.05, 50.0, appearance.stripe_sigma_px);
  appearance.peak_intensity = looks.number_in_or("peak_intensity", 0.0, 10000.0, appearance.peak_intensity);
  appearance.part_albedo = looks.number_in_or("part_albedo", 0.0, 10.0, appearance.part_albedo);
  appearance.background = looks.number_in_or("background", 0.0, 255.0, appearance.background);
  appearance.ambient_other_channels =
      looks.number_in_or("ambient_other_channels", 0.0, 255.0, appearance.ambient_other_channels);
  appearance.noise_sigma = looks.number_in_or("noise_sigma", 0.0, 100.0, appearance.noise_sigma);
  appearance.jpeg_quality = static_cast<int>(looks.number_in_or("jpeg_quality", 0.0, 100.0, appearance.jpeg_quality));
  appearance.speckle_contrast = looks.number_in_or("speckle_contrast", 0.0, 1.0, appearance.speckle_contrast);
  appearance.speckle_length_px = looks.number_in_or("speckle_length_px", 0.1, 1000.0, appearance.speckle_length_px);
  appearance.blur_sigma_px = looks.number_in_or("blur_sigma_px", 0.0, 20.0, appearance.blur_sigma_px);
  options.vibration_jitter_mm = looks.number_in_or("vibration_jitter_mm", 0.0, 5.0, options.vibration_jitter_mm);
  options.height_jitter_mm = looks.number_in_or("height_jitter_mm", 0.0, 1.0, options.height_jitter_mm);
  options.seed = static_cast<std::uint64_t>(
      looks.integer_in_or("seed", 0, std::numeric_limits<long long>::max(), static_cast<long long>(options.seed)));
  if (const std::string problem = options.check(); !problem.empty()) {
    throw ConfigError(root.file() + ": virtual scanner: " + problem);
  }
  return options;
}

VirtualScanner::VirtualScanner(const DepositionModel& deposition, VirtualScannerOptions options)
    : deposition_(deposition), options_(std::move(options)), jitter_random_(options_.seed) {
  if (const std::string problem = options_.check(); !problem.empty()) throw ConfigError("virtual scanner: " + problem);
}

const VirtualScannerOptions& VirtualScanner::options() const { return options_; }

std::uint64_t VirtualScanner::frames_rendered() const {
  std::lock_guard lock(mutex_);
  return frames_;
}

CameraPose VirtualScanner::pose_for(const AxesPosition& nozzle) const {
  CameraPose pose;
  pose.x_mm = nozzle.x_mm + options_.camera_offset_mm[0];
  pose.y_mm = nozzle.y_mm + options_.camera_offset_mm[1];
  pose.height_mm = nozzle.z_mm + options_.camera_above_nozzle_mm;
  return pose;
}

cv::Mat VirtualScanner::render() { return render_at(deposition_.head_position()); }

cv::Mat VirtualScanner::render_at(const AxesPosition& nozzle) {
  CameraPose pose = pose_for(nozzle);
  unsigned frame_seed = 0;
  {
    std::lock_guard lock(mutex_);
    ++frames_;
    if (options_.vibration_jitter_mm > 0.0) {
      std::normal_distribution<double> jitter(0.0, options_.vibration_jitter_mm);
      pose.x_mm += jitter(jitter_random_);
      pose.y_mm += jitter(jitter_random_);
    }
    if (options_.height_jitter_mm > 0.0) {
      std::normal_distribution<double> jitter(0.0, options_.height_jitter_mm);
      pose.height_mm += jitter(jitter_random_);
    }
    frame_seed = static_cast<unsigned>((options_.seed * 1000003u + frames_) & 0xffffffffu);
  }
  cv::Mat frame;
  deposition_.with_surface([&](const HeightField& surface) {
    frame = render_laser_frame(surface, pose, options_.camera, options_.appearance, frame_seed);
  });
  return frame;
}

CaptureLog::CaptureLog(const std::filesystem::path& path) : out_(path, std::ios::out | std::ios::trunc) {
  if (!out_) throw FileError(path.string() + ": cannot write the capture log");
}

void CaptureLog::record(const AxesPosition& head, bool moving, std::size_t after_command) {
  const nlohmann::json entry{
      {"after_command", after_command}, {"moving", moving}, {"x", head.x_mm}, {"y", head.y_mm}, {"z", head.z_mm}};
  std::lock_guard lock(mutex_);
  out_ << entry.dump() << '\n' << std::flush;
}

}  // namespace layerscan::sim
