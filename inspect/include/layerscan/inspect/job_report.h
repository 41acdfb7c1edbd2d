// The reports of an inspection job (a monitored print, or a replay checked against its model).
//
//   JOBDIR/layers/NNNN/measured.png, expected.png, deviation.png   pictures with scale bars (deviation: diverging
//                                                                  colour map, defect outlines)
//   JOBDIR/layers/NNNN/measured.tiff, expected.tiff, deviation.tiff raw float32 height maps (mm, NaN unmeasured)
//   JOBDIR/layers/NNNN/layer.json                                  numbers of the layer, defects
//   JOBDIR/report.json, report.html                                every layer so far, defect table, plot
//   JOBDIR/points.ply                                              the cumulative measured surface
//
// Every file is written atomically and report.json / report.html are rewritten after each layer, so a job folder
// that survives a crash of the process holds every completed layer and a readable report of them.
#pragma once

#include <Eigen/Core>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/inspect/deviation.h"
#include "layerscan/inspect/layer_inspector.h"

namespace layerscan::inspect {

struct JobInfo {
  std::string job;         // job name (e.g. the G-code file's stem plus start time)
  std::string gcode_file;  // empty for a replay
  std::string model_file;
  std::string model_summary;                    // ModelReport::brief()
  Eigen::Vector3d model_placement_mm{0, 0, 0};  // where the model's bounding-box centre (bottom) was put
  double model_rotation_deg = 0.0;
  std::string placement_source;  // "registered to the first layers' toolpaths", "explicit", "registered to the scan"
  std::string profile;           // profile name / file
  std::string camera;            // camera spec
  std::string printer;           // port, "virtual"
  std::string started_at;        // ISO 8601 local time
  int layer_count = 0;           // layers in the G-code (0 unknown)
};

// LayerResult, the record of one inspected (or skipped) layer, is the layer pipeline's (layer_inspector.h).

// Layers that were due a scan and did not get one, grouped by why: the reason's text up to its first " (" (its
// numbers differ per layer), with the first layer's full text as the example.
struct UnscannedGroup {
  std::string reason;   // "the head was not at the planned snapshot position"
  std::string example;  // the first such layer's full reason
  std::vector<ScanLayer> layers;
  std::string describe() const;  // "layers 9, 14: the head was not ... (M114 45.20, ...)"
};
std::vector<UnscannedGroup> unscanned_by_reason(const std::vector<LayerResult>& layers);

struct JobSummary {
  std::string state = "running";  // running, finished, stopped, failed, paused
  std::string message;            // why it stopped / failed
  double print_time_s = 0.0;      // wall time of the whole job
  double scan_overhead_s = 0.0;   // sum of the layers' scan_seconds (+ reference scan)
  int layers_printed = 0;
  // What needs the user's eye besides defects: position errors (the printer's coordinates stopped matching the
  // file's), in the order raised.
  std::vector<std::string> alerts;
};

// The layer.json content, and its entry in report.json's "layers".
nlohmann::json layer_json(const LayerResult& layer);
// A layer's folder under the job's layers/: "0007", "reference".
std::string layer_folder_name(const ScanLayer& layer);
// report.json: {"job":..., "model":..., "layers":[{"index","z_mm","coverage","defects":[{"type","bbox_mm",
// "area_mm2","max_deviation_mm"}...]}...], "scan_overhead_s":..., "print_time_s":..., ...}
// "defect_tracks": each physical defect once (DefectTracker over the layers in order, tracks_radius_mm), beside the
// per-layer lists.
nlohmann::json report_json(const JobInfo& info, const std::vector<LayerResult>& layers, const JobSummary& summary,
                           double track_radius_mm = 3.0);
// The layers' defects joined into physical ones, as the job's inspector joins them.
std::vector<DefectTrack> defect_tracks(const std::vector<LayerResult>& layers, double track_radius_mm);

struct JobReportOptions {
  int flush_every = 10;                     // rewrite the surface PLY every this many layers (and on finish)
  double track_radius_mm = 3.0;             // defects seen again within this are one (DefectTracker)
  std::string surface_file = "points.ply";  // name of the cumulative surface in the job folder

  std::string check() const;
};

// Writes a job folder as the job goes. Not thread-safe: one writer thread.
class JobReportWriter {
 public:
  // Creates the folder (and layers/). Throws FileError when it cannot.
  JobReportWriter(std::filesystem::path job_folder, JobInfo info);
  JobReportWriter(std::filesystem::path job_folder, JobInfo info, JobReportOptions options);

  // layers/NNNN/* for this layer, then report.json and report.html again. The images of a layer are not kept in
  // memory afterwards (only its numbers), so long prints stay small.
  void add_layer(const LayerResult& layer);
  // The cumulative surface: every layer's measured cells overwrite that bed-wide grid (same cell size as the
  // layers'; memory bounded by the bed, not by the print). points.ply (one vertex per measured cell, coloured by
  // height) is rewritten from it on finish() and every `flush_every` layers. Called by add_layer as well.
  void update_surface(const GridGeometry& grid, const cv::Mat1f& measured_mm);
  // Final state; rewrites report.json, report.html and points.ply.
  void finish(const JobSummary& summary);
  // Rewrites report.json / report.html with the state so far (e.g. paused).
  void update(const JobSummary& summary);

  const std::filesystem::path& folder() const { return folder_; }
  std::filesystem::path layer_folder(const ScanLayer& layer) const;  // layers/0007 (reference: layers/reference)
  const JobInfo& info() const { return info_; }
  // The layers added so far (numbers only).
  const std::vector<LayerResult>& layers() const { return layers_; }

 private:
  void write_reports();
  void write_surface();

  std::filesystem::path folder_;
  JobInfo info_;
  JobSummary summary_;
  std::vector<LayerResult> layers_;  // numbers only (maps released after writing)
  GridGeometry surface_grid_;
  cv::Mat1f surface_mm_;  // grows to cover every layer's grid
  int flush_every_ = 10;
  double track_radius_mm_ = 3.0;
  int since_flush_ = 0;
  std::string surface_file_ = "points.ply";
};

}  // namespace layerscan::inspect
