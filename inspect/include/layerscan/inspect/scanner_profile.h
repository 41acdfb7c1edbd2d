// The scanner part of a profile in configs/*.json: camera, triangulation geometry, extraction, drift handling
// and height-map grid. Every field has the study's value as default; a present but invalid field is an error
// naming the file and the field.
#pragma once

#include <filesystem>
#include <string>
#include <vector>

#include "layerscan/common/bed_axis.h"
#include "layerscan/common/config.h"
#include "layerscan/inspect/camera_frame.h"
#include "layerscan/inspect/laser_line.h"
#include "layerscan/inspect/line_filter.h"
#include "layerscan/inspect/triangulation.h"

namespace layerscan::inspect {

struct DriftOptions {
  bool enabled = true;   // re-register each frame's reference line on the rows that see the bare bed
  bool fit_tilt = true;  // also fit a slope along the rows (the line rotated slightly; seen in the real data)
  // Rows whose displacement from the bed cluster is within this band are treated as bed (px).
  double bed_band_px = 1.5;
  // A frame needs at least this fraction of its valid rows on the bed to estimate its own offset; otherwise
  // the offset is interpolated from neighbouring frames (and the summary says so).
  double min_bed_fraction = 0.10;

  std::string check() const;
};

struct HeightMapOptions {
  double cell_mm = 0.25;  // bed-grid cell size

  std::string check() const;
};

struct ScannerProfile {
  std::string name = "default";
  std::string source;  // file the profile came from ("" for built-in defaults)
  CameraIntrinsics camera;
  CameraMount mount;  // how the camera sits on the head (camera_frame.h): "camera": {"mount": {...}}
  ReverseGeometry geometry;
  double laser_angle_deg = 65.0;     // sheet angle to the bed; d = D / tan(angle) for the study's mount
  double step_mm = 1.0;              // head step between snapshots
  BedAxis scan_axis = BedAxis::kX;   // bed axis the head steps along
  std::string laser_colour = "red";  // one of kLaserColours; the red extraction channels need "red"
  LineExtractionOptions extraction;
  LineFilterOptions filter;
  DriftOptions drift;
  HeightMapOptions heightmap;
  // Unknown keys in the sections read ("p.json: scanner.baseline: unknown key, ignored (known: ...)"): for the
  // caller to log; they do not stop the profile from loading.
  std::vector<std::string> warnings;
};

inline const std::vector<std::string> kLaserColours{"red", "green", "blue"};

// Reads the "camera", "scanner", "extraction", "filter", "drift" and "heightmap" sections of a profile (all optional).
ScannerProfile scanner_profile_from_config(const ConfigNode& root);
// load_config(path) + scanner_profile_from_config.
ScannerProfile load_scanner_profile(const std::filesystem::path& path);

}  // namespace layerscan::inspect
