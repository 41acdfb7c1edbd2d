// The job folder as a job goes (job_recorder.h).
#include "job_recorder.h"

#include <spdlog/spdlog.h>

#include <cstdio>

#include "layerscan/common/atomic_file.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/print_job.h"

namespace layerscan::daemon {
namespace {

inspect::JobInfo job_info(const PrintJobSettings& settings, const JobRecorder::Start& start) {
  inspect::JobInfo info;
  info.job = settings.gcode_file.stem().string() + " " + local_time();
  info.gcode_file = settings.gcode_file.string();
  info.model_file = settings.model_file.string();
  info.model_summary = start.model_summary;
  info.model_placement_mm = Eigen::Vector3d(start.placement.x(), start.placement.y(), 0.0);
  info.model_rotation_deg = start.placement.z();
  info.placement_source = start.placement_source;
  info.profile = settings.profile_name;
  if (!settings.calibration_file.empty()) {
    info.profile += ", triangulation from calibration " + settings.calibration_file.string();
  }
  info.camera = start.camera;
  info.printer = settings.printer_name;
  info.started_at = local_time();
  info.layer_count = start.layer_count;
  return info;
}

}  // namespace

JobRecorder::JobRecorder(const PrintJobSettings& settings, const Start& start)
    : writer_(settings.out_folder, job_info(settings, start)) {}

void JobRecorder::record_reference(const inspect::BedReference& bed) {
  write_file_atomically(folder() / "reference.json", bed.to_json().dump(1) + "\n");
}

void JobRecorder::record_defects(const inspect::LayerResult& layer, const std::vector<bool>& fresh) {
  for (std::size_t i = 0; i < layer.comparison.defects.size(); ++i) {
    const inspect::Defect& defect = layer.comparison.defects[i];
    char line[256];
    std::snprintf(line, sizeof line, "%s (z %.2f): %s at (%.1f, %.1f) %.1f mm2 %+.2f mm", layer.id.label().c_str(),
                  layer.z_mm, inspect::to_string(defect.type).c_str(), defect.centroid_mm.x(), defect.centroid_mm.y(),
                  defect.area_mm2, defect.max_deviation_mm);
    defect_lines_.emplace_back(line);
    if (i < fresh.size() && fresh[i]) {
      spdlog::warn("defect: {}", line);
    } else {
      spdlog::debug("defect still there: {}", line);
    }
  }
}

void JobRecorder::record_layer(const inspect::LayerResult& layer) {
  ++(layer.scanned ? layers_scanned_ : layers_unscanned_);
  if (!layer.scanned) {
    inspect::LayerResult record;
    record.id = layer.id;
    record.unscanned_reason = layer.unscanned_reason;
    unscanned_.push_back(std::move(record));
  }
  writer_.add_layer(layer);
}

void JobRecorder::finish(JobState state, inspect::JobSummary summary) {
  summary.state = std::string(to_string(state));
  writer_.finish(summary);
}

}  // namespace layerscan::daemon
