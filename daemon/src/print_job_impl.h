// PrintJob's inside, shared by its files:
//   print_job.cc         settings, preparing the job (injection, checks, model placement), what both runs share
//   print_job_run.cc     PrintJob::run: the job streams the file to the printer itself
//   print_job_host.cc    PrintJob::run_for_host: a host streams it; the job answers its bridge calls
//   host_channel.cc      the rendezvous between the HTTP threads and the job thread
//   model_placement.cc   where the model stands on the bed
//   inspection_worker.cc the image-processing thread
//   job_recorder.cc      the job folder
#pragma once

#include <chrono>
#include <optional>
#include <string>
#include <vector>

#include "inspection_worker.h"
#include "job_recorder.h"
#include "layerscan/common/check.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/gcode/time_estimate.h"
#include "model_placement.h"
#include "position_watch.h"

namespace layerscan::daemon {

using Clock = std::chrono::steady_clock;

inline double seconds_since(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

// Why the head is not where a snapshot was planned ("" when it is).
std::string position_problem(const std::optional<Eigen::Vector3d>& reported, const Eigen::Vector3d& planned,
                             double tolerance_mm);

// The blocks as a host runs them (print_job_host.cc): each step's moves, then the return to the print.
std::vector<HostScanBlock> host_blocks_for(const std::vector<gcode::PlannedScan>& scans);

// What one scan block saw so far, on the job thread.
struct BlockTally {
  std::optional<ScanLayer> layer;  // the block under way; none between blocks
  int frames = 0;
  int failed = 0;
  std::string failure;  // the first camera or position problem
  Clock::time_point started;
  double estimated_s = 0.0;  // the block's kinematic estimate
  // A sweep block: its frames wait here until every pass's timing held (else the block is re-run stepped).
  bool sweep = false;
  bool sweep_failed = false;
  std::vector<FrameItem> sweep_frames;
  std::vector<std::string> notes;

  void note(const std::string& problem) {
    if (problem.empty()) return;
    ++failed;
    if (failure.empty()) failure = problem;
  }
  ScanEndItem end() const {
    LAYERSCAN_CHECK(layer.has_value(), "a scan block ends only after it began");
    return {*layer, seconds_since(started), estimated_s, frames, failed, failure, notes};
  }
};

struct PrintJob::Impl {
  PrintJobSettings settings;
  PrintJobHooks hooks;
  gcode::InjectionResult injected;
  gcode::PrintAnalysis analysis;   // of the original file, with its extrusion segments
  std::vector<std::string> lines;  // the injected file, as run() streams it
  std::optional<inspect::Model> model;
  ModelPlacement placed;
  gcode::TimeEstimate estimate;
  inspect::InSituScanner scanner;
  std::optional<inspect::BedReference> stored_bed;  // settings.reference_file's
  std::vector<HostScanBlock> host_blocks;

  // The run under way (job thread). The worker uses the recorder: it is declared after it, and so ends first.
  JobState state = JobState::kStarting;
  std::string message;  // why the job stopped or failed, or what it is doing
  std::optional<JobRecorder> recorder;
  std::optional<InspectionWorker> worker;
  PositionWatch position_watch{0.0};  // set up by start()
  std::vector<std::string> alerts;    // position errors, in the order raised (JobSummary::alerts)
  bool alert_pending = false;         // raised and not yet acted on by the defect policy

  void prepare();
  // The start of either run: the job folder's report, and the worker.
  void start(printer::Camera& camera);
  void set_state(JobState new_state, std::string new_message);
  // A position error (PositionWatch): logged, kept for the summary, the hook told; the defect policy acts on it.
  void raise_alert(const std::string& alert);
  // The print reached `layer` (-1: the reference scan): the progress hook.
  void reached_layer(const ScanLayer& layer) const;
  // The kinematic estimate of `layer`'s scan block (0 when none is planned for it).
  double estimated_scan_s(const ScanLayer& layer) const;
  // Takes one frame at the head's reported position for (layer, step) and hands it to the worker; "" when it
  // did, else why not (the camera's error starts with "camera failed").
  std::string capture(printer::Camera& camera, const ScanLayer& layer, int step, const Eigen::Vector3d& head_mm);
  // A frame of `layer` taken with the nozzle at head_mm (machine mm), posed for the worker.
  FrameItem frame_at(const ScanLayer& layer, int step, cv::Mat image, const Eigen::Vector3d& head_mm) const;
  // Waits for the worker, writes the job's report and makes the result; state is where the run ended.
  // `rerun`: sweep blocks re-run stepped, and the first one's reason.
  PrintJobResult conclude(double print_seconds, int layers_printed, int rerun = 0, const std::string& rerun_why = "");
};

}  // namespace layerscan::daemon
