#include "layerscan/inspect/calibration_file.h"

#include <cmath>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"

namespace layerscan::inspect {
namespace {

constexpr double kLargeMm = 1e5;
constexpr double kLargePx = 1e7;

void fail_unless_valid(const ConfigNode& section, const std::string& error) {
  if (!error.empty()) section.fail("", error);
}

ReverseGeometry read_reverse_geometry(const ConfigNode& section) {
  ReverseGeometry geometry;
  geometry.camera_to_bed_mm = section.number_in("camera_to_bed_mm", 1e-6, kLargeMm);
  geometry.baseline_mm = section.number_in("baseline_mm", 1e-6, kLargeMm);
  geometry.pixels_per_mm = section.number_in("pixels_per_mm", 1e-6, kLargePx);
  fail_unless_valid(section, geometry.check());
  return geometry;
}

CameraIntrinsics read_camera(const ConfigNode& section) {
  CameraIntrinsics camera;
  camera.width_px = static_cast<int>(section.integer_in("width_px", 1, 100000));
  camera.height_px = static_cast<int>(section.integer_in("height_px", 1, 100000));
  camera.fx_px = section.number_in("fx_px", 1e-6, kLargePx);
  camera.fy_px = section.number_in("fy_px", 1e-6, kLargePx);
  camera.cx_px = section.number_in("cx_px", 0.0, camera.width_px);
  camera.cy_px = section.number_in("cy_px", 0.0, camera.height_px);
  const std::vector<double> distortion = section.numbers("distortion");
  if (distortion.size() != camera.distortion.size()) {
    section.fail("distortion", "expected 5 numbers [k1, k2, p1, p2, k3], got " + std::to_string(distortion.size()));
  }
  std::copy(distortion.begin(), distortion.end(), camera.distortion.begin());
  fail_unless_valid(section, camera.check());
  return camera;
}

LaserPlane read_laser_plane(const ConfigNode& section) {
  LaserPlane plane;
  const std::vector<double> normal = section.numbers("normal_in_camera");
  if (normal.size() != 3) section.fail("normal_in_camera", "expected 3 numbers, got " + std::to_string(normal.size()));
  plane.normal_in_camera = Eigen::Vector3d(normal[0], normal[1], normal[2]);
  const double length = plane.normal_in_camera.norm();
  if (!(std::abs(length - 1.0) <= 1e-6)) {
    section.fail("normal_in_camera", "must be a unit vector (length " + std::to_string(length) + ")");
  }
  plane.normal_in_camera /= length;
  plane.distance_mm = section.number_in("distance_mm", -kLargeMm, kLargeMm);
  return plane;
}

Calibration calibration_from_config(const ConfigNode& root) {
  if (!root.is_object()) root.fail("", "expected a JSON object");
  const std::string format = root.string("format");
  if (format != kCalibrationFormat) {
    root.fail("format", "expected \"" + std::string(kCalibrationFormat) + "\", got \"" + format + "\"");
  }
  const long long version = root.integer("version");
  if (version != kCalibrationVersion) {
    root.fail("version", "this layerscan reads version " + std::to_string(kCalibrationVersion) +
                             ", the file is version " + std::to_string(version));
  }
  Calibration calibration;
  if (root.has("reverse_geometry")) calibration.reverse_geometry = read_reverse_geometry(root["reverse_geometry"]);
  if (root.has("camera")) calibration.camera = read_camera(root["camera"]);
  if (root.has("laser_plane")) calibration.laser_plane = read_laser_plane(root["laser_plane"]);
  if (root.has("head")) {
    calibration.camera_above_nozzle_mm = root["head"].number_in("camera_above_nozzle_mm", 1.0, 1000.0);
  }
  if (root.has("provenance")) {
    const ConfigNode provenance = root["provenance"];  // throws unless an object
    calibration.provenance = *provenance.json();
  }
  return calibration;
}

}  // namespace

nlohmann::json calibration_to_json(const Calibration& calibration) {
  nlohmann::json root{{"format", kCalibrationFormat}, {"version", kCalibrationVersion}};
  if (calibration.reverse_geometry) {
    const ReverseGeometry& geometry = *calibration.reverse_geometry;
    root["reverse_geometry"] = {{"camera_to_bed_mm", geometry.camera_to_bed_mm},
                                {"baseline_mm", geometry.baseline_mm},
                                {"pixels_per_mm", geometry.pixels_per_mm}};
  }
  if (calibration.camera) {
    const CameraIntrinsics& camera = *calibration.camera;
    root["camera"] = {{"width_px", camera.width_px},    {"height_px", camera.height_px}, {"fx_px", camera.fx_px},
                      {"fy_px", camera.fy_px},          {"cx_px", camera.cx_px},         {"cy_px", camera.cy_px},
                      {"distortion", camera.distortion}};
  }
  if (calibration.laser_plane) {
    const LaserPlane& plane = *calibration.laser_plane;
    root["laser_plane"] = {
        {"normal_in_camera", {plane.normal_in_camera.x(), plane.normal_in_camera.y(), plane.normal_in_camera.z()}},
        {"distance_mm", plane.distance_mm}};
  }
  if (calibration.camera_above_nozzle_mm) {
    root["head"] = {{"camera_above_nozzle_mm", *calibration.camera_above_nozzle_mm}};
  }
  root["provenance"] = calibration.provenance.is_null() ? nlohmann::json::object() : calibration.provenance;
  return root;
}

void save_calibration(const std::filesystem::path& path, const Calibration& calibration) {
  // 17 significant digits (nlohmann's default) so a load gives back exactly the saved doubles.
  write_file_atomically(path, calibration_to_json(calibration).dump(2) + "\n");
}

Calibration load_calibration(const std::filesystem::path& path) { return calibration_from_config(load_config(path)); }

Calibration parse_calibration(const std::string& text, const std::string& origin) {
  return calibration_from_config(parse_config(text, origin));
}

}  // namespace layerscan::inspect
