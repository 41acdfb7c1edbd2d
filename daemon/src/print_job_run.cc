// PrintJob::run: the job streams the injected file to the printer itself. Between scan blocks the lines go out
// in batches the firmware buffers (the head keeps moving); at each "@layerscan snapshot" marker the batch ends
// with M400 + M114, the head's reported position is checked against the marker's, a frame is taken, and the head
// is where a pause or a stop takes effect (parked above the print). A sweep block ("@layerscan sweep" ..
// "sweep_end" per pass) streams the camera across each pass instead, places the frames on the pass's motion
// (sweep_timing.h) and hands them over at the block's end, or, when a pass's timing fails, runs the block's
// stepped twin; the end of each pass is where a pause or a stop takes effect.
#include <spdlog/spdlog.h>

#include <algorithm>
#include <string_view>
#include <utility>

#include "layerscan/common/error.h"
#include "layerscan/common/text.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/sweep_timing.h"
#include "layerscan/gcode/parser.h"
#include "print_job_impl.h"

namespace layerscan::daemon {
namespace {

// The pieces of an "@layerscan ..." line: the marker's verb and its key=value fields.
struct Marker {
  std::string verb;  // begin, snapshot, end
  gcode::Line line;
};

std::optional<Marker> parse_marker(const std::string& text) {
  if (text.find("@layerscan") == std::string::npos) return std::nullopt;
  const std::string_view view(text);
  const std::size_t start = view.find_first_not_of(" \t");
  if (start == std::string_view::npos || view.compare(start, 10, "@layerscan") != 0) return std::nullopt;
  gcode::Line line;
  gcode::parse_line(text, line);
  Marker marker;
  const std::size_t verb_start = view.find_first_not_of(" \t", start + 10);
  if (verb_start == std::string_view::npos) return std::nullopt;
  const std::size_t verb_end = view.find_first_of(" \t;", verb_start);
  marker.verb = std::string(
      view.substr(verb_start, verb_end == std::string_view::npos ? std::string_view::npos : verb_end - verb_start));
  marker.line = std::move(line);
  return marker;
}

double marker_number(const Marker& marker, std::string_view key) {
  const auto value = gcode::marker_field(marker.line, key);
  if (!value) throw GcodeError("@layerscan " + marker.verb + " marker without " + std::string(key) + "=");
  return std::stod(std::string(*value));
}

ScanLayer marker_layer(const Marker& marker) {
  const auto value = gcode::marker_field(marker.line, "layer");
  if (!value) throw GcodeError("@layerscan " + marker.verb + " marker without layer=");
  const std::optional<ScanLayer> layer = ScanLayer::parse(*value);
  if (!layer)
    throw GcodeError("@layerscan " + marker.verb + " marker: layer=" + std::string(*value) +
                     " is neither a layer index nor \"reference\"");
  return *layer;
}

// The file's G92 offsets where the block runs, as its begin marker states them (none: zero).
Eigen::Vector3d marker_offset(const Marker& marker) {
  const auto field = [&](std::string_view key) {
    const auto value = gcode::marker_field(marker.line, key);
    return value ? std::stod(std::string(*value)) : 0.0;
  };
  return {field("offset_x"), field("offset_y"), field("offset_z")};
}

// Where the closing M114 of a synchronised batch put the head on the bed (none when it gave no position): M114 reports
// logical positions, the markers machine ones (machine = logical + the file's G92 offset).
std::optional<Eigen::Vector3d> reported_head(const printer::StreamResult& synced, const Eigen::Vector3d& offset) {
  if (!synced.final_position) return std::nullopt;
  return Eigen::Vector3d(synced.final_position->x_mm, synced.final_position->y_mm, synced.final_position->z_mm) +
         offset;
}

// One run of the file over the printer link.
class StreamRun {
 public:
  StreamRun(PrintJob::Impl& job, printer::SerialPort& port, printer::Camera& camera, JobControl& control)
      : job_(job),
        settings_(job.settings),
        port_(port),
        camera_(camera),
        control_(control),
        client_(port, job.settings.client) {
    stream_options_.cancel = &control.stop;
    // While a batch streams too: an M109/M190 wait reports the heaters once a second, without any ok.
    stream_options_.temperatures = [this](const std::vector<printer::TemperatureReading>&) { report_temperatures(); };
  }

  PrintJobResult run() {
    try {
      stream_file();
    } catch (const Error& error) {
      job_.state = JobState::kFailed;
      job_.message = error.what();
      spdlog::error("print stopped: {}", error.what());
    }
    if (control_.stop || job_.state == JobState::kFailed) leave_safe();
    if (job_.state != JobState::kFailed) {
      if (control_.stop) {
        job_.state = JobState::kStopped;
        if (job_.message.empty()) job_.message = "stopped on request";
      } else {
        job_.state = JobState::kFinished;
      }
    }
    return job_.conclude(seconds_since(started_), layers_printed_, sweeps_rerun_, first_rerun_why_);
  }

 private:
  // Connects, then streams every line, scan blocks included (throws Error when the printer fails).
  void stream_file() {
    job_.set_state(JobState::kConnecting, port_.name());
    client_.connect();
    printer_usable_ = true;
    job_.set_state(JobState::kPrinting, "");
    for (std::size_t i = 0; i < job_.lines.size() && !control_.stop; ++i) run_line(job_.lines[i]);
    if (!control_.stop) flush(true);
    if (control_.stop) {
      job_.set_state(JobState::kStopping, job_.message.empty() ? "stop requested" : job_.message);
    }
  }

  void run_line(const std::string& line) {
    const std::optional<Marker> marker = parse_marker(line);
    if (!marker) {
      batch_.push_back(line);
    } else if (marker->verb == "begin") {
      begin_block(*marker);
    } else if (marker->verb == "snapshot") {
      snapshot(*marker);
    } else if (marker->verb == "sweep") {
      begin_pass(*marker);
    } else if (marker->verb == "sweep_end") {
      end_pass(*marker);
    } else if (marker->verb == "end") {
      end_block();
    }
  }

  void begin_block(const Marker& marker) {
    flush(false);  // the layer so far: buffered by the firmware, the head keeps moving
    const ScanLayer layer = marker_layer(marker);
    block_ = BlockTally{};
    block_.layer = layer;
    block_.started = Clock::now();
    block_.estimated_s = job_.estimated_scan_s(layer);
    block_.sweep = gcode::marker_field(marker.line, "method") == std::string_view("sweep");
    offset_ = marker_offset(marker);
    if (rerun_note_) block_.notes.push_back(*std::exchange(rerun_note_, std::nullopt));
    if (!layer.is_reference()) layers_printed_ = layer.index() + 1;
    job_.reached_layer(layer);
  }

  void snapshot(const Marker& marker) {
    const printer::StreamResult synced = flush(true);  // ends with M400 + M114
    if (control_.stop) return;
    ++block_.frames;
    const Eigen::Vector3d planned(marker_number(marker, "x"), marker_number(marker, "y"), marker_number(marker, "z"));
    const std::optional<Eigen::Vector3d> head = reported_head(synced, offset_);
    job_.position_watch.step(head, planned);
    std::string problem = position_problem(head, planned, settings_.position_tolerance_mm);
    LAYERSCAN_CHECK(block_.layer.has_value(), "a snapshot marker is inside a scan block");
    if (problem.empty())
      problem = job_.capture(camera_, *block_.layer, static_cast<int>(marker_number(marker, "step")), *head);
    block_.note(problem);
    park_point();
  }

  // A sweep's pass starts here: the head stands at the pass's start (checked), the camera streams.
  void begin_pass(const Marker& marker) {
    const printer::StreamResult synced = flush(true);
    if (control_.stop || block_.sweep_failed) return;
    const Eigen::Vector3d planned(marker_number(marker, "x"), marker_number(marker, "y"), marker_number(marker, "z"));
    std::string problem = position_problem(reported_head(synced, offset_), planned, settings_.position_tolerance_mm);
    if (problem.empty() && !camera_.streams()) problem = camera_.describe() + " does not stream";
    if (problem.empty()) {
      try {
        camera_.start_stream();
        streaming_ = true;
      } catch (const CameraError& error) {
        problem = std::string("camera failed: ") + error.what();
      }
    }
    if (!problem.empty()) return fail_sweep(problem);
    pending_pass_ = marker;
  }

  // The pass has ended (the M400 behind it is acknowledged): its frames, placed on its motion, or the reason
  // they cannot be.
  void end_pass(const Marker& marker) {
    const printer::StreamResult synced = flush(true);
    if (control_.stop || block_.sweep_failed) return;
    std::vector<printer::Snapshot> frames;
    try {
      streaming_ = false;
      frames = camera_.stop_stream();
    } catch (const CameraError& error) {
      return fail_sweep(std::string("camera failed: ") + error.what());
    }
    const std::optional<PassMarker> pass = pass_marker(pending_pass_);
    pending_pass_.reset();
    if (!pass) return fail_sweep("sweep_end without its sweep marker");
    if (!synced.first_sent_at || !synced.settled_at) return fail_sweep("the pass's timing was not recorded");
    const Eigen::Vector3d planned(marker_number(marker, "x"), marker_number(marker, "y"), marker_number(marker, "z"));
    const std::string problem =
        position_problem(reported_head(synced, offset_), planned, settings_.position_tolerance_mm);
    if (!problem.empty()) return fail_sweep("at the end of pass " + std::to_string(pass->index) + ": " + problem);
    std::vector<Clock::time_point> exposures;
    for (const printer::Snapshot& frame : frames) {
      exposures.push_back(frame.exposed_at != Clock::time_point{} ? frame.exposed_at : frame.captured_at);
    }
    const PassPlacement placed =
        timer_.place(pass->motion, {*synced.first_sent_at, *synced.settled_at}, exposures, camera_.exposure_s());
    if (!placed.ok) return fail_sweep("pass " + std::to_string(pass->index) + ": " + placed.problem);
    block_.notes.push_back("sweep pass " + std::to_string(pass->index) + ": " + std::to_string(placed.frames.size()) +
                           " frames " + format_number(placed.median_spacing_mm, 2) + " mm apart, blur " +
                           format_number(placed.blur_mm, 3) + " mm, motion " +
                           format_number(placed.delay_s * 1000.0, 0) + " ms after the command");
    for (const PlacedFrame& at : placed.frames) {
      const Eigen::Vector3d head = pass->from + pass->unit * at.distance_mm;
      FrameItem item = job_.frame_at(*block_.layer, static_cast<int>(block_.sweep_frames.size()),
                                     std::move(frames[at.frame].image), head);
      item.spacing_mm = pass->spacing_mm;
      block_.sweep_frames.push_back(std::move(item));
    }
    block_.frames += static_cast<int>(placed.frames.size());
    park_point();  // the pass has ended at the scan height, the camera stopped
  }

  void fail_sweep(const std::string& problem) {
    if (streaming_) {
      streaming_ = false;
      try {
        camera_.stop_stream();  // its frames are of no use now
      } catch (const CameraError&) {
      }
    }
    spdlog::warn("{}: sweep not usable ({}); the layer is scanned stepped instead", block_.layer->label(), problem);
    block_.sweep_failed = true;
    block_.failure = problem;
  }

  void end_block() {
    if (job_.hooks.scan_taken && block_.layer) job_.hooks.scan_taken(*block_.layer);
    if (block_.layer) {
      if (const auto alert = job_.position_watch.end_block(*block_.layer)) {
        job_.raise_alert(*alert);
        park_point();  // the head is still above the print, at the block's last step
      }
    }
    flush(false);  // the return to the print
    if (block_.sweep && block_.sweep_failed) {
      rerun_stepped();
      return;
    }
    for (FrameItem& frame : block_.sweep_frames) job_.worker->push(std::move(frame));
    job_.worker->push(block_.end());
    block_ = BlockTally{};
  }

  // A sweep whose timing failed: its frames are dropped and its stepped twin runs now (the sweep block has put
  // the head and the modes back where the print left them, which is where the twin starts from).
  void rerun_stepped() {
    const ScanLayer layer = *block_.layer;
    const std::string why = block_.failure;
    block_ = BlockTally{};
    const auto planned = std::find_if(job_.injected.scans.begin(), job_.injected.scans.end(),
                                      [&](const gcode::PlannedScan& scan) { return scan.layer == layer; });
    if (planned == job_.injected.scans.end() || !planned->fallback) {
      ScanEndItem nothing;
      nothing.layer = layer;
      nothing.failure = "sweep failed (" + why + ") and no stepped scan is planned";
      job_.worker->push(std::move(nothing));
      return;
    }
    if (sweeps_rerun_++ == 0) first_rerun_why_ = why;
    rerun_note_ = "scanned stepped: the sweep was not usable (" + why + ")";
    for (const std::string& line : planned->fallback->lines) {
      if (control_.stop) break;
      run_line(line);
    }
  }

  // The fields of the pending "@layerscan sweep" marker.
  struct PassMarker {
    int index = 0;
    Eigen::Vector3d from{0, 0, 0};
    Eigen::Vector3d unit{1, 0, 0};
    double spacing_mm = 0.0;
    gcode::PassMotion motion;
  };
  std::optional<PassMarker> pass_marker(const std::optional<Marker>& marker) const {
    if (!marker) return std::nullopt;
    PassMarker pass;
    pass.index = static_cast<int>(marker_number(*marker, "pass"));
    pass.from = {marker_number(*marker, "x"), marker_number(*marker, "y"), marker_number(*marker, "z")};
    const Eigen::Vector3d to(marker_number(*marker, "to_x"), marker_number(*marker, "to_y"), pass.from.z());
    const double length = (to - pass.from).norm();
    if (length > 0) pass.unit = (to - pass.from) / length;
    pass.spacing_mm = marker_number(*marker, "spacing");
    pass.motion = {length, marker_number(*marker, "speed"), marker_number(*marker, "accel")};
    return pass;
  }

  printer::StreamResult flush(bool synchronize) {
    stream_options_.synchronize = synchronize;
    printer::StreamResult result = client_.stream(batch_, stream_options_);
    batch_.clear();
    report_temperatures();
    return result;
  }

  void report_temperatures() {
    if (!job_.hooks.temperatures || client_.statistics().temperature_reports == temperature_reports_) return;
    temperature_reports_ = client_.statistics().temperature_reports;
    job_.hooks.temperatures(client_.temperatures());
  }

  // Where the head is parked above the print (at a scan step or the end of a pass): the one place to pause or stop.
  void park_point() {
    const bool position_error = job_.alert_pending;
    const bool defect = settings_.on_defect != OnDefect::kContinue && (job_.worker->defect_found() || position_error);
    job_.alert_pending = false;  // acted on (continue: reported only)
    if (control_.stop || !(control_.pause || defect)) return;
    const std::string what = position_error ? "a position error" : "a defect";
    if (settings_.on_defect == OnDefect::kStop && defect && !control_.pause) {
      control_.stop = true;
      job_.message = "stopped on " + what;
      return;
    }
    control_.paused = true;
    job_.set_state(JobState::kPaused,
                   control_.pause ? "paused on request" : "paused on " + what + "; resume to continue");
    while (!control_.stop && !control_.resume) {
      client_.poll(std::chrono::milliseconds(100));  // keeps reading temperatures and keepalives
      report_temperatures();
    }
    control_.pause = false;
    control_.resume = false;
    control_.paused = false;
    job_.worker->take_defect_found();  // what paused the print has been seen
    if (!control_.stop) {
      job_.set_state(JobState::kPrinting, "resumed");
      job_.message.clear();  // "resumed" describes the moment, not how the job ends
    }
  }

  // A stopped or failed print is left safe: nozzle off the part, heaters off.
  void leave_safe() {
    if (printer_usable_ && client_.failure().empty()) {
      try {
        client_.stream(safe_stop_commands(settings_.machine.max_z_mm));
      } catch (const Error& error) {
        spdlog::error("could not leave the printer safe: {}", error.what());
      }
    } else if (printer_usable_) {
      spdlog::error("the printer link failed; check the printer (heaters may still be on)");
    }
  }

  PrintJob::Impl& job_;
  const PrintJobSettings& settings_;
  printer::SerialPort& port_;
  printer::Camera& camera_;
  JobControl& control_;
  Clock::time_point started_ = Clock::now();
  printer::MarlinClient client_;
  printer::StreamCallbacks stream_options_;
  std::uint64_t temperature_reports_ = 0;
  bool printer_usable_ = false;
  int layers_printed_ = 0;
  std::vector<std::string> batch_;
  BlockTally block_;
  Eigen::Vector3d offset_{0, 0, 0};     // the running block's G92 offsets (marker_offset)
  std::optional<Marker> pending_pass_;  // the sweep marker of the pass under way
  bool streaming_ = false;              // the camera streams (between a pass's start and its end)
  SweepTimer timer_{settings_.injection.plan.sweep, settings_.printer_time_scale};
  int sweeps_rerun_ = 0;
  std::string first_rerun_why_;
  std::optional<std::string> rerun_note_;  // for the stepped block that replaces a failed sweep
};

}  // namespace

PrintJobResult PrintJob::run(printer::SerialPort& port, printer::Camera& camera, JobControl& control) {
  impl_->start(camera);
  StreamRun run(*impl_, port, camera, control);
  return run.run();
}

}  // namespace layerscan::daemon
