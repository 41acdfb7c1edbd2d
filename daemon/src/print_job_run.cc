// PrintJob::run: the job streams the injected file to the printer itself. Between scan blocks the lines go out
// in batches the firmware buffers (the head keeps moving); at each "@layerscan snapshot" marker the batch ends
// with M400 + M114, the head's reported position is checked against the marker's, a frame is taken, and the head
// is where a pause or a stop takes effect (parked above the print).
#include <spdlog/spdlog.h>

#include <string_view>

#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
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
    return job_.conclude(seconds_since(started_), layers_printed_);
  }

 private:
  // Connects, then streams every line, scan blocks included (throws Error when the printer fails).
  void stream_file() {
    job_.set_state(JobState::kConnecting, port_.name());
    client_.connect();
    printer_usable_ = true;
    job_.set_state(JobState::kPrinting, "");
    for (std::size_t i = 0; i < job_.lines.size() && !control_.stop; ++i) {
      const std::string& line = job_.lines[i];
      const std::optional<Marker> marker = parse_marker(line);
      if (!marker) {
        batch_.push_back(line);
      } else if (marker->verb == "begin") {
        begin_block(*marker);
      } else if (marker->verb == "snapshot") {
        snapshot(*marker);
      } else if (marker->verb == "end") {
        end_block();
      }
    }
    if (!control_.stop) flush(true);
    if (control_.stop) {
      job_.set_state(JobState::kStopping, job_.message.empty() ? "stop requested" : job_.message);
    }
  }

  void begin_block(const Marker& marker) {
    flush(false);  // the layer so far: buffered by the firmware, the head keeps moving
    const ScanLayer layer = marker_layer(marker);
    block_ = BlockTally{};
    block_.layer = layer;
    block_.started = Clock::now();
    if (!layer.is_reference()) layers_printed_ = layer.index() + 1;
    job_.reached_layer(layer);
  }

  void snapshot(const Marker& marker) {
    const printer::StreamResult synced = flush(true);  // ends with M400 + M114
    if (control_.stop) return;
    ++block_.frames;
    const Eigen::Vector3d planned(marker_number(marker, "x"), marker_number(marker, "y"), marker_number(marker, "z"));
    const auto& reported = synced.final_position;
    const std::optional<Eigen::Vector3d> head =
        reported ? std::optional<Eigen::Vector3d>(Eigen::Vector3d(reported->x_mm, reported->y_mm, reported->z_mm))
                 : std::nullopt;
    std::string problem = position_problem(head, planned, settings_.position_tolerance_mm);
    LAYERSCAN_CHECK(block_.layer.has_value(), "a snapshot marker is inside a scan block");
    if (problem.empty())
      problem = job_.capture(camera_, *block_.layer, static_cast<int>(marker_number(marker, "step")), *head);
    block_.note(problem);
    park_point();
  }

  void end_block() {
    if (job_.hooks.scan_taken && block_.layer) job_.hooks.scan_taken(*block_.layer);
    flush(false);  // the return to the print
    job_.worker->push(block_.end());
    block_ = BlockTally{};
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

  // Where the head is parked above the print (at a scan step): the one place to pause or stop.
  void park_point() {
    const bool defect = settings_.on_defect != OnDefect::kContinue && job_.worker->defect_found();
    if (control_.stop || !(control_.pause || defect)) return;
    if (settings_.on_defect == OnDefect::kStop && defect && !control_.pause) {
      control_.stop = true;
      job_.message = "stopped on a defect";
      return;
    }
    control_.paused = true;
    job_.set_state(JobState::kPaused, control_.pause ? "paused on request" : "paused on a defect; resume to continue");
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
};

}  // namespace

PrintJobResult PrintJob::run(printer::SerialPort& port, printer::Camera& camera, JobControl& control) {
  impl_->start(camera);
  StreamRun run(*impl_, port, camera, control);
  return run.run();
}

}  // namespace layerscan::daemon
