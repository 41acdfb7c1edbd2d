// Offline replay of a captured stepped scan against its reference scan of the bare bed:
// frames -> laser lines -> displacements -> drift-compensated heights -> height maps, levels, point cloud.
//
//   ReplayOptions options;  options.reference_folder = ...;  options.scan_folder = ...;
//   ReplayResult result = run_replay(options);          // throws layerscan::Error on bad input, writes nothing
//   write_replay_outputs(result, options, "out/");      // heights.csv, heightmap.png, points.ply, summary.json
#pragma once

#include <Eigen/Core>
#include <filesystem>
#include <functional>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/inspect/bed_registration.h"
#include "layerscan/inspect/frames.h"
#include "layerscan/inspect/height_map.h"
#include "layerscan/inspect/levels.h"
#include "layerscan/inspect/scanner_profile.h"

namespace layerscan::inspect {

struct ReplayOptions {
  std::filesystem::path reference_folder;
  std::filesystem::path scan_folder;
  ScannerProfile profile;
  // Triangulation geometry in force (the profile's, unless a calibration replaced it) and where it came from.
  ReverseGeometry geometry;
  std::string geometry_source = "profile";
  bool allow_count_mismatch = false;
  bool keep_overlays = false;  // for --trace: one overlay picture per scan frame
  int threads = 0;             // 0: one per core
  // A reference frame needs at least this share of rows with a line, else the folder has no usable laser line.
  double min_reference_fraction = 0.2;
  // Heights outside [min, max] are implausible and rejected (never clipped).
  double min_height_mm = -5.0;
  double max_height_fraction_of_camera_distance = 0.9;
  LevelOptions levels;
  // Called from the calling thread's context under a lock as frames finish: (done, total).
  std::function<void(std::size_t, std::size_t)> progress;

  std::string check() const;
};

struct ReplayFrame {
  std::filesystem::path reference_file;
  std::filesystem::path scan_file;
  int reference_rows = 0;  // rows where the reference line was found
  int scan_rows = 0;       // rows where the scan line was found
  int ambiguous_rows = 0;  // scan rows with a second peak (reflection)
  BedRegistration drift;
};

struct BedFlatness {
  RobustStats stats;        // heights of bare-bed cells away from the object
  double abs_p95_mm = 0.0;  // 95th percentile of |height| on those cells
};

struct ReplayTimings {
  double decode_s = 0.0;   // summed over frames (both folders)
  double extract_s = 0.0;  // summed over frames
  double triangulate_s = 0.0;
  double wall_s = 0.0;
};

struct ReplayResult {
  FramePairing pairing;
  std::vector<ReplayFrame> frames;
  cv::Size frame_size;
  StepHeightMap heights;
  std::vector<Eigen::Vector3d> points_mm;  // x along the scan, y along the image rows, z height
  BedHeightMap bed_grid;
  std::vector<HeightLevel> levels;             // all flat levels found, bed included, by height
  std::optional<std::size_t> bed_level_index;  // index into levels of the bare bed, if one was found
  BedFlatness bed;
  ReplayTimings timings;
  std::vector<std::string> warnings;
  std::vector<cv::Mat> overlays;  // with keep_overlays

  // Levels above the bed (the object's plateaus).
  std::vector<HeightLevel> object_levels() const;
};

ReplayResult run_replay(const ReplayOptions& options);

// Writes heights.csv, heightmap.png, heightmap_bed.tiff, points.ply, summary.json (and trace/NNNN.png with
// overlays) into `out_folder`, each file atomically. Only called after run_replay succeeded, so a failed replay
// leaves nothing behind.
void write_replay_outputs(const ReplayResult& result, const ReplayOptions& options,
                          const std::filesystem::path& out_folder);

// The summary.json content.
nlohmann::json replay_summary(const ReplayResult& result, const ReplayOptions& options);

}  // namespace layerscan::inspect
