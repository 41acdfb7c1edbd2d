#include "layerscan/sim/virtual_rig.h"

namespace layerscan::sim {

printer::MarlinClient::Options fast_faulty_link_options() {
  printer::MarlinClient::Options options;
  options.reply_timeout = std::chrono::milliseconds(100);
  options.probe_timeout = std::chrono::milliseconds(400);
  options.probe_attempts = 6;
  options.resend_ok_grace = std::chrono::milliseconds(5);
  options.long_command_timeout = std::chrono::milliseconds(2000);
  return options;
}

VirtualRig::VirtualRig(const ConfigNode& profile, const VirtualRigOptions& options) {
  const ConfigNode section = profile["virtual_printer"];
  speedup_ = options.speedup.value_or(section.number_in_or("speedup", 0.001, 1e7, 1.0));
  const DepositionOptions deposition = DepositionOptions::from_config(profile);
  deposition_ = std::make_unique<DepositionModel>(deposition, options.defects);
  fanout_.add(deposition_.get());
  if (options.clean_twin) {
    clean_ = std::make_unique<DepositionModel>(deposition);
    fanout_.add(clean_.get());
  }
  scanner_ = std::make_unique<VirtualScanner>(*deposition_, VirtualScannerOptions::from_config(profile));

  VirtualPrinterRunner::Options runner;
  runner.firmware = virtual_firmware_options_from_config(profile);
  if (options.first_move_delay_ms) {
    runner.firmware.first_move_delay_s = *options.first_move_delay_ms / 1000.0;
    runner.firmware.check();
  }
  if (!options.faults.empty()) runner.firmware.faults = parse_fault_spec(options.faults, runner.firmware.faults);
  if (options.seed) runner.firmware.faults.seed = *options.seed;
  runner.speedup = speedup_;
  runner.executed_log_path = options.executed_log;
  runner_ = std::make_unique<VirtualPrinterRunner>(runner, &fanout_);
  const long long baud = profile["serial"].integer_or("baud", 115200);
  port_ = printer::open_serial_port(runner_->slave_path(), static_cast<int>(baud));

  printer::CameraOptions camera;
  camera.width_px = scanner_->options().camera.width_px;
  camera.height_px = scanner_->options().camera.height_px;
  if (!options.capture_log.empty()) capture_log_ = std::make_unique<CaptureLog>(options.capture_log);
  virtual_camera_ = std::make_unique<VirtualStreamCamera>(
      *scanner_, *deposition_, *runner_, options.stream.value_or(VirtualStreamOptions::from_config(profile)),
      capture_log_.get());
  if (options.serve_snapshots) {
    server_ = std::make_unique<SnapshotServer>(*virtual_camera_);
    camera_ = printer::open_camera(server_->snapshot_url(), camera);
  }
}

VirtualRig::~VirtualRig() {
  // The runner's thread calls the observers: stop it before they go.
  if (runner_) runner_->stop();
}

std::string VirtualRig::describe() const {
  std::string text = "virtual printer on ";
  text += runner_->slave_path();
  text += " (speed-up ";
  text += std::to_string(static_cast<long long>(speedup_));
  text += "x)";
  return text;
}

}  // namespace layerscan::sim
