// PrintJob's settings, its preparation (injection, checks, model placement), and what its two runs share: the
// start (job folder, worker), states, captures and the end (report, result). The runs themselves are in
// print_job_run.cc (the job streams) and print_job_host.cc (a host streams); print_job_impl.h lists the rest.
#include "layerscan/daemon/print_job.h"

#include <spdlog/spdlog.h>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/printer/marlin_line.h"
#include "print_job_impl.h"

namespace layerscan::daemon {
namespace {

std::vector<std::string> split_lines(const std::string& text) {
  std::vector<std::string> lines;
  for (std::size_t start = 0; start < text.size();) {
    std::size_t end = text.find('\n', start);
    if (end == std::string::npos) end = text.size();
    std::size_t stop = end;
    if (stop > start && text[stop - 1] == '\r') --stop;
    lines.emplace_back(text, start, stop - start);
    start = end + 1;
  }
  return lines;
}

// Every line must fit Marlin's buffer: refuse the file now rather than stop the print half-way.
void check_line_lengths(const std::vector<std::string>& lines, const std::filesystem::path& file) {
  for (const std::string& line : lines) {
    const std::string command = printer::strip_gcode_comment(line);
    if (command.empty() || command.front() == '@') continue;
    if (printer::frame_marlin_line(9999999, command).size() + 1 > printer::kMarlinMaxCommandBytes) {
      throw GcodeError(file.string() + ": a line is too long for Marlin's " +
                       std::to_string(printer::kMarlinMaxCommandBytes) + "-byte buffer: " + command);
    }
  }
}

}  // namespace

std::string position_problem(const std::optional<Eigen::Vector3d>& reported, const Eigen::Vector3d& planned,
                             double tolerance_mm) {
  if (reported && (*reported - planned).cwiseAbs().maxCoeff() <= tolerance_mm) return "";
  return "the head was not at the planned snapshot position (M114 " +
         (reported ? gcode::format_fixed(reported->x(), 2) + ", " + gcode::format_fixed(reported->y(), 2) + ", " +
                         gcode::format_fixed(reported->z(), 2)
                   : std::string("unreadable")) +
         ", planned " + gcode::format_fixed(planned.x(), 2) + ", " + gcode::format_fixed(planned.y(), 2) + ", " +
         gcode::format_fixed(planned.z(), 2) + ")";
}

PrintJobSettings PrintJobSettings::from_config(const ConfigNode& root) {
  PrintJobSettings settings;
  settings.machine = gcode::MachineProfile::from_config(root["machine"]);
  settings.injection.plan = gcode::ScanPlanOptions::from_config(root["scan_plan"]);
  settings.scanner = inspect::scanner_profile_from_config(root);
  settings.defects = defect_options_from_config(root["defects"]);
  settings.cell_mm = root["inspection"].number_in_or("cell_mm", 0.02, 5.0, settings.cell_mm);
  settings.model_options.max_triangles = static_cast<std::size_t>(root["inspection"].integer_in_or(
      "max_model_triangles", 1, 100000000, static_cast<long long>(settings.model_options.max_triangles)));
  settings.profile_name = root.file();
  return settings;
}

void PrintJobSettings::use_calibration(const std::filesystem::path& file) {
  inspect::Calibration loaded = inspect::load_calibration(file);
  if (!loaded.laser_plane && !loaded.reverse_geometry) {
    throw ConfigError(file.string() +
                      ": neither laser_plane nor reverse_geometry: this calibration has no triangulation to use "
                      "(make one with `layerscan calibrate z-steps` or `calibrate phantom`)");
  }
  if (!loaded.laser_plane && loaded.reverse_geometry) scanner.geometry = *loaded.reverse_geometry;
  if (loaded.camera_above_nozzle_mm) injection.plan.camera_above_nozzle_mm = *loaded.camera_above_nozzle_mm;
  calibration = std::move(loaded);
  calibration_file = file;
}

void PrintJob::Impl::prepare() {
  const std::string text = read_file(settings.gcode_file);
  if (!settings.reference_file.empty()) settings.injection.plan.reference_scan = false;
  try {
    injected = gcode::inject_scans(text, settings.machine, settings.injection);
  } catch (const GcodeError& error) {
    throw GcodeError(settings.gcode_file.string() + ": " + error.what());
  }
  gcode::AnalysisOptions analysis_options = settings.injection.analysis;
  analysis_options.keep_segments = true;
  analysis = gcode::analyze_print(text, settings.machine, analysis_options);
  if (analysis.layers.size() != injected.analysis.layers.size()) {
    throw GcodeError(settings.gcode_file.string() + ": layer detection is not repeatable (internal error)");
  }
  lines = split_lines(injected.output);
  host_blocks = host_blocks_for(injected.scans);
  check_line_lengths(lines, settings.gcode_file);
  estimate = gcode::estimate_print_time(injected.output, settings.machine, settings.injection.plan.snapshot_time_s);
  scanner = inspect::InSituScanner::from_profile(settings.scanner);
  if (settings.calibration) {
    scanner.apply(*settings.calibration);
    spdlog::info("triangulation from calibration {}", settings.calibration_file.string());
  }
  if (const auto problem = scanner.check(); !problem.empty()) throw ConfigError(problem);
  if (!settings.model_file.empty()) {
    model = inspect::Model::load_stl(settings.model_file, settings.model_options);
    placed = place_model(*model, analysis, settings);
  } else {
    placed.source = "no model: layers are judged against the G-code's own toolpaths";
  }
  if (!settings.reference_file.empty()) {
    stored_bed = inspect::BedReference::from_json(
        nlohmann::json::parse(read_file(settings.reference_file), nullptr, false), settings.reference_file.string());
  }
}

PrintJob::PrintJob(PrintJobSettings settings, PrintJobHooks hooks) : impl_(std::make_unique<Impl>()) {
  impl_->settings = std::move(settings);
  impl_->hooks = std::move(hooks);
  impl_->prepare();
}

PrintJob::~PrintJob() = default;  // a worker left by an exception finishes its queue first

const std::string& PrintJob::placement_source() const { return impl_->placed.source; }
Eigen::Vector3d PrintJob::placement() const { return impl_->placed.placement; }
const gcode::InjectionResult& PrintJob::injection() const { return impl_->injected; }
const std::vector<HostScanBlock>& PrintJob::host_blocks() const { return impl_->host_blocks; }

void PrintJob::Impl::start(printer::Camera& camera) {
  worker.reset();  // a previous run's
  JobRecorder::Start start;
  start.model_summary = model ? model->report().brief() : "none (judged against the toolpaths)";
  start.placement = placed.placement;
  start.placement_source = placed.source;
  start.camera = settings.camera_name.empty() ? camera.describe() : settings.camera_name;
  start.layer_count = static_cast<int>(injected.analysis.layers.size());
  recorder.emplace(settings, start);
  state = JobState::kStarting;
  message.clear();
  position_watch = PositionWatch(settings.position_tolerance_mm);
  alerts.clear();
  alert_pending = false;
  // With a stored bed reference there is no reference scan: the worker starts with it.
  InspectionWorker::Inputs inputs{settings, analysis, model ? &*model : nullptr, scanner, hooks.layer_done};
  worker.emplace(std::move(inputs), *recorder, stored_bed);
}

void PrintJob::Impl::set_state(JobState new_state, std::string new_message) {
  state = new_state;
  message = std::move(new_message);
  if (hooks.state_changed) hooks.state_changed(state, message);
}

void PrintJob::Impl::raise_alert(const std::string& alert) {
  spdlog::error("{}", alert);
  alerts.push_back(alert);
  alert_pending = true;
  if (hooks.alert) hooks.alert(alert);
}

void PrintJob::Impl::reached_layer(const ScanLayer& layer) const {
  if (!layer.is_reference() && hooks.progress)
    hooks.progress(static_cast<std::size_t>(layer.index()), injected.analysis.layers.size());
}

FrameItem PrintJob::Impl::frame_at(const ScanLayer& layer, int step, cv::Mat image,
                                   const Eigen::Vector3d& head_mm) const {
  const gcode::ScanPlanOptions& plan = settings.injection.plan;
  FrameItem frame;
  frame.layer = layer;
  frame.step = step;
  frame.image = std::move(image);
  frame.pose.camera_x_mm = head_mm.x() + plan.camera_offset_mm[0];
  frame.pose.camera_y_mm = head_mm.y() + plan.camera_offset_mm[1];
  frame.pose.camera_height_mm = head_mm.z() + plan.camera_above_nozzle_mm;
  return frame;
}

double PrintJob::Impl::estimated_scan_s(const ScanLayer& layer) const {
  for (std::size_t k = 0; k < injected.scans.size() && k < estimate.scan_block_s.size(); ++k) {
    if (injected.scans[k].layer == layer) return estimate.scan_block_s[k];
  }
  return 0.0;
}

std::string PrintJob::Impl::capture(printer::Camera& camera, const ScanLayer& layer, int step,
                                    const Eigen::Vector3d& head_mm) {
  try {
    printer::Snapshot snapshot = camera.capture();
    worker->push(frame_at(layer, step, std::move(snapshot.image), head_mm));
    return "";
  } catch (const CameraError& error) {
    spdlog::warn("{}: {}", layer.label(), error.what());
    return std::string("camera failed: ") + error.what();
  }
}

PrintJobResult PrintJob::Impl::conclude(double print_seconds, int layers_printed, int rerun,
                                        const std::string& rerun_why) {
  worker->finish();
  if (!worker->failure().empty() && message.empty()) message = "inspection: " + worker->failure();
  if (!worker->setup_error().empty() && message.empty()) message = "setup: " + worker->setup_error();
  if (rerun > 0 && message.empty()) {
    message =
        std::to_string(rerun) + " sweep" + (rerun == 1 ? " was" : "s were") + " re-run stepped (" + rerun_why + ")";
  }
  inspect::JobSummary summary;
  summary.message = message;
  summary.print_time_s = print_seconds;
  summary.scan_overhead_s = worker->scan_seconds();
  summary.layers_printed = layers_printed;
  summary.alerts = alerts;
  recorder->finish(state, summary);
  set_state(state, message);

  PrintJobResult result;
  result.state = state;
  result.summary = summary;
  result.summary.state = std::string(to_string(state));
  result.folder = recorder->folder();
  result.layers_scanned = recorder->layers_scanned();
  result.layers_unscanned = recorder->layers_unscanned();
  result.unscanned = recorder->unscanned();
  result.defects = recorder->defect_count();
  result.defect_lines = recorder->defect_lines();
  if (worker->inspector()) result.defect_tracks = worker->inspector()->tracker().tracks();
  result.estimated_print_s = estimate.print_s;
  result.estimated_scan_s = estimate.scan_s;
  result.sweeps_rerun_stepped = rerun;
  return result;
}

}  // namespace layerscan::daemon
