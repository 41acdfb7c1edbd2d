// The virtual printer's scanner head: a camera and a line laser riding on the print head, looking straight down
// at what the deposition model has printed so far. Frames come from render_laser_frame (laser_scene.h) with the
// camera at the head's TRUE position (a layer shift moves the camera with the nozzle) plus an optional random
// vibration jitter per frame.
//
// Pose: the camera axis is camera_offset_mm beside the nozzle in XY and camera_above_nozzle_mm above the nozzle
// tip, so the camera's height above the bed is nozzle Z + camera_above_nozzle_mm. With the profile's 75 mm and the
// study's optics (the sheet crosses the optical axis 80 mm below the camera), a surface at the nozzle's height
// is lit 2.3 mm towards -X of the image centre, and the bare bed under a head at Z = 5 exactly under it.
#pragma once

#include <array>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <opencv2/core.hpp>
#include <random>
#include <string>

#include "layerscan/common/config.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/laser_scene.h"

namespace layerscan::sim {

struct VirtualScannerOptions {
  LaserCamera camera;          // from "camera" (width, height, focal) and "scanner" (baseline d, laser angle)
  LaserAppearance appearance;  // from "virtual_printer.scanner"
  std::array<double, 2> camera_offset_mm{40.0,
                                         0.0};  // camera axis relative to the nozzle ("scan_plan.camera_offset_mm")
  double camera_above_nozzle_mm = 75.0;         // "scan_plan.camera_above_nozzle_mm"
  double vibration_jitter_mm = 0.0;             // random head jitter per frame (std dev, X and Y)
  // Random change of the camera's height per frame (std dev): the real staircase's level medians move by
  // +-0.01-0.03 mm from one frame to the next (bench/README.md, fifteenth session).
  double height_jitter_mm = 0.0;
  std::uint64_t seed = 1;

  std::string check() const;
  // camera.{width_px, height_px, focal_length_px, principal_point_px}, scanner.{baseline_mm, laser_angle_deg,
  // sheet_offset_mm}, scan_plan.{camera_offset_mm, camera_above_nozzle_mm}, virtual_printer.scanner.{
  // stripe_sigma_px, peak_intensity, part_albedo, background, ambient_other_channels, noise_sigma, jpeg_quality,
  // speckle_contrast, speckle_length_px, blur_sigma_px, vibration_jitter_mm, height_jitter_mm, seed, as_built}.
  // "as_built": {baseline_mm, laser_angle_deg, camera_above_nozzle_mm} is the head as mounted, unknown to the
  // measurement (which keeps the profile's nominal values): what `calibrate z-steps` has to find. Errors name file and
  // field.
  static VirtualScannerOptions from_config(const ConfigNode& root);
};

class VirtualScanner {
 public:
  // `deposition` must outlive the scanner.
  VirtualScanner(const DepositionModel& deposition, VirtualScannerOptions options);

  // Thread-safe; every frame has its own noise (seed + frame number).
  cv::Mat render();                                       // BGR frame at the head's current TRUE position
  cv::Mat render_at(const AxesPosition& nozzle);          // at an explicit true nozzle position (machine mm)
  CameraPose pose_for(const AxesPosition& nozzle) const;  // camera at nozzle + offset, height nozzle.z + above
  const VirtualScannerOptions& options() const;
  std::uint64_t frames_rendered() const;

 private:
  const DepositionModel& deposition_;
  VirtualScannerOptions options_;
  mutable std::mutex mutex_;  // guards the jitter generator and the frame counter
  std::mt19937_64 jitter_random_;
  std::uint64_t frames_ = 0;
};

// The virtual camera's record of the frames it took, for host-side checks of scan placement
// (tests/printer/scan_placement.py): one JSON line per frame with the head's TRUE position (x, y, z in mm),
// whether it was still moving, and after_command, the executed log's index of the last command started.
class CaptureLog {
 public:
  explicit CaptureLog(const std::filesystem::path& path);  // truncates; throws FileError
  void record(const AxesPosition& head, bool moving, std::size_t after_command);

 private:
  std::mutex mutex_;
  std::ofstream out_;
};

}  // namespace layerscan::sim
