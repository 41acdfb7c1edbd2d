// The in-situ monitoring job: print a G-code file with scan blocks between layers, take a snapshot at every scan
// step, and check each scanned layer against the model while the print goes on.
//
//   job thread:    stream the injected file -> at each "@layerscan snapshot": M400 + M114, check the position,
//                  capture -> hand the frame to the worker -> resume at once
//   worker thread: frame -> laser line -> points at the camera's real pose -> layer height map; at the end of a
//                  scan block: expected surface (model + toolpaths), comparison, defects, layer report
// The print never waits for image processing. Pausing and stopping (by the user, by a signal, or because of a
// defect) take effect where the head is parked above the print: at a scan step, retracted, clear of the part.
#pragma once

#include <Eigen/Core>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <filesystem>
#include <functional>
#include <future>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/common/scan_layer.h"
#include "layerscan/daemon/job_state.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/gcode/machine_state.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/deviation.h"
#include "layerscan/inspect/job_report.h"
#include "layerscan/inspect/layer_inspector.h"
#include "layerscan/inspect/model.h"
#include "layerscan/inspect/scanner_profile.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/printer/serial_port.h"

namespace layerscan {
class ConfigNode;
}

namespace layerscan::daemon {

// Requests from outside the job thread (signals, the command line, the service API).
struct JobControl {
  std::atomic<bool> stop{false};    // end the print safely, keep the results
  std::atomic<bool> pause{false};   // park at the next scan step and wait
  std::atomic<bool> resume{false};  // leave a pause
  std::atomic<bool> paused{false};  // (state, set by the job)
};

struct PrintJobSettings {
  std::filesystem::path gcode_file;
  std::filesystem::path model_file;  // empty: no model; layers are judged against the G-code's toolpaths
  std::filesystem::path out_folder;  // the job folder
  // Explicit placement: the model's bounding-box centre at (x, y), rotated by z degrees about its own axis.
  std::optional<Eigen::Vector3d> placement;
  gcode::MachineProfile machine;
  gcode::InjectionOptions injection;  // scan plan and schedule
  inspect::ScannerProfile scanner;
  inspect::DefectOptions defects;
  double cell_mm = 0.2;                     // height-map grid
  inspect::ModelLoadOptions model_options;  // inspection.max_model_triangles: the STL's triangle cap
  double bead_flank_mm = 0.0;               // each side of a bead taken as its rounded flank, not its top (not judged)
  OnDefect on_defect = OnDefect::kContinue;
  std::filesystem::path reference_file;   // reuse this stored bed reference instead of scanning the bare bed
  double reference_drift_limit_mm = 0.1;  // a reused reference whose bed reads further off than this is refused
  double position_tolerance_mm = 0.05;    // M114 against the planned snapshot position
  printer::MarlinClient::Options client;
  std::string profile_name;
  std::string camera_name;
  std::string printer_name;
  std::string time_scale_note;  // e.g. "virtual printer at 200x speed-up: wall times are compressed"
  // Printer seconds per host second: 1 on a real printer, the virtual printer's speed-up. A sweep's frames are
  // placed on the printer's motion, so their host times are scaled by it.
  double printer_time_scale = 1.0;

  // A calibration file (calibration_file.h) over the profile's geometry: its laser sheet, camera and camera height
  // (`calibrate z-steps`), or its reverse geometry (`calibrate phantom`). Empty: the profile's.
  std::optional<inspect::Calibration> calibration;
  std::filesystem::path calibration_file;

  // Reads "machine", "scan_plan", the scanner sections and "defects"/"heightmap" of a profile.
  static PrintJobSettings from_config(const ConfigNode& root);
  // Loads `file` into `calibration` and applies what the job's plan needs of it now (the camera's height above the
  // nozzle; a phantom's reverse geometry). Throws ConfigError naming the file when it has no triangulation.
  void use_calibration(const std::filesystem::path& file);
};

// Another host (OctoPrint with the bridge plugin) streams the file and runs the scan blocks through its own link;
// the job hands it the blocks, checks the positions it reports, captures and inspects. One scan block as the host
// sends it: per step the moves (then M400 and M114 from the host, and a capture), then the return to the print.
struct HostScanBlock {
  struct Step {
    std::vector<std::string> commands;  // plain G-code, no line numbers or comments
    int step = 0;
    Eigen::Vector3d position_mm{0, 0, 0};  // where M114 must report the head before the capture (logical)
  };
  ScanLayer layer = ScanLayer::reference();
  std::size_t before_line = 0;  // 1-based line of the original file the block goes before
  double z_mm = 0.0;            // the layer's top
  // The file's G92 offsets there: a step's bed position is its M114 position plus this.
  Eigen::Vector3d coordinate_offset_mm{0, 0, 0};
  std::vector<Step> steps;
  std::vector<std::string> finish;
};

// What the host reports, handed from the HTTP threads to the job thread (HostChannel below).
struct HostEvent {
  enum class Kind { kBegin, kCapture, kScanDone, kFinish };
  Kind kind = Kind::kCapture;
  ScanLayer layer = ScanLayer::reference();
  int step = 0;
  Eigen::Vector3d position_mm{0, 0, 0};    // Capture: what M114 reported
  HostState state = HostState::kFinished;  // Finish: how the host's print ended
  std::string message;
};
struct HostReply {
  int status = 200;  // HTTP meaning: 200, 404 unknown layer/step, 409 wrong position or no job, 503 camera failed
  std::string error;
  HostAction action = HostAction::kContinue;  // ScanDone: what the host does next
  std::string message;
};

// A rendezvous between the HTTP threads (call) and the job thread (next/reply). Thread-safe.
class HostChannel {
 public:
  struct Pending {
    HostEvent event;
    std::shared_ptr<std::promise<HostReply>> reply;
  };
  // Hands `event` to the job and waits for its reply; a 409 reply when the job has ended or does not answer
  // within `timeout`.
  HostReply call(HostEvent event, std::chrono::milliseconds timeout);
  // The job thread: the next event, or nullopt after `timeout` or once closed.
  std::optional<Pending> next(std::chrono::milliseconds timeout);
  // The job has ended, or the service is shutting down: pending and later calls are refused.
  void close();
  bool closed() const;

 private:
  mutable std::mutex mutex_;
  std::condition_variable ready_;
  std::deque<Pending> queue_;
  bool closed_ = false;
};

// Called on the worker thread as layers finish, and on the job thread for state changes.
struct PrintJobHooks {
  std::function<void(const inspect::LayerResult&)> layer_done;
  std::function<void(JobState state, const std::string& message)> state_changed;
  std::function<void(std::size_t layer, std::size_t layer_count)> progress;
  // On the job thread, right after a scan block's last snapshot, before the print resumes (-1: the reference).
  std::function<void(const ScanLayer& layer)> scan_taken;
  // On the job thread, when the firmware has reported new temperatures (heating waits, M105 answers).
  std::function<void(const std::vector<printer::TemperatureReading>&)> temperatures;
  // On the job thread, when a position error is raised (PositionWatch): its text, as JobSummary::alerts keeps it.
  std::function<void(const std::string& alert)> alert;
};

struct PrintJobResult {
  JobState state = JobState::kFinished;  // kFinished, kStopped or kFailed (summary.state: its name)
  inspect::JobSummary summary;
  std::filesystem::path folder;
  int layers_scanned = 0;
  int layers_unscanned = 0;
  std::vector<inspect::UnscannedGroup> unscanned;  // those layers, grouped by why
  int defects = 0;
  std::vector<std::string> defect_lines;  // "layer 7 (z 2.40): missing_material at (104.2, 98.7) 4.1 mm2 -0.92 mm"
  // The same defect seen on consecutive scans (same type, centroid within 3 mm) as one entry.
  using DefectTrack = inspect::DefectTrack;
  std::vector<DefectTrack> defect_tracks;
  double estimated_print_s = 0.0;  // the kinematic estimate for the real machine
  double estimated_scan_s = 0.0;
  int sweeps_rerun_stepped = 0;  // sweep blocks whose timing or camera failed, scanned stepped instead
};

class PrintJob {
 public:
  // Reads and checks the G-code and the model, plans the scans and places the model. Throws layerscan::Error
  // (GcodeError, FileError, DataError "model does not match the G-code") before anything is sent.
  PrintJob(PrintJobSettings settings, PrintJobHooks hooks = {});
  ~PrintJob();
  PrintJob(const PrintJob&) = delete;
  PrintJob& operator=(const PrintJob&) = delete;

  // Connects and prints. Printer errors end the job with state kFailed (the results so far are kept);
  // camera errors only leave layers unscanned.
  PrintJobResult run(printer::SerialPort& port, printer::Camera& camera, JobControl& control);

  // The scan blocks for a host that prints the file itself (in file order; the reference first).
  const std::vector<HostScanBlock>& host_blocks() const;
  // Follows a host's print through `channel` until the host finishes it, or the channel is closed (the service
  // stops: state kStopped). A cancel or pause in `control` is answered to the host at its next scan_done; a
  // second cancel while the host has not finished ends the job at once.
  PrintJobResult run_for_host(HostChannel& channel, printer::Camera& camera, JobControl& control);

  const std::string& placement_source() const;
  Eigen::Vector3d placement() const;  // x, y, rotation in degrees
  const gcode::InjectionResult& injection() const;

  // Opaque: defined in daemon/src/print_job_impl.h, for the files the job is made of (its two runs are there).
  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace layerscan::daemon
