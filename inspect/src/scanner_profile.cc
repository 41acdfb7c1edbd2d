#include "layerscan/inspect/scanner_profile.h"

#include <cmath>

#include "layerscan/common/error.h"

namespace layerscan::inspect {

std::string DriftOptions::check() const {
  if (!(bed_band_px > 0.0)) return "drift.bed_band_px must be > 0";
  if (!(min_bed_fraction >= 0.0 && min_bed_fraction <= 1.0)) return "drift.min_bed_fraction must be in [0, 1]";
  return {};
}

std::string HeightMapOptions::check() const {
  // Below 0.01 mm a cell is far smaller than a camera pixel on the bed (~0.1 mm) and the grid explodes.
  if (!(cell_mm >= 0.01 && cell_mm <= 50.0)) return "heightmap.cell_mm must be in [0.01, 50]";
  return {};
}

namespace {

void read_camera(const ConfigNode& node, CameraIntrinsics& camera) {
  camera.width_px = static_cast<int>(node.integer_in_or("width_px", 8, 20000, camera.width_px));
  camera.height_px = static_cast<int>(node.integer_in_or("height_px", 8, 20000, camera.height_px));
  camera.cx_px = (camera.width_px - 1) / 2.0;
  camera.cy_px = (camera.height_px - 1) / 2.0;
  if (node.has("focal_length_px")) {
    camera.fx_px = camera.fy_px = node.number_in("focal_length_px", 1.0, 1e6);
  }
  camera.fx_px = node.number_in_or("fx_px", 1.0, 1e6, camera.fx_px);
  camera.fy_px = node.number_in_or("fy_px", 1.0, 1e6, camera.fy_px);
  if (auto principal = node.numbers_if("principal_point_px")) {
    if (principal->size() != 2) node.fail("principal_point_px", "expected [column, row]");
    camera.cx_px = (*principal)[0];
    camera.cy_px = (*principal)[1];
  }
  if (auto distortion = node.numbers_if("distortion")) {
    if (distortion->size() != 5) node.fail("distortion", "expected 5 numbers [k1, k2, p1, p2, k3]");
    for (int i = 0; i < 5; ++i)
      camera.distortion[static_cast<std::size_t>(i)] = (*distortion)[static_cast<std::size_t>(i)];
  }
}

void read_mount(const ConfigNode& node, CameraMount& mount) {
  mount.rotation_deg = static_cast<int>(node.integer_in_or("rotation_deg", 0, 270, mount.rotation_deg));
  mount.mirrored = node.boolean_or("mirrored", mount.mirrored);
  if (const std::string problem = mount.check(); !problem.empty())
    node.fail("rotation_deg", "must be 0, 90, 180 or 270");
}

void read_scanner(const ConfigNode& node, ScannerProfile& profile) {
  auto& geometry = profile.geometry;
  geometry.camera_to_bed_mm = node.number_in_or("camera_to_bed_mm", 1.0, 2000.0, geometry.camera_to_bed_mm);
  profile.laser_angle_deg = node.number_in_or("laser_angle_deg", 1.0, 89.0, profile.laser_angle_deg);
  const double pi = std::acos(-1.0);
  const double baseline_from_angle = geometry.camera_to_bed_mm / std::tan(profile.laser_angle_deg * pi / 180.0);
  geometry.baseline_mm = node.number_in_or("baseline_mm", 0.1, 2000.0, baseline_from_angle);
  geometry.pixels_per_mm = node.number_in_or("pixels_per_mm", 0.01, 10000.0, geometry.pixels_per_mm);
  profile.step_mm = node.number_in_or("step_mm", 0.001, 100.0, profile.step_mm);
  const std::string axis = node.choice_or("scan_axis", {"x", "y"}, "x");
  profile.scan_axis = *parse_bed_axis(axis);
  profile.laser_colour = node.choice_or("laser_colour", kLaserColours, profile.laser_colour);
}

void read_extraction(const ConfigNode& node, LineExtractionOptions& options) {
  if (node.has("method")) {
    const auto method = parse_line_method(node.string("method"));
    if (!method) node.fail("method", "unknown method \"" + node.string("method") + "\" (seed, centroid, gauss)");
    options.method = *method;
  }
  if (node.has("channel")) {
    const auto channel = parse_laser_channel(node.string("channel"));
    if (!channel) {
      node.fail("channel", "unknown channel \"" + node.string("channel") + "\" (luminosity, red, red-minus-other)");
    }
    options.channel = *channel;
  }
  options.min_gradient = node.number_in_or("min_gradient", 0.0, 1e6, options.min_gradient);
  options.max_edge_separation_px =
      node.number_in_or("max_edge_separation_px", 0.5, 1e4, options.max_edge_separation_px);
  options.min_peak_contrast = node.number_in_or("min_peak_contrast", 0.0, 255.0, options.min_peak_contrast);
  options.centroid_threshold_fraction =
      node.number_in_or("centroid_threshold_fraction", 0.0, 1.0, options.centroid_threshold_fraction);
  options.window_half_width_px =
      static_cast<int>(node.integer_in_or("window_half_width_px", 2, 100, options.window_half_width_px));
  options.column_min_px = static_cast<int>(node.integer_in_or("column_min_px", -1, 20000, options.column_min_px));
  options.column_max_px = static_cast<int>(node.integer_in_or("column_max_px", -1, 20000, options.column_max_px));
  if (const std::string problem = options.check(); !problem.empty()) node.fail("", problem);
}

}  // namespace

ScannerProfile scanner_profile_from_config(const ConfigNode& root) {
  ScannerProfile profile;
  profile.source = root.file();
  profile.name = root.string_or("name", profile.name);
  read_camera(root["camera"], profile.camera);
  read_mount(root["camera"]["mount"], profile.mount);
  read_scanner(root["scanner"], profile);
  read_extraction(root["extraction"], profile.extraction);
  const bool red_channel =
      profile.extraction.channel == LaserChannel::kRed || profile.extraction.channel == LaserChannel::kRedMinusOther;
  if (red_channel && profile.laser_colour != "red") {
    root["extraction"].fail("channel", "\"" + to_string(profile.extraction.channel) +
                                           "\" reads the red channel, but scanner.laser_colour is \"" +
                                           profile.laser_colour + "\" (use \"luminosity\")");
  }

  const ConfigNode filter = root["filter"];
  profile.filter.reference_window_rows =
      static_cast<int>(filter.integer_in_or("reference_window_rows", 1, 201, profile.filter.reference_window_rows));
  profile.filter.scan_median_rows =
      static_cast<int>(filter.integer_in_or("scan_median_rows", 1, 101, profile.filter.scan_median_rows));
  if (const std::string problem = profile.filter.check(); !problem.empty()) filter.fail("", problem);

  const ConfigNode drift = root["drift"];
  profile.drift.enabled = drift.boolean_or("enabled", profile.drift.enabled);
  profile.drift.fit_tilt = drift.boolean_or("fit_tilt", profile.drift.fit_tilt);
  profile.drift.bed_band_px = drift.number_or("bed_band_px", profile.drift.bed_band_px);
  profile.drift.min_bed_fraction = drift.number_or("min_bed_fraction", profile.drift.min_bed_fraction);
  if (const std::string problem = profile.drift.check(); !problem.empty()) drift.fail("", problem);

  const ConfigNode heightmap = root["heightmap"];
  profile.heightmap.cell_mm = heightmap.number_in_or("cell_mm", 0.01, 50.0, profile.heightmap.cell_mm);
  if (const std::string problem = profile.heightmap.check(); !problem.empty()) heightmap.fail("cell_mm", problem);

  if (const std::string problem = profile.geometry.check(); !problem.empty()) root["scanner"].fail("", problem);
  if (const std::string problem = profile.camera.check(); !problem.empty()) root["camera"].fail("", problem);

  // Keys of these sections that other readers own: the camera to open and its stream timing (daemon's
  // camera_options_from_profile), the virtual scanner's sheet offset.
  for (const char* key : {"source", "frame_rate_hz", "exposure_ms", "stream_latency_ms"}) root["camera"].mark_read(key);
  root["scanner"].mark_read("sheet_offset_mm");
  for (const char* section : {"camera", "scanner", "extraction", "filter", "drift", "heightmap"}) {
    for (std::string& message : root[section].take_unread_keys()) profile.warnings.push_back(std::move(message));
  }
  return profile;
}

ScannerProfile load_scanner_profile(const std::filesystem::path& path) {
  return scanner_profile_from_config(load_config(path));
}

}  // namespace layerscan::inspect
