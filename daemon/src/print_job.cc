#include "layerscan/daemon/print_job.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <ctime>
#include <deque>
#include <limits>
#include <mutex>
#include <thread>
#include <variant>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/gcode/time_estimate.h"
#include "layerscan/inspect/in_situ.h"
#include "layerscan/inspect/model.h"
#include "layerscan/inspect/model_registration.h"
#include "layerscan/printer/marlin_line.h"

namespace layerscan::daemon {

std::optional<OnDefect> parse_on_defect(const std::string& text) {
  if (text == "continue") return OnDefect::Continue;
  if (text == "pause") return OnDefect::Pause;
  if (text == "stop") return OnDefect::Stop;
  return std::nullopt;
}

namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) { return std::chrono::duration<double>(Clock::now() - start).count(); }

// The pieces of an "@layerscan ..." line: the marker's verb and its key=value fields.
struct Marker {
  std::string verb;  // begin, snapshot, end
  gcode::Line line;
};

std::optional<Marker> parse_marker(const std::string& text) {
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

int marker_layer(const Marker& marker) {
  const auto value = gcode::marker_field(marker.line, "layer");
  if (!value) throw GcodeError("@layerscan " + marker.verb + " marker without layer=");
  return *value == "reference" ? -1 : std::stoi(std::string(*value));
}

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

// Splits the injected output's blocks into what a host sends: each step's moves, then the return to the print.
std::vector<HostScanBlock> host_blocks_from(const std::vector<std::string>& lines,
                                            const std::vector<gcode::PlannedScan>& scans) {
  std::vector<HostScanBlock> blocks;
  HostScanBlock* block = nullptr;
  std::vector<std::string> pending;
  for (const std::string& line : lines) {
    const std::optional<Marker> marker =
        line.find("@layerscan") != std::string::npos ? parse_marker(line) : std::nullopt;
    if (marker && marker->verb == "begin") {
      blocks.emplace_back();
      block = &blocks.back();
      block->layer = marker_layer(*marker);
      const auto planned = std::find_if(
          scans.begin(), scans.end(), [&](const gcode::PlannedScan& scan) { return scan.layer_index == block->layer; });
      if (planned != scans.end()) {
        block->before_line = planned->before_line;
        block->z_mm = planned->layer_z_mm;
      }
      pending.clear();
    } else if (marker && block && marker->verb == "snapshot") {
      HostScanBlock::Step step;
      step.commands = std::move(pending);
      pending.clear();
      step.step = static_cast<int>(marker_number(*marker, "step"));
      step.position_mm = {marker_number(*marker, "x"), marker_number(*marker, "y"), marker_number(*marker, "z")};
      block->steps.push_back(std::move(step));
    } else if (marker && block && marker->verb == "end") {
      block->finish = std::move(pending);
      pending.clear();
      block = nullptr;
    } else if (block) {
      std::string command = printer::strip_gcode_comment(line);
      if (!command.empty() && command.front() != '@') pending.push_back(std::move(command));
    }
  }
  return blocks;
}

// Why the head is not where a snapshot was planned ("" when it is).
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

// Work for the image-processing thread.
struct FrameItem {
  int layer = 0;
  int step = 0;
  cv::Mat image;
  inspect::ScanPose pose;
};
struct ScanEndItem {
  int layer = 0;
  double scan_seconds = 0.0;
  int frames = 0;
  int frames_failed = 0;
  std::string failure;  // the first camera or position problem of the block
};
using WorkItem = std::variant<FrameItem, ScanEndItem>;

}  // namespace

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

struct PrintJob::Impl {
  PrintJobSettings settings;
  PrintJobHooks hooks;
  gcode::InjectionResult injected;
  gcode::PrintAnalysis analysis;  // of the original file, with its extrusion segments
  std::vector<std::string> lines;
  std::optional<inspect::Model> model;
  Eigen::Vector3d placement{0, 0, 0};
  std::string placement_source;
  gcode::TimeEstimate estimate;
  inspect::InSituScanner scanner;

  // Worker state (only the worker thread touches it after start).
  std::mutex mutex;
  std::condition_variable ready;
  std::deque<WorkItem> queue;
  bool no_more_work = false;
  std::optional<inspect::JobReportWriter> writer;
  std::optional<inspect::BedReference> bed;
  std::vector<Eigen::Vector3d> reference_points;
  std::optional<inspect::SurfaceSampler> sampler;
  int sampler_layer = -2;
  int frames_processed_in_layer = 0;
  int frames_unreadable_in_layer = 0;
  std::optional<inspect::ToolpathRaster> raster;
  int raster_layers = 0;  // layers 0..raster_layers-1 are in the raster
  // The layer pipeline, made on the first scanned layer; it keeps the part's solid-surface baseline and the defect
  // tracks across layers.
  std::optional<inspect::LayerInspector> inspector;
  std::atomic<bool> defect_found{false};
  std::atomic<int> layers_scanned{0};
  std::atomic<int> layers_unscanned{0};
  std::vector<std::string> defect_lines;  // worker writes, read after join
  int defect_count = 0;
  double scan_seconds_total = 0.0;
  std::string worker_failure;

  std::vector<HostScanBlock> host_blocks;
  std::thread worker;  // runs work() from the start of a run until conclude()

  void prepare();
  void place_model();
  inspect::JobSummary summary;  // of the run under way (job thread)

  // The start of either run: the job folder's report, and the worker.
  void start(printer::Camera& camera);
  void open_report(const std::string& camera_description);
  void set_state(const std::string& state, const std::string& message) {
    summary.state = state;
    summary.message = message;
    if (hooks.state_changed) hooks.state_changed(state, message);
  }
  // Takes one frame at the head's reported position for (layer, step) and hands it to the worker; "" when it
  // did, else why not (the camera's error starts with "camera failed").
  std::string capture(printer::Camera& camera, int layer, int step, const Eigen::Vector3d& head_mm);
  // Waits for the worker, writes the job's report and makes the result.
  PrintJobResult conclude(double print_seconds, int layers_printed);
  void work();
  void process(FrameItem& item);
  void finish_scan(const ScanEndItem& item);
  inspect::GridGeometry grid_for_layer(int layer, int& rows, int& columns) const;
  inspect::LayerInspectorOptions inspector_options() const;
  void push(WorkItem item) {
    {
      std::lock_guard lock(mutex);
      queue.push_back(std::move(item));
    }
    ready.notify_one();
  }
};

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
  host_blocks = host_blocks_from(lines, injected.scans);
  // Every line must fit Marlin's buffer: refuse the file now rather than stop the print half-way.
  for (std::size_t i = 0; i < lines.size(); ++i) {
    const std::string command = printer::strip_gcode_comment(lines[i]);
    if (command.empty() || command.front() == '@') continue;
    if (printer::frame_marlin_line(9999999, command).size() + 1 > printer::kMarlinMaxCommandBytes) {
      throw GcodeError(settings.gcode_file.string() + ": a line is too long for Marlin's " +
                       std::to_string(printer::kMarlinMaxCommandBytes) + "-byte buffer: " + command);
    }
  }
  estimate = gcode::estimate_print_time(injected.output, settings.machine, settings.injection.plan.snapshot_time_s);
  scanner = inspect::InSituScanner::from_profile(settings.scanner);
  if (const auto problem = scanner.check(); !problem.empty()) throw ConfigError(problem);
  if (!settings.model_file.empty()) {
    model = inspect::Model::load_stl(settings.model_file, settings.model_options);
    place_model();
  } else {
    placement_source = "no model: layers are judged against the G-code's own toolpaths";
  }
  if (!settings.reference_file.empty()) {
    bed = inspect::BedReference::from_json(nlohmann::json::parse(read_file(settings.reference_file), nullptr, false),
                                           settings.reference_file.string());
  }
}

void PrintJob::Impl::place_model() {
  const gcode::BedBox& box = analysis.print_bbox;
  if (analysis.layers.empty()) throw GcodeError(settings.gcode_file.string() + ": no layers to print");
  if (settings.placement) {
    placement = *settings.placement;
    placement_source = "explicit";
  } else {
    // Register the model's footprint onto the first layers' extrusion (skirts and brims left out).
    std::vector<std::array<Eigen::Vector2d, 2>> segments;
    const std::size_t layers = std::min<std::size_t>(2, analysis.layers.size());
    for (std::size_t l = 0; l < layers; ++l) {
      const gcode::Layer& layer = analysis.layers[l];
      for (std::size_t i = layer.segment_begin; i < layer.segment_end && i < analysis.segments.size(); ++i) {
        const gcode::Segment& segment = analysis.segments[i];
        std::string feature = analysis.feature_names[segment.feature];
        std::transform(feature.begin(), feature.end(), feature.begin(),
                       [](unsigned char c) { return std::tolower(c); });
        if (feature.find("skirt") != std::string::npos || feature.find("brim") != std::string::npos) continue;
        segments.push_back(
            {Eigen::Vector2d(segment.from[0], segment.from[1]), Eigen::Vector2d(segment.to[0], segment.to[1])});
      }
    }
    inspect::ToolpathRegistrationOptions options;
    options.first_layer_height_mm = analysis.layers.front().height_mm > 0 ? analysis.layers.front().height_mm : 0.2;
    options.toolpath_top_mm = analysis.layers[layers - 1].z_mm;
    const inspect::ToolpathRegistration fit = inspect::register_model_to_toolpaths(*model, segments, options);
    if (!fit.valid || fit.model_mismatch) {
      throw DataError("model does not match the G-code: " + fit.brief() + " (" + settings.model_file.string() + " vs " +
                      settings.gcode_file.string() + "); give --placement X,Y[,ROT] if it is placed on purpose");
    }
    placement = Eigen::Vector3d(fit.centre_mm.x(), fit.centre_mm.y(), fit.rotation_deg);
    placement_source = "registered to the first layers' toolpaths (score " + gcode::format_fixed(fit.score, 2) + ")";
  }
  model->place(Eigen::Vector3d(placement.x(), placement.y(), 0.0), placement.z());
  // A model that does not match the G-code would flag every layer: refuse it with the numbers.
  const Eigen::Vector3d low = model->placed_min_mm();
  const Eigen::Vector3d high = model->placed_max_mm();
  const double height = high.z() - low.z();
  const double tolerance = std::max(1.0, 2.0 * analysis.layers.back().height_mm);
  std::string problem;
  if (std::abs(height - analysis.top_z_mm) > tolerance) {
    problem = "the model is " + gcode::format_fixed(height, 2) + " mm tall, the G-code prints " +
              gcode::format_fixed(analysis.top_z_mm, 2) + " mm";
  } else if (low.x() < box.min_x - 2.0 || low.y() < box.min_y - 2.0 || high.x() > box.max_x + 2.0 ||
             high.y() > box.max_y + 2.0) {
    problem = "the placed model (" + gcode::format_fixed(high.x() - low.x(), 1) + " x " +
              gcode::format_fixed(high.y() - low.y(), 1) + " mm) reaches beyond the printed area (" +
              gcode::format_fixed(box.max_x - box.min_x, 1) + " x " + gcode::format_fixed(box.max_y - box.min_y, 1) +
              " mm)";
  }
  if (!problem.empty()) {
    throw DataError("model does not match the G-code: " + problem + " (" + settings.model_file.string() + " vs " +
                    settings.gcode_file.string() + ")");
  }
}

inspect::GridGeometry PrintJob::Impl::grid_for_layer(int layer, int& rows, int& columns) const {
  const gcode::BedBox& box =
      layer < 0 ? analysis.print_bbox : analysis.layers[static_cast<std::size_t>(layer)].bbox_so_far;
  const double margin = settings.defects.outside_margin_mm + 2.0;
  inspect::GridLattice lattice{settings.cell_mm};
  return lattice.grid_for({box.min_x - margin, box.min_y - margin}, {box.max_x + margin, box.max_y + margin}, rows,
                          columns);
}

inspect::LayerInspectorOptions PrintJob::Impl::inspector_options() const {
  inspect::LayerInspectorOptions options;
  options.expected.scan_axis = settings.injection.plan.scan_axis;
  options.expected.edge_tolerance_mm = std::max(0.4, settings.injection.plan.step_mm * 0.4);
  options.defects = settings.defects;
  options.defects.scan_step_mm = settings.injection.plan.step_mm;
  options.defects.scan_axis = options.expected.scan_axis;
  // The part's solid surface against the model on the first layer that had one and no defect, its bottom layers
  // as a rule: a whole top that reads lower than that is under-extruded. Kept, not followed: an under-extrusion
  // grows a few hundredths of a mm a layer (DefectOptions::surface_baseline_mm).
  options.defects.surface_baseline_mm = std::numeric_limits<double>::quiet_NaN();
  options.bed_drift_limit_mm = settings.reference_drift_limit_mm;
  return options;
}

void PrintJob::Impl::work() {
  for (;;) {
    WorkItem item;
    {
      std::unique_lock lock(mutex);
      ready.wait(lock, [&] { return !queue.empty() || no_more_work; });
      if (queue.empty()) return;
      item = std::move(queue.front());
      queue.pop_front();
    }
    try {
      if (auto* frame = std::get_if<FrameItem>(&item)) {
        process(*frame);
      } else {
        finish_scan(std::get<ScanEndItem>(item));
      }
    } catch (const std::exception& error) {
      // A bad frame or layer never takes down the print: it is reported and skipped.
      spdlog::error("inspection: {}", error.what());
      if (worker_failure.empty()) worker_failure = error.what();
    }
  }
}

void PrintJob::Impl::process(FrameItem& item) {
  if (item.layer != sampler_layer) {
    sampler_layer = item.layer;
    frames_processed_in_layer = frames_unreadable_in_layer = 0;
    int rows = 0, columns = 0;
    const inspect::GridGeometry grid = grid_for_layer(item.layer, rows, columns);
    sampler.emplace(grid, rows, columns, settings.injection.plan.step_mm, settings.injection.plan.scan_axis);
  }
  inspect::FramePoints points;
  try {
    points = inspect::frame_points(item.image, item.pose, scanner);
  } catch (const DataError& error) {
    ++frames_unreadable_in_layer;
    spdlog::warn("layer {} step {}: {}", item.layer, item.step, error.what());
    return;
  }
  ++frames_processed_in_layer;
  if (item.layer < 0) {
    reference_points.insert(reference_points.end(), points.points_mm.begin(), points.points_mm.end());
  }
  sampler->add(points.points_mm);
}

void PrintJob::Impl::finish_scan(const ScanEndItem& item) {
  scan_seconds_total += item.scan_seconds;
  const bool have_frames = sampler && sampler_layer == item.layer && frames_processed_in_layer > 0;
  if (item.layer < 0) {
    if (!have_frames)
      throw DataError("reference scan: no frame could be processed" +
                      (item.failure.empty() ? std::string() : " (" + item.failure + ")"));
    bed = inspect::BedReference::fit(reference_points);
    write_file_atomically(writer->folder() / "reference.json", bed->to_json().dump(1) + "\n");
    spdlog::info("reference bed scan: {}", bed->brief());
    reference_points.clear();
    reference_points.shrink_to_fit();
    sampler.reset();
    return;
  }
  inspect::LayerResult result;
  result.index = item.layer;
  const gcode::Layer& layer = analysis.layers[static_cast<std::size_t>(item.layer)];
  result.z_mm = layer.top_z_so_far_mm;
  result.frames = item.frames;
  result.frames_failed = item.frames_failed + (have_frames ? frames_unreadable_in_layer : 0);
  result.scan_seconds = item.scan_seconds;
  if (!item.failure.empty()) result.notes.push_back(item.failure);
  if (!have_frames) {
    result.scanned = false;
    result.unscanned_reason = item.failure.empty() ? "no frame could be processed" : item.failure;
    ++layers_unscanned;
    writer->add_layer(result);
    if (hooks.layer_done) hooks.layer_done(result);
    return;
  }
  result.scanned = true;
  const inspect::MeasuredSurface measured{sampler->grid(), sampler->heights(bed ? &*bed : nullptr),
                                          sampler->sample_positions()};
  if (!bed) result.notes.push_back("no bed reference: heights are relative to the nominal bed plane");

  // What should be there: the model up to this layer, and where the G-code laid material.
  if (!raster) {
    int rows = 0, columns = 0;
    inspect::GridLattice fine{std::min(0.1, settings.cell_mm / 2.0)};
    const inspect::GridGeometry grid = grid_for_layer(-1, rows, columns);
    const Eigen::Vector2d high = grid.centre_of(rows - 1, columns - 1);
    const inspect::GridGeometry raster_grid = fine.grid_for(grid.origin_mm, high, rows, columns);
    raster.emplace(raster_grid, rows, columns);
  }
  for (; raster_layers <= item.layer; ++raster_layers) {
    const gcode::Layer& added = analysis.layers[static_cast<std::size_t>(raster_layers)];
    for (std::size_t i = added.segment_begin; i < added.segment_end && i < analysis.segments.size(); ++i) {
      const gcode::Segment& segment = analysis.segments[i];
      // The bead's flat top only: its rounded flanks are where the sheet reads a lower height.
      const double width = segment.width_mm > 0 ? segment.width_mm : 0.45;
      raster->add_segment({segment.from[0], segment.from[1]}, {segment.to[0], segment.to[1]}, segment.to[2],
                          std::max(0.1, width - 2.0 * settings.bead_flank_mm));
    }
  }
  if (!inspector) inspector.emplace(inspector_options());
  const inspect::ExpectedLayer expected = inspector->expected_surface(model ? &*model : nullptr, *raster, measured,
                                                                      result.z_mm, std::max(layer.height_mm, 0.05));
  const std::vector<bool> fresh = inspector->inspect(measured, expected, result);
  ++layers_scanned;
  for (std::size_t i = 0; i < result.comparison.defects.size(); ++i) {
    const inspect::Defect& defect = result.comparison.defects[i];
    ++defect_count;
    char line[256];
    std::snprintf(line, sizeof line, "layer %d (z %.2f): %s at (%.1f, %.1f) %.1f mm2 %+.2f mm", result.index,
                  result.z_mm, inspect::to_string(defect.type).c_str(), defect.centroid_mm.x(), defect.centroid_mm.y(),
                  defect.area_mm2, defect.max_deviation_mm);
    defect_lines.emplace_back(line);
    if (fresh[i]) {
      spdlog::warn("defect: {}", line);
    } else {
      spdlog::debug("defect still there: {}", line);
    }
  }
  if (!result.comparison.defects.empty()) defect_found = true;
  writer->add_layer(result);
  if (hooks.layer_done) hooks.layer_done(result);
  sampler.reset();
  sampler_layer = -2;
}

PrintJob::PrintJob(PrintJobSettings settings, PrintJobHooks hooks) : impl_(std::make_unique<Impl>()) {
  impl_->settings = std::move(settings);
  impl_->hooks = std::move(hooks);
  impl_->prepare();
}

PrintJob::~PrintJob() {
  if (impl_->worker.joinable()) {  // a run left by an exception
    {
      std::lock_guard lock(impl_->mutex);
      impl_->no_more_work = true;
    }
    impl_->ready.notify_one();
    impl_->worker.join();
  }
}

const std::string& PrintJob::placement_source() const { return impl_->placement_source; }
Eigen::Vector3d PrintJob::placement() const { return impl_->placement; }
const gcode::InjectionResult& PrintJob::injection() const { return impl_->injected; }
const std::vector<HostScanBlock>& PrintJob::host_blocks() const { return impl_->host_blocks; }

void PrintJob::Impl::open_report(const std::string& camera_description) {
  inspect::JobInfo info;
  info.job = settings.gcode_file.stem().string() + " " + local_time();
  info.gcode_file = settings.gcode_file.string();
  info.model_file = settings.model_file.string();
  info.model_summary = model ? model->report().brief() : "none (judged against the toolpaths)";
  info.model_placement_mm = Eigen::Vector3d(placement.x(), placement.y(), 0.0);
  info.model_rotation_deg = placement.z();
  info.placement_source = placement_source;
  info.profile = settings.profile_name;
  info.camera = camera_description;
  info.printer = settings.printer_name;
  info.started_at = local_time();
  info.layer_count = static_cast<int>(injected.analysis.layers.size());
  writer.emplace(settings.out_folder, info);
}

std::string PrintJob::Impl::capture(printer::Camera& camera, int layer, int step, const Eigen::Vector3d& head_mm) {
  const gcode::ScanPlanOptions& plan = settings.injection.plan;
  try {
    printer::Snapshot snapshot = camera.capture();
    FrameItem frame;
    frame.layer = layer;
    frame.step = step;
    frame.image = std::move(snapshot.image);
    frame.pose.camera_x_mm = head_mm.x() + plan.camera_offset_mm[0];
    frame.pose.camera_y_mm = head_mm.y() + plan.camera_offset_mm[1];
    frame.pose.camera_height_mm = head_mm.z() + plan.camera_above_nozzle_mm;
    push(std::move(frame));
    return "";
  } catch (const CameraError& error) {
    spdlog::warn("layer {}: {}", layer, error.what());
    return std::string("camera failed: ") + error.what();
  }
}

void PrintJob::Impl::start(printer::Camera& camera) {
  open_report(settings.camera_name.empty() ? camera.describe() : settings.camera_name);
  summary = {};
  worker = std::thread([this] { work(); });
}

PrintJobResult PrintJob::Impl::conclude(double print_seconds, int layers_printed) {
  {
    std::lock_guard lock(mutex);
    no_more_work = true;
  }
  ready.notify_one();
  if (worker.joinable()) worker.join();
  summary.print_time_s = print_seconds;
  summary.scan_overhead_s = scan_seconds_total;
  summary.layers_printed = layers_printed;
  if (!worker_failure.empty() && summary.message.empty()) summary.message = "inspection: " + worker_failure;
  writer->finish(summary);
  set_state(summary.state, summary.message);

  PrintJobResult result;
  result.summary = summary;
  result.folder = writer->folder();
  result.layers_scanned = layers_scanned;
  result.layers_unscanned = layers_unscanned;
  result.defects = defect_count;
  result.defect_lines = defect_lines;
  if (inspector) result.defect_tracks = inspector->tracker().tracks();
  result.estimated_print_s = estimate.print_s;
  result.estimated_scan_s = estimate.scan_s;
  return result;
}

PrintJobResult PrintJob::run(printer::SerialPort& port, printer::Camera& camera, JobControl& control) {
  Impl& job = *impl_;
  const PrintJobSettings& settings = job.settings;

  job.start(camera);
  inspect::JobSummary& summary = job.summary;
  const auto started = Clock::now();
  printer::MarlinClient client(port, settings.client);
  bool printer_usable = false;
  int layers_printed = 0;
  try {
    job.set_state("connecting", port.name());
    client.connect();
    printer_usable = true;
    job.set_state("printing", "");
    std::vector<std::string> batch;
    int block_layer = -2;
    int block_frames = 0;
    int block_failed = 0;
    std::string block_failure;
    Clock::time_point block_started;
    printer::StreamCallbacks stream_options;
    stream_options.cancel = &control.stop;
    std::uint64_t temperature_reports = 0;
    const auto report_temperatures = [&] {
      if (!job.hooks.temperatures || client.statistics().temperature_reports == temperature_reports) return;
      temperature_reports = client.statistics().temperature_reports;
      job.hooks.temperatures(client.temperatures());
    };
    // While a batch streams too: an M109/M190 wait reports the heaters once a second, without any ok.
    stream_options.temperatures = [&](const std::vector<printer::TemperatureReading>&) { report_temperatures(); };
    const auto flush = [&](bool synchronize) {
      stream_options.synchronize = synchronize;
      printer::StreamResult result = client.stream(batch, stream_options);
      batch.clear();
      report_temperatures();
      return result;
    };
    // Where the head is parked above the print (at a scan step): the one place to pause or stop.
    const auto park_point = [&] {
      if (!control.stop && (control.pause || (settings.on_defect != OnDefect::Continue && job.defect_found))) {
        if (settings.on_defect == OnDefect::Stop && job.defect_found && !control.pause) {
          control.stop = true;
          summary.message = "stopped on a defect";
          return;
        }
        control.paused = true;
        job.set_state("paused", control.pause ? "paused on request" : "paused on a defect; resume to continue");
        while (!control.stop && !control.resume) {
          client.poll(std::chrono::milliseconds(100));  // keeps reading temperatures and keepalives
          report_temperatures();
        }
        control.pause = false;
        control.resume = false;
        control.paused = false;
        job.defect_found = false;
        if (!control.stop) {
          job.set_state("printing", "resumed");
          summary.message.clear();  // "resumed" describes the moment, not how the job ends
        }
      }
    };
    for (std::size_t i = 0; i < job.lines.size() && !control.stop; ++i) {
      const std::string& line = job.lines[i];
      const std::optional<Marker> marker =
          line.find("@layerscan") != std::string::npos ? parse_marker(line) : std::nullopt;
      if (!marker) {
        batch.push_back(line);
        continue;
      }
      if (marker->verb == "begin") {
        flush(false);  // the layer so far: buffered by the firmware, the head keeps moving
        block_layer = marker_layer(*marker);
        block_frames = block_failed = 0;
        block_failure.clear();
        block_started = Clock::now();
        if (block_layer >= 0) {
          layers_printed = block_layer + 1;
          if (job.hooks.progress)
            job.hooks.progress(static_cast<std::size_t>(block_layer), job.injected.analysis.layers.size());
        }
      } else if (marker->verb == "snapshot") {
        const printer::StreamResult synced = flush(true);  // ends with M400 + M114
        if (control.stop) break;
        ++block_frames;
        const double x = marker_number(*marker, "x");
        const double y = marker_number(*marker, "y");
        const double z = marker_number(*marker, "z");
        const auto& reported = synced.final_position;
        const std::optional<Eigen::Vector3d> head =
            reported ? std::optional<Eigen::Vector3d>(Eigen::Vector3d(reported->x_mm, reported->y_mm, reported->z_mm))
                     : std::nullopt;
        std::string problem = position_problem(head, Eigen::Vector3d(x, y, z), settings.position_tolerance_mm);
        if (problem.empty())
          problem = job.capture(camera, block_layer, static_cast<int>(marker_number(*marker, "step")), *head);
        if (!problem.empty()) {
          ++block_failed;
          if (block_failure.empty()) block_failure = problem;
        }
        park_point();
      } else if (marker->verb == "end") {
        if (job.hooks.scan_taken) job.hooks.scan_taken(block_layer);
        flush(false);  // the return to the print
        ScanEndItem end;
        end.layer = block_layer;
        end.scan_seconds = seconds_since(block_started);
        end.frames = block_frames;
        end.frames_failed = block_failed;
        end.failure = block_failure;
        job.push(end);
        block_layer = -2;
      }
    }
    if (!control.stop) flush(true);
    if (control.stop) {
      job.set_state("stopping", summary.message.empty() ? "stop requested" : summary.message);
    }
  } catch (const Error& error) {
    summary.message = error.what();
    summary.state = "failed";
    spdlog::error("print stopped: {}", error.what());
  }

  // A stopped or failed print is left safe: nozzle off the part, heaters off.
  if (control.stop || summary.state == "failed") {
    if (printer_usable && client.failure().empty()) {
      try {
        client.stream(safe_stop_commands(settings.machine.max_z_mm));
      } catch (const Error& error) {
        spdlog::error("could not leave the printer safe: {}", error.what());
      }
    } else if (printer_usable) {
      spdlog::error("the printer link failed; check the printer (heaters may still be on)");
    }
  }
  if (summary.state != "failed") {
    if (control.stop) {
      summary.state = "stopped";
      if (summary.message.empty()) summary.message = "stopped on request";
    } else {
      summary.state = "finished";
    }
  }
  return job.conclude(seconds_since(started), layers_printed);
}

HostReply HostChannel::call(HostEvent event, std::chrono::milliseconds timeout) {
  auto reply = std::make_shared<std::promise<HostReply>>();
  std::future<HostReply> answer = reply->get_future();
  {
    std::lock_guard lock(mutex_);
    if (closed_) return HostReply{409, "the job has ended", "stop", ""};
    queue_.push_back({std::move(event), reply});
  }
  ready_.notify_one();
  if (answer.wait_for(timeout) != std::future_status::ready) {
    return HostReply{409, "the job did not answer within " + std::to_string(timeout.count() / 1000) + " s", "continue",
                     ""};
  }
  return answer.get();
}

std::optional<HostChannel::Pending> HostChannel::next(std::chrono::milliseconds timeout) {
  std::unique_lock lock(mutex_);
  ready_.wait_for(lock, timeout, [&] { return !queue_.empty() || closed_; });
  if (queue_.empty()) return std::nullopt;
  Pending pending = std::move(queue_.front());
  queue_.pop_front();
  return pending;
}

void HostChannel::close() {
  std::deque<Pending> refused;
  {
    std::lock_guard lock(mutex_);
    closed_ = true;
    refused.swap(queue_);
  }
  ready_.notify_all();
  for (Pending& pending : refused) pending.reply->set_value(HostReply{409, "the job has ended", "stop", ""});
}

bool HostChannel::closed() const {
  std::lock_guard lock(mutex_);
  return closed_;
}

PrintJobResult PrintJob::run_for_host(HostChannel& channel, printer::Camera& camera, JobControl& control) {
  Impl& job = *impl_;
  const PrintJobSettings& settings = job.settings;
  job.start(camera);
  inspect::JobSummary& summary = job.summary;
  const auto started = Clock::now();
  job.set_state("printing", "the host prints; layerscan scans between layers");

  // The block the host is running, and what went wrong in it so far.
  struct Block {
    int layer = -2;
    int frames = 0;
    int failed = 0;
    std::string failure;
    Clock::time_point started;
  } block;
  int layers_printed = 0;
  bool stop_told = false;  // the host was told to stop; it finishes the print on its side
  const auto find_block = [&](int layer) -> const HostScanBlock* {
    for (const HostScanBlock& candidate : job.host_blocks) {
      if (candidate.layer == layer) return &candidate;
    }
    return nullptr;
  };
  const auto begin_block = [&](int layer) {
    if (block.layer == layer) return;
    block = Block{};
    block.layer = layer;
    block.started = Clock::now();
    if (layer >= 0) {
      layers_printed = layer + 1;
      if (job.hooks.progress) job.hooks.progress(static_cast<std::size_t>(layer), job.injected.analysis.layers.size());
    }
    if (summary.state == "paused") job.set_state("printing", "resumed by the host");
  };

  bool finished = false;
  while (!finished) {
    std::optional<HostChannel::Pending> pending = channel.next(std::chrono::milliseconds(200));
    if (!pending) {
      if (channel.closed()) {
        summary.message =
            "ended before the host finished the print (the service stopped, or the host started another print)";
        control.stop = true;
        break;
      }
      if (control.stop && !stop_told && summary.state != "stopping")
        job.set_state("stopping", "cancel asked: the host stops at its next scan");
      continue;
    }
    const HostEvent& event = pending->event;
    HostReply reply;
    try {
      switch (event.kind) {
        case HostEvent::Kind::Begin:
          if (!find_block(event.layer)) {
            reply = {404, "no scan block is planned for layer " + std::to_string(event.layer), "continue", ""};
          } else {
            begin_block(event.layer);
          }
          break;
        case HostEvent::Kind::Capture: {
          const HostScanBlock* planned = find_block(event.layer);
          const auto step = planned ? std::find_if(planned->steps.begin(), planned->steps.end(),
                                                   [&](const HostScanBlock::Step& s) { return s.step == event.step; })
                                    : std::vector<HostScanBlock::Step>::const_iterator{};
          if (!planned || step == planned->steps.end()) {
            reply = {
                404,
                "no snapshot " + std::to_string(event.step) + " is planned for layer " + std::to_string(event.layer),
                "continue", ""};
            break;
          }
          begin_block(event.layer);
          ++block.frames;
          std::string problem = position_problem(event.position_mm, step->position_mm, settings.position_tolerance_mm);
          const bool position_wrong = !problem.empty();
          if (problem.empty()) problem = job.capture(camera, event.layer, event.step, event.position_mm);
          if (!problem.empty()) {
            ++block.failed;
            if (block.failure.empty()) block.failure = problem;
            reply = {position_wrong ? 409 : 503, problem, "continue", ""};
          }
          break;
        }
        case HostEvent::Kind::ScanDone: {
          if (!find_block(event.layer)) {
            reply = {404, "no scan block is planned for layer " + std::to_string(event.layer), "continue", ""};
            break;
          }
          begin_block(event.layer);
          if (job.hooks.scan_taken) job.hooks.scan_taken(event.layer);
          ScanEndItem end;
          end.layer = event.layer;
          end.scan_seconds = seconds_since(block.started);
          end.frames = block.frames;
          end.frames_failed = block.failed;
          end.failure = block.failure;
          job.push(end);
          block = Block{};
          // What the host should do now, from what is known (the worker may still be inspecting this layer).
          const bool defect = job.defect_found.exchange(false);
          const bool stop_for_defect = defect && settings.on_defect == OnDefect::Stop;
          const bool pause_for_defect = defect && settings.on_defect == OnDefect::Pause;
          if (control.stop || stop_for_defect) {
            reply.action = "stop";
            reply.message = control.stop ? "cancelled in layerscan" : "stopped on a defect";
            control.stop = true;
            stop_told = true;
            job.set_state("stopping", reply.message);
          } else if (control.pause.exchange(false) || pause_for_defect) {
            reply.action = "pause";
            reply.message = pause_for_defect ? "paused on a defect; resume in the host to continue"
                                             : "paused in layerscan; resume in the host to continue";
            job.set_state("paused", reply.message);
          }
          break;
        }
        case HostEvent::Kind::Finish:
          finished = true;
          if (event.state == "cancelled" || event.state == "stopped") {
            control.stop = true;
            summary.message = event.message.empty() ? "cancelled in the host" : event.message;
          } else if (event.state == "failed") {
            summary.state = "failed";
            summary.message = event.message.empty() ? "the host reported the print failed" : event.message;
          } else if (event.state != "finished") {
            reply = {400, "state " + event.state + ": expected finished, cancelled or failed", "continue", ""};
            finished = false;
          }
          break;
      }
    } catch (const std::exception& error) {
      reply = {500, error.what(), "continue", ""};
    }
    pending->reply->set_value(reply);
  }
  channel.close();
  if (summary.state != "failed") {
    if (control.stop) {
      summary.state = "stopped";
      if (summary.message.empty() || summary.message == "cancel asked: the host stops at its next scan") {
        summary.message = stop_told ? "stopped: the host was told to stop" : "stopped on request";
      }
    } else {
      summary.state = "finished";
      summary.message.clear();
    }
  }
  return job.conclude(seconds_since(started), layers_printed);
}

}  // namespace layerscan::daemon
