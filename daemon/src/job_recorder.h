// The job folder as a job goes: the report (report.json, report.html, layers/NNNN, points.ply, through
// inspect::JobReportWriter), reference.json, and the job's count and list of the defects found. Not
// thread-safe: the inspection worker records while the print runs, the job thread once the worker has ended.
#pragma once

#include <Eigen/Core>
#include <filesystem>
#include <string>
#include <vector>

#include "layerscan/daemon/job_state.h"
#include "layerscan/inspect/in_situ.h"
#include "layerscan/inspect/job_report.h"
#include "layerscan/inspect/layer_inspector.h"

namespace layerscan::daemon {

struct PrintJobSettings;

class JobRecorder {
 public:
  // What the report says about the job before its first layer.
  struct Start {
    std::string model_summary;           // the model's brief report, or why there is none
    Eigen::Vector3d placement{0, 0, 0};  // x, y, rotation in degrees
    std::string placement_source;
    std::string camera;  // the camera's description
    int layer_count = 0;
  };
  // Creates the job folder (settings.out_folder) and its first report; throws FileError when it cannot.
  JobRecorder(const PrintJobSettings& settings, const Start& start);

  const std::filesystem::path& folder() const { return writer_.folder(); }

  // reference.json: the bed as the reference scan measured it.
  void record_reference(const inspect::BedReference& bed);
  // Counts, lists and logs a scanned layer's defects ("defect: ..." for the `fresh` ones, first seen now).
  void record_defects(const inspect::LayerResult& layer, const std::vector<bool>& fresh);
  // The layer's folder and its entry in the report (scanned or not).
  void record_layer(const inspect::LayerResult& layer);
  // The job's end: the report again, with `state` and the rest of `summary`.
  void finish(JobState state, inspect::JobSummary summary);

  int layers_scanned() const { return layers_scanned_; }
  int layers_unscanned() const { return layers_unscanned_; }
  // The layers due a scan that did not get one, grouped by why.
  std::vector<inspect::UnscannedGroup> unscanned() const { return inspect::unscanned_by_reason(unscanned_); }
  int defect_count() const { return static_cast<int>(defect_lines_.size()); }
  // "layer 7 (z 2.40): missing_material at (104.2, 98.7) 4.1 mm2 -0.92 mm", in the order found.
  const std::vector<std::string>& defect_lines() const { return defect_lines_; }

 private:
  inspect::JobReportWriter writer_;
  int layers_scanned_ = 0;
  int layers_unscanned_ = 0;
  std::vector<inspect::LayerResult> unscanned_;  // their records without maps
  std::vector<std::string> defect_lines_;
};

}  // namespace layerscan::daemon
