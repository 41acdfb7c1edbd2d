// Calibration files: what a calibration determined, and where it came from.
//
//   {"format": "layerscan-calibration", "version": 1,
//    "reverse_geometry": {"camera_to_bed_mm": 80, "baseline_mm": 37.3, "pixels_per_mm": 10.6277},
//    "camera": {"width_px": 640, "height_px": 480, "fx_px": .., "fy_px": .., "cx_px": .., "cy_px": ..,
//               "distortion": [k1, k2, p1, p2, k3]},
//    "laser_plane": {"normal_in_camera": [x, y, z], "distance_mm": ..},
//    "head": {"camera_above_nozzle_mm": ..},
//    "provenance": {...free-form: tool, inputs, verdicts, date...}}
//
// Every section is optional: a calibration writes only what it determined (a fronto-parallel chessboard set gives
// px/mm but no camera). A present section must be complete and valid; errors name the file and the field.
#pragma once

#include <filesystem>
#include <nlohmann/json.hpp>
#include <optional>

#include "layerscan/inspect/triangulation.h"

namespace layerscan::inspect {

struct Calibration {
  std::optional<ReverseGeometry> reverse_geometry;
  std::optional<CameraIntrinsics> camera;
  std::optional<LaserPlane> laser_plane;
  std::optional<double> camera_above_nozzle_mm;  // "head": the camera's optical centre above the nozzle tip
  nlohmann::json provenance = nlohmann::json::object();
};

inline constexpr const char* kCalibrationFormat = "layerscan-calibration";
inline constexpr int kCalibrationVersion = 1;

nlohmann::json calibration_to_json(const Calibration& calibration);
// Writes atomically (a crash never leaves a half-written calibration). Throws FileError.
void save_calibration(const std::filesystem::path& path, const Calibration& calibration);
// Throws ConfigError naming the file (and the field when malformed; unreadable files included, as load_config).
Calibration load_calibration(const std::filesystem::path& path);
// Same, from text; `origin` names it in messages.
Calibration parse_calibration(const std::string& text, const std::string& origin);

}  // namespace layerscan::inspect
