// The proxy engine (proxy.h): what `layerscan proxy` runs between a host's pty and the printer.
#include "layerscan/daemon/proxy.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cctype>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <deque>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <string>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/gcode/scan_plan.h"
#include "layerscan/gcode/stream_layers.h"
#include "layerscan/inspect/job_report.h"
#include "layerscan/printer/host_link.h"
#include "layerscan/printer/marlin_client.h"

namespace layerscan::daemon {
namespace {

using Clock = std::chrono::steady_clock;

using gcode::command_word;

// M104 S0 / M109 S0: the hotend turned off (the slicers' end code).
bool turns_hotend_off(const std::string& command) {
  const std::string word = command_word(command);
  if (word != "M104" && word != "M109") return false;
  gcode::Line line;
  gcode::parse_line(command, line);
  const std::optional<double> target = line.number_of('S');
  return target && *target == 0.0;
}

std::string zero_padded(int value, int width) {
  std::string text = std::to_string(value);
  if (static_cast<int>(text.size()) < width) text.insert(0, static_cast<std::size_t>(width) - text.size(), '0');
  return text;
}

}  // namespace

class Proxy::Impl {
 public:
  Impl(const ProxyOptions& options, const ConfigNode& profile, printer::SerialPort& printer_port,
       printer::Camera& camera, printer::SerialPort& host_port, const std::atomic<bool>& stop)
      : options_(options),
        machine_(gcode::MachineProfile::from_config(profile["machine"])),
        plan_(gcode::ScanPlanOptions::from_config(profile["scan_plan"])),
        camera_(camera),
        host_(host_port),
        client_(printer_port, client_options(options)),
        detector_(machine_),
        stop_(stop),
        out_(options.out) {
    apply_scan_schedule(options.scan, plan_.schedule);
    if (plan_.method == gcode::ScanMethod::kSweep) {
      // The proxy takes a snapshot per step as the stream passes; it does not stream the camera.
      spdlog::warn("proxy: scan_plan.method sweep is not supported between a host and its printer; scanning stepped");
      plan_.method = gcode::ScanMethod::kStepped;
    }
    if (plan_.schedule.overhead_budget > 0) {
      throw ConfigError(
          "scan_plan.schedule.overhead_budget (--scan budget): the proxy sees the print as it streams "
          "and cannot cost its layers in advance; use --scan every, N or Hmm");
    }
    plan_.reference_scan = false;  // the print's extent is unknown before it is printed
    if (const auto problem = plan_.check(); !problem.empty()) throw ConfigError("scan_plan: " + problem);
    std::filesystem::create_directories(out_ / "layers");
    injected_.open(out_ / "injected.gcode", std::ios::trunc);
    if (!injected_) throw FileError(out_.string() + "/injected.gcode: cannot write");
  }

  void connect() { client_.connect(); }

  // Serves the host until a stop is requested. Throws SerialError when the printer link fails.
  void run() {
    while (!stop_) {
      client_.poll(std::chrono::milliseconds(pending_.empty() ? 0 : 2));
      host_.poll(std::chrono::milliseconds(pending_.empty() ? 20 : 2));
      acknowledge_accepted();
      pass_host_actions();
      keep_host_waiting();
      while (host_.has_command() && pending_.size() < kMaxAhead && !stop_) handle(host_.take_command());
    }
  }

  void write_records() const {
    // In the order the printer runs them: by line number (a probe is numbered ahead of lines queued before it).
    std::vector<const printer::CommandRecord*> records;
    for (const printer::CommandRecord& record : client_.log()) records.push_back(&record);
    std::stable_sort(records.begin(), records.end(), [](const auto* a, const auto* b) {
      return a->line_number.value_or(std::numeric_limits<long long>::max()) <
             b->line_number.value_or(std::numeric_limits<long long>::max());
    });
    std::string text;
    for (const printer::CommandRecord* pointer : records) {
      const printer::CommandRecord& record = *pointer;
      nlohmann::json entry;
      entry["command"] = record.command;
      entry["source"] = host_ids_.count(record.id) > 0                  ? "host"
                        : record.origin == printer::CommandOrigin::kJob ? "scan"
                                                                        : "layerscan";
      entry["acknowledged"] = record.state == printer::CommandRecord::State::kAcknowledged;
      text += entry.dump();
      text += '\n';
    }
    write_file_atomically(out_ / "forwarded.jsonl", text);
  }

  std::string summary() const {
    const auto& host = host_.statistics();
    const auto& link = client_.statistics();
    std::string text =
        std::to_string(host_ids_.size()) + " host lines forwarded, " + std::to_string(scans_) + " layers scanned (" +
        std::to_string(snapshots_) + " snapshots, " + std::to_string(snapshot_failures_) + " failed), " +
        std::to_string(skipped_) + " skipped; host link: " + std::to_string(host.resends_requested) +
        " resends requested; printer link: " + std::to_string(link.resends_honoured) + " resends honoured, " +
        std::to_string(link.garbage_lines) + " garbled replies, " + std::to_string(link.unexpected_oks) +
        " stray oks, " + std::to_string(link.busy_lines) + " busy lines";
    return text;
  }

 private:
  static constexpr std::size_t kMaxAhead = 4;  // host lines in the printer-side queue before the host must wait

  struct Pending {
    std::uint64_t id = 0;  // 0: answered without the printer (M110, @layerscan)
    bool temperatures = false;
    std::string report;  // sent before the ok (M114)
    Clock::time_point since = Clock::now();
  };

  static printer::MarlinClient::Options client_options(const ProxyOptions& proxy) {
    printer::MarlinClient::Options options;
    options.long_command_timeout = std::chrono::milliseconds(600000);
    if (proxy.fast_link) {
      // Simulated time runs fast: a lost ok is noticed after 0.3 s of real time, not after ten.
      options.reply_timeout = std::chrono::milliseconds(300);
      options.probe_timeout = std::chrono::milliseconds(500);
    }
    return options;
  }

  void acknowledge_accepted() {
    while (!pending_.empty()) {
      const Pending& front = pending_.front();
      if (front.id != 0) {
        const auto state = client_.log()[front.id - 1].state;
        if (state == printer::CommandRecord::State::kQueued || state == printer::CommandRecord::State::kSent) return;
      }
      if (!front.report.empty()) host_.send(front.report);
      host_.acknowledge(front.temperatures ? printer::format_temperatures(client_.temperatures()) : std::string());
      pending_.pop_front();
      last_busy_ = Clock::now();
    }
  }

  void pass_host_actions() {
    const auto& actions = client_.host_actions();
    for (; actions_passed_ < actions.size(); ++actions_passed_) host_.send("//action:" + actions[actions_passed_]);
  }

  // HOST_KEEPALIVE, as Marlin does while a command takes long: hosts with a timeout keep waiting.
  void keep_host_waiting() {
    if (pending_.empty() && !scanning_) return;
    if (Clock::now() - last_busy_ < std::chrono::seconds(2)) return;
    host_.send("echo:busy: processing");
    last_busy_ = Clock::now();
  }

  void handle(const printer::HostCommand& command) {
    Pending pending;
    if (command.is_emergency) {
      client_.emergency_stop();
      host_.acknowledge();
      return;
    }
    if (command.is_m110 || command.command.front() == '@') {
      if (command.command.front() == '@') host_marker(command.command);
      pending_.push_back(pending);
      return;
    }
    // A stream has no end to wait for: the slicers' end code turning the hotend off is where the last layer is
    // known to be complete. The finished part is scanned before that line goes on.
    if (!host_has_blocks_ && !finished_part_scanned_ && turns_hotend_off(command.command)) {
      if (const std::optional<gcode::CompletedLayer> last = detector_.finish();
          last && last->index != last_scanned_index_) {
        finished_part_scanned_ = true;
        spdlog::info("the host turns the hotend off after layer {}: scanning the finished part", last->index);
        scan_if_due(*last, detector_.state(), true);
      }
    }
    const gcode::StreamLayerDetector::Fed fed = detector_.feed(command.command);
    if (fed.change && !host_has_blocks_) scan_if_due(fed.change->completed, detector_.state_before_last_line(), false);
    try {
      pending.id = client_.enqueue(command.command, printer::CommandOrigin::kJob);
    } catch (const GcodeError& error) {
      // Longer than the printer can take with our line numbers: refused here rather than half-executed there.
      spdlog::error("host line {} not forwarded: {}", command.line_number.value_or(0), error.what());
      host_.send(std::string("echo:layerscan: not forwarded: ") + error.what());
    }
    if (pending.id != 0) host_ids_.insert(pending.id);
    const std::string word = command_word(command.command);
    pending.temperatures = word == "M105";
    if (word == "M114") {
      const gcode::MachineState& state = detector_.state();
      char report[160];
      std::snprintf(report, sizeof report, "X:%.2f Y:%.2f Z:%.2f E:%.2f", state.position[gcode::kX],
                    state.position[gcode::kY], state.position[gcode::kZ], state.position[gcode::kE]);
      pending.report = report;
    }
    pending_.push_back(pending);
  }

  // A host that forwards @layerscan markers (a file injected beforehand): its blocks are used, none are added.
  void host_marker(const std::string& text) {
    gcode::Line line;
    gcode::parse_line(text, line);
    if (line.kind != gcode::LineKind::kHostCommand || line.name != gcode::kMarkerCommand) return;
    if (line.arguments.rfind("begin", 0) == 0) {
      host_has_blocks_ = true;
      const std::string_view layer = gcode::marker_field(line, "layer").value_or("");
      block_layer_ = ScanLayer::parse(layer);
      if (!block_layer_) spdlog::warn("@layerscan begin marker with layer={}: not a scan layer", layer);
      int axis = 0;
      for (const char* key : {"offset_x", "offset_y", "offset_z"}) {
        const auto value = gcode::marker_field(line, key);
        block_offset_[axis++] = value ? std::stod(std::string(*value)) : 0.0;
      }
    } else if (line.arguments.rfind("snapshot", 0) == 0) {
      client_.wait_until_idle();
      if (block_layer_) snapshot(line, *block_layer_);
    } else if (line.arguments.rfind("end", 0) == 0) {
      ++scans_;
      write_manifest();
    }
  }

  // `state`: the machine where the block goes in; `is_last`: the print's last layer (the schedule's include_last).
  void scan_if_due(const gcode::CompletedLayer& layer, const gcode::MachineState& state, bool is_last) {
    const int layer_count = is_last ? layer.index + 1 : std::numeric_limits<int>::max();
    if (!plan_.schedule.selects(layer.index, layer_count, layer.z_mm, last_scanned_z_)) return;
    if (plan_.schedule.skip_unchanged && layer.segment_count == 0 && !is_last) return;
    if (!state.all_homed() || !state.xyz_known() || !state.position_known[gcode::kE]) {
      spdlog::warn("layer {}: the head position is not known here (no G28 yet?); not scanned", layer.index);
      ++skipped_;
      return;
    }
    gcode::ScanRequest request;
    request.layer = ScanLayer::layer(layer.index);
    request.layer_z_mm = layer.z_mm;
    request.region = layer.bbox_so_far;
    request.top_z_mm = layer.top_z_so_far_mm;
    request.scan_number = scans_planned_;
    const gcode::ScanBlock block =
        gcode::plan_scan_block(state, request, machine_, plan_, detector_.uses_firmware_retraction());
    if (!block.valid) {
      spdlog::warn("layer {}: {}; not scanned", layer.index, block.problem);
      ++skipped_;
      return;
    }
    last_scanned_z_ = layer.z_mm;
    last_scanned_index_ = layer.index;
    block_offset_ = block.coordinate_offset_mm;
    ++scans_planned_;
    for (const std::string& line : block.lines) injected_ << line << '\n';
    injected_.flush();
    spdlog::info("layer {} (z {:.2f}) done: scanning {} steps while the host waits", layer.index, layer.z_mm,
                 block.steps.size());
    scanning_ = true;
    printer::StreamCallbacks callbacks;
    callbacks.cancel = &stop_;
    callbacks.progress = [this](std::uint64_t, std::uint64_t) { keep_host_waiting(); };
    std::vector<std::string> batch;
    for (const std::string& text : block.lines) {
      gcode::Line line;
      gcode::parse_line(text, line);
      const bool marker = line.kind == gcode::LineKind::kHostCommand && line.name == gcode::kMarkerCommand;
      if (!marker || line.arguments.rfind("snapshot", 0) != 0) {
        batch.push_back(text);
        continue;
      }
      callbacks.synchronize = true;
      const printer::StreamResult synced = client_.stream(batch, callbacks);
      batch.clear();
      if (stop_) break;
      snapshot(line, ScanLayer::layer(layer.index), synced.final_position);
    }
    callbacks.synchronize = false;
    if (!stop_) client_.stream(batch, callbacks);
    scanning_ = false;
    ++scans_;
    write_manifest();
  }

  // One frame at a snapshot marker; `position` is the synchronised M114 (absent: synchronise here), logical: the
  // marker's positions are on the bed (M114 + the block's G92 offset).
  void snapshot(const gcode::Line& marker, const ScanLayer& layer,
                std::optional<printer::PositionReport> position = std::nullopt) {
    if (!position) position = client_.synchronize_motion();
    position->x_mm += block_offset_[0];
    position->y_mm += block_offset_[1];
    position->z_mm += block_offset_[2];
    const auto number = [&](std::string_view key) {
      const auto value = gcode::marker_field(marker, key);
      return value ? std::stod(std::string(*value)) : std::numeric_limits<double>::quiet_NaN();
    };
    const int step = static_cast<int>(number("step"));
    nlohmann::json entry;
    entry["layer"] = layer.json_index();
    entry["step"] = step;
    entry["z_mm"] = number("z");
    entry["planned_mm"] = {number("x"), number("y"), number("z")};
    entry["nozzle_mm"] = {position->x_mm, position->y_mm, position->z_mm};
    entry["camera_mm"] = {position->x_mm + plan_.camera_offset_mm[0], position->y_mm + plan_.camera_offset_mm[1],
                          position->z_mm + plan_.camera_above_nozzle_mm};
    const double tolerance = options_.position_tolerance_mm;
    if (!(std::abs(position->x_mm - number("x")) <= tolerance && std::abs(position->y_mm - number("y")) <= tolerance &&
          std::abs(position->z_mm - number("z")) <= tolerance)) {
      entry["problem"] = "the head was not at the planned snapshot position";
      ++snapshot_failures_;
    } else {
      try {
        const printer::Snapshot frame = camera_.capture();
        const std::filesystem::path folder = out_ / "layers" / inspect::layer_folder_name(layer);
        std::filesystem::create_directories(folder);
        std::string name = "step_";
        name += zero_padded(step, 3);
        name += ".png";
        const std::filesystem::path file = folder / name;
        write_image_file(file, frame.image);
        entry["image"] = std::filesystem::relative(file, out_).string();
        ++snapshots_;
      } catch (const Error& error) {
        // A bad frame never stops the print: it is recorded and the scan goes on.
        entry["problem"] = error.what();
        ++snapshot_failures_;
        spdlog::warn("{} step {}: {}", layer.label(), step, error.what());
      }
    }
    manifest_.push_back(std::move(entry));
  }

  void write_manifest() {
    nlohmann::json document;
    document["camera"] = camera_.describe();
    document["snapshots"] = manifest_;
    write_file_atomically(out_ / "scans.json", document.dump(1) + "\n");
  }

  const ProxyOptions options_;
  gcode::MachineProfile machine_;
  gcode::ScanPlanOptions plan_;
  printer::Camera& camera_;
  printer::HostLink host_;
  printer::MarlinClient client_;
  gcode::StreamLayerDetector detector_;
  const std::atomic<bool>& stop_;
  std::filesystem::path out_;
  std::ofstream injected_;
  std::deque<Pending> pending_;
  std::set<std::uint64_t> host_ids_;
  std::size_t actions_passed_ = 0;
  Clock::time_point last_busy_ = Clock::now();
  bool scanning_ = false;
  bool host_has_blocks_ = false;
  std::optional<ScanLayer> block_layer_;         // the host-forwarded block under way
  std::array<double, 3> block_offset_{0, 0, 0};  // the G92 offsets where the block under way runs
  double last_scanned_z_ = 0.0;
  std::optional<int> last_scanned_index_;
  int scans_planned_ = 0;  // layer scans injected so far (successive ones are staggered)
  bool finished_part_scanned_ = false;
  int scans_ = 0;
  int skipped_ = 0;
  int snapshots_ = 0;
  int snapshot_failures_ = 0;
  nlohmann::json manifest_ = nlohmann::json::array();
};

Proxy::Proxy(const ProxyOptions& options, const ConfigNode& profile, printer::SerialPort& printer_port,
             printer::Camera& camera, printer::SerialPort& host_port, const std::atomic<bool>& stop)
    : impl_(std::make_unique<Impl>(options, profile, printer_port, camera, host_port, stop)) {}
Proxy::~Proxy() = default;
void Proxy::connect() { impl_->connect(); }
void Proxy::run() { impl_->run(); }
void Proxy::write_records() const { impl_->write_records(); }
std::string Proxy::summary() const { return impl_->summary(); }

}  // namespace layerscan::daemon
