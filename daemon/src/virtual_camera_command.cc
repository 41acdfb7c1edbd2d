// `layerscan virtual-camera --moonraker unix:PATH`: the virtual scanner head riding on a real Klipper printer,
// for testing the Moonraker agent on a Klipper without a camera (integrations/klipper/tests). It serves
// snapshots like mjpg-streamer; each one asks Moonraker where the head is (motion_report.live_position, machine
// coordinates) and how far the virtual SD card has read the file (virtual_sdcard.file_path, file_position), lays
// the file's extrusions up to there into the deposition model and renders the laser line at that head position.
// It knows only what Klipper reports: a scan the daemon ran in the wrong place shows the wrong place.
#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <cstdio>
#include <mutex>
#include <thread>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/moonraker_agent.h"
#include "layerscan/daemon/stop_signals.h"
#include "layerscan/gcode/machine_state.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/moonraker_client.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/snapshot_server.h"
#include "layerscan/sim/virtual_scanner.h"

namespace layerscan::daemon {
namespace {

struct VirtualCameraArguments {
  std::string moonraker;
  std::string config;
  std::string defects;
  int snapshot_port = 0;
  std::string capture_log;
};

// The printed part as Klipper has printed it so far, and the head that looks at it.
class FollowingHead {
 public:
  FollowingHead(const std::string& moonraker, ConfigNode profile, std::string defects)
      : client_(moonraker, {}), profile_(std::move(profile)), defects_(std::move(defects)) {
    reset("");
  }

  const sim::VirtualScannerOptions& scanner_options() const { return scanner_->options(); }

  cv::Mat render(sim::CaptureLog* log) {
    std::lock_guard lock(mutex_);
    // Where the head physically is: motion_report.live_position (from the step history; toolhead.position is
    // where it was told to go, which runs ahead of the motion during a dwell). Klipper refreshes it every 250 ms
    // (klippy/extras/motion_report.py STATUS_REFRESH_TIME): a frame waits for a fresh one, like an exposure.
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
    const nlohmann::json status =
        client_
            .call("printer.objects.query", {{"objects",
                                             {{"motion_report", {"live_position", "live_velocity"}},
                                              {"virtual_sdcard", {"file_path", "file_position"}}}}})
            .at("status");
    const nlohmann::json& sd = status.at("virtual_sdcard");
    const std::string path =
        sd.value("file_path", nlohmann::json()).is_string() ? sd["file_path"].get<std::string>() : "";
    if (!path.empty()) {
      if (path != file_) reset(path);
      feed_until(sd.value("file_position", std::int64_t{0}));
    }
    const nlohmann::json& motion = status.at("motion_report");
    const nlohmann::json& position = motion.at("live_position");
    sim::AxesPosition head;
    head.x_mm = position[0].get<double>();
    head.y_mm = position[1].get<double>();
    head.z_mm = position[2].get<double>();
    const bool moving = motion.value("live_velocity", 0.0) > 1e-3;
    if (log) log->record(head, moving, static_cast<std::size_t>(fed_lines_));
    return scanner_->render_at(head);
  }

 private:
  // A new file on the bed: a fresh bed and a fresh interpreter (the user cleared the bed between prints).
  void reset(const std::string& path) {
    file_ = path;
    text_.clear();
    offsets_.clear();
    fed_lines_ = 0;
    machine_ = std::make_unique<gcode::Machine>(gcode::MachineProfile::from_config(profile_["machine"]));
    scanner_.reset();
    deposition_ = std::make_unique<sim::DepositionModel>(sim::DepositionOptions::from_config(profile_),
                                                         sim::parse_print_defects(defects_));
    scanner_ = std::make_unique<sim::VirtualScanner>(*deposition_, sim::VirtualScannerOptions::from_config(profile_));
    if (path.empty()) return;
    text_ = read_file(path);
    offsets_ = line_offsets(text_);
    spdlog::info("virtual camera: following {} ({} lines)", path, offsets_.size());
  }

  // Every line that starts before `position` has run (the line at it is running: a layer-change macro).
  void feed_until(std::int64_t position) {
    gcode::Line line;
    while (fed_lines_ < offsets_.size() && offsets_[fed_lines_] < position) {
      const std::size_t begin = static_cast<std::size_t>(offsets_[fed_lines_]);
      const std::size_t end =
          fed_lines_ + 1 < offsets_.size() ? static_cast<std::size_t>(offsets_[fed_lines_ + 1]) : text_.size();
      std::string_view text(text_.data() + begin, end - begin);
      while (!text.empty() && (text.back() == '\n' || text.back() == '\r')) text.remove_suffix(1);
      ++fed_lines_;
      gcode::parse_line(text, line);
      const gcode::Move& move = machine_->execute(line, fed_lines_);
      if (move.kind != gcode::Move::Kind::kLinear && move.kind != gcode::Move::Kind::kArc) continue;
      std::array<double, 4> from = move.from;
      gcode::for_each_move_point(move, 1.0, [&](const std::array<double, 4>& to) {
        sim::PlannedMove planned;
        planned.from = {from[0], from[1], from[2], from[3]};
        planned.to = {to[0], to[1], to[2], to[3]};
        planned.feedrate_mm_s = move.feedrate_mm_min / 60.0;
        deposition_->on_move(planned);
        from = to;
      });
    }
  }

  printer::MoonrakerClient client_;
  ConfigNode profile_;
  std::string defects_;
  std::mutex mutex_;
  std::string file_;
  std::string text_;
  std::vector<std::int64_t> offsets_;
  std::size_t fed_lines_ = 0;
  std::unique_ptr<gcode::Machine> machine_;
  std::unique_ptr<sim::DepositionModel> deposition_;
  std::unique_ptr<sim::VirtualScanner> scanner_;
};

void run_virtual_camera(const VirtualCameraArguments& arguments) {
  const ConfigNode profile = load_config(arguments.config);
  StopSignals stop;
  FollowingHead head(arguments.moonraker, profile, arguments.defects);
  std::unique_ptr<sim::CaptureLog> capture_log;
  if (!arguments.capture_log.empty()) capture_log = std::make_unique<sim::CaptureLog>(arguments.capture_log);
  printer::CameraOptions camera_options;
  camera_options.width_px = head.scanner_options().camera.width_px;
  camera_options.height_px = head.scanner_options().camera.height_px;
  const auto camera = printer::open_camera("virtual", camera_options, [&] { return head.render(capture_log.get()); });
  sim::SnapshotServer server(*camera, "127.0.0.1", arguments.snapshot_port);
  std::printf("%s\n", server.snapshot_url().c_str());
  std::fflush(stdout);
  spdlog::info("virtual camera: {} follows the toolhead of Moonraker {}", server.snapshot_url(), arguments.moonraker);
  while (!stop.requested()) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  spdlog::info("virtual camera stopped: {} frames served", server.served());
}

}  // namespace

void add_virtual_camera_command(CLI::App& app) {
  auto arguments = std::make_shared<VirtualCameraArguments>();
  CLI::App* command = app.add_subcommand(
      "virtual-camera",
      "Serve the virtual scanner head's frames for a real Klipper printer (tests of the Moonraker agent)");
  command->add_option("--moonraker", arguments->moonraker, "unix:PATH of Moonraker's socket")->required();
  command->add_option("--config", arguments->config, "Profile (machine, camera, scanner, virtual_printer)")
      ->required()
      ->check(CLI::ExistingFile);
  command->add_option("--defects", arguments->defects, "Print defects, as virtual-printer --defects");
  command->add_option("--snapshot-port", arguments->snapshot_port, "Port (0: a free one; the URL is printed)")
      ->check(CLI::Range(0, 65535));
  command->add_option("--capture-log", arguments->capture_log,
                      "Append one JSON line per frame (the head position Klipper reported)");
  command->callback([arguments] { run_virtual_camera(*arguments); });
}

}  // namespace layerscan::daemon
