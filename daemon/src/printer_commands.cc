// `layerscan ports` lists serial ports, `layerscan send` streams a G-code file to a Marlin printer as it is,
// `layerscan virtual-printer` runs the simulated Marlin printer behind a pty until SIGINT/SIGTERM.
#include "layerscan/daemon/printer_commands.h"

#include <spdlog/spdlog.h>

#include <atomic>
#include <csignal>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <memory>
#include <thread>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/progress_bar.h"
#include "layerscan/daemon/stop_signals.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/printer/serial_port.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/snapshot_server.h"
#include "layerscan/sim/virtual_printer.h"
#include "layerscan/sim/virtual_scanner.h"

namespace layerscan::daemon {
namespace {

void run_ports() {
  const std::vector<printer::SerialPortInfo> ports = printer::list_serial_ports();
  if (ports.empty()) {
    std::printf("no serial ports found (a virtual printer's pty is not listed; pass its path to --port)\n");
    return;
  }
  for (const auto& port : ports) {
    std::printf("%-20s %-10s %s\n", port.device.c_str(), port.usb_ids.empty() ? "-" : port.usb_ids.c_str(),
                port.description.c_str());
  }
}

struct SendArguments {
  std::string file;
  std::string port;
  std::string config;
  int baud = 0;  // 0: the profile's serial.baud, else 115200
  int window = 1;
  double timeout_s = 10.0;
  std::string log;
  bool safe_stop = true;  // on a cancel: retract, lift, heaters off (--no-safe-stop: just stop sending)
};

std::vector<std::string> read_lines(const std::string& path) {
  std::ifstream input(path);
  if (!input) throw FileError(path + ": cannot read the G-code file");
  std::vector<std::string> lines;
  for (std::string line; std::getline(input, line);) lines.push_back(std::move(line));
  return lines;
}

// The baud rate: the command line's, else the profile's serial.baud, else Marlin's usual 115200.
int baud_rate(const std::string& config, int from_command_line) {
  if (from_command_line > 0) return from_command_line;
  if (config.empty()) return 115200;
  const ConfigNode serial = load_config(config)["serial"];
  const long long baud = serial.integer_or("baud", 115200);
  if (baud < 300 || baud > 4000000) serial.fail("baud", "must be a baud rate between 300 and 4000000");
  return static_cast<int>(baud);
}

void run_send(const SendArguments& arguments) {
  const int baud = baud_rate(arguments.config, arguments.baud);
  const std::vector<std::string> lines = read_lines(arguments.file);
  printer::MarlinClient::Options options;
  options.window = arguments.window;
  options.reply_timeout = std::chrono::milliseconds(static_cast<long long>(arguments.timeout_s * 1000.0));
  const std::unique_ptr<printer::SerialPort> port = printer::open_serial_port(arguments.port, baud);
  printer::MarlinClient client(*port, options);
  StopSignals stop;
  ProgressBar progress("send");
  printer::StreamCallbacks callbacks;
  callbacks.progress = [&](std::uint64_t done, std::uint64_t total) { progress.update(done, total); };
  callbacks.cancel = &stop.requested();
  auto write_log = [&] {
    if (!arguments.log.empty()) write_file_atomically(arguments.log, client.log_as_json_lines());
  };
  printer::StreamResult result;
  try {
    client.connect();
    result = client.stream(lines, callbacks);
  } catch (const Error&) {
    progress.finish();
    write_log();
    throw;
  }
  progress.finish();
  write_log();
  const auto& statistics = client.statistics();
  if (stop.requested()) {
    std::printf("cancelled after %llu commands (queued lines were not sent)\n",
                static_cast<unsigned long long>(result.commands_sent));
    if (arguments.safe_stop && client.failure().empty()) {
      const double max_z_mm = arguments.config.empty() ? gcode::MachineProfile{}.max_z_mm
                                                       : load_config(arguments.config)["machine"].number_in_or(
                                                             "max_z_mm", 1, 2000, gcode::MachineProfile{}.max_z_mm);
      client.stream(safe_stop_commands(max_z_mm));
      std::printf("printer left safe: nozzle lifted, heaters and fan off (--no-safe-stop to skip)\n");
    }
    write_log();
    return;
  }
  std::printf("%s: %llu commands sent in %.1f s (%llu blank/comment lines skipped), %llu resends, %llu stalls\n",
              arguments.file.c_str(), static_cast<unsigned long long>(result.commands_sent), result.duration_s,
              static_cast<unsigned long long>(result.lines_skipped),
              static_cast<unsigned long long>(statistics.resends_honoured),
              static_cast<unsigned long long>(statistics.stalls));
  if (result.final_position) {
    std::printf("final position X%.2f Y%.2f Z%.2f E%.2f\n", result.final_position->x_mm, result.final_position->y_mm,
                result.final_position->z_mm, result.final_position->e_mm);
  }
}

struct VirtualPrinterArguments {
  std::string pty;
  std::string config;
  std::string faults;
  std::optional<std::uint64_t> seed;
  std::optional<double> speedup;  // command line over the profile's virtual_printer.speedup, else 1
  std::string executed_log;
  bool advanced_ok = false;
  std::string defects;               // print defects for the deposition model (parse_print_defects)
  std::optional<int> snapshot_port;  // serve the scanner head's frames over HTTP (0: any free port)
  std::string capture_log;           // one JSON line per frame served: where the head was, after which command
};

void run_virtual_printer(const VirtualPrinterArguments& arguments) {
  sim::VirtualPrinterRunner::Options options;
  std::optional<double> speedup = arguments.speedup;
  if (!arguments.config.empty()) {
    const ConfigNode profile = load_config(arguments.config);
    check_and_log_profile(profile);
    options.firmware = sim::virtual_firmware_options_from_config(profile);
    if (!speedup) speedup = profile["virtual_printer"].number_in_or("speedup", 0.001, 1e7, 1.0);
  }
  if (!arguments.faults.empty())
    options.firmware.faults = sim::parse_fault_spec(arguments.faults, options.firmware.faults);
  if (arguments.seed) options.firmware.faults.seed = *arguments.seed;
  if (arguments.advanced_ok) options.firmware.advanced_ok = true;
  options.speedup = speedup.value_or(1.0);
  options.executed_log_path = arguments.executed_log;
  options.symlink_path = arguments.pty;
  // The printed part and the scanner head riding on the nozzle, when asked for.
  std::unique_ptr<sim::DepositionModel> deposition;
  std::unique_ptr<sim::VirtualScanner> scanner;
  if (!arguments.defects.empty() || arguments.snapshot_port) {
    const ConfigNode profile =
        arguments.config.empty() ? parse_config("{}", "(built-in defaults)") : load_config(arguments.config);
    deposition = std::make_unique<sim::DepositionModel>(sim::DepositionOptions::from_config(profile),
                                                        sim::parse_print_defects(arguments.defects));
    scanner = std::make_unique<sim::VirtualScanner>(*deposition, sim::VirtualScannerOptions::from_config(profile));
  }
  StopSignals stop;  // before the runner starts, so its thread inherits the blocked signals
  sim::VirtualPrinterRunner runner(options, deposition.get());
  std::unique_ptr<printer::Camera> camera;
  std::unique_ptr<sim::SnapshotServer> snapshots;
  if (arguments.snapshot_port) {
    printer::CameraOptions camera_options;
    camera_options.width_px = scanner->options().camera.width_px;
    camera_options.height_px = scanner->options().camera.height_px;
    std::shared_ptr<sim::CaptureLog> capture_log;
    if (!arguments.capture_log.empty()) capture_log = std::make_shared<sim::CaptureLog>(arguments.capture_log);
    camera = printer::open_camera("virtual", camera_options, [&scanner, &deposition, &runner, capture_log] {
      return sim::render_frame(*scanner, *deposition, runner, capture_log.get());
    });
    snapshots = std::make_unique<sim::SnapshotServer>(*camera, "127.0.0.1", *arguments.snapshot_port);
  }
  std::printf("%s\n", arguments.pty.empty() ? runner.slave_path().c_str() : arguments.pty.c_str());
  if (snapshots) std::printf("%s\n", snapshots->snapshot_url().c_str());
  std::fflush(stdout);
  spdlog::info("virtual printer on {}{}{}, speed-up {}, faults: {}", runner.slave_path(),
               arguments.pty.empty() ? "" : " (symlink ", arguments.pty.empty() ? "" : arguments.pty + ")",
               options.speedup, arguments.faults.empty() ? "none" : arguments.faults);
  while (!stop.requested()) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    if (const std::string failure = runner.failure(); !failure.empty())
      throw SerialError("virtual printer: " + failure);
  }
  snapshots.reset();  // no more frames while the firmware stops
  runner.stop();
  if (deposition) {
    const auto printed = deposition->statistics();
    spdlog::info("deposition: {} extruding moves, {:.1f} mm3 extruded ({:.1f} fell, {:.1f} wiped), top at {:.2f} mm",
                 printed.extruding_moves, printed.extruded_volume_mm3, printed.fallen_volume_mm3,
                 printed.wiped_volume_mm3, deposition->max_height_mm());
  }
  const auto statistics = runner.statistics();
  spdlog::info("virtual printer stopped: {} lines received, {} commands executed, {} resends requested",
               statistics.lines_received, runner.executed().size(), statistics.resends_requested);
}

}  // namespace

void add_printer_commands(CLI::App& app) {
  CLI::App* ports = app.add_subcommand("ports", "List the serial ports (USB printers) of this machine");
  auto ports_config = std::make_shared<std::string>();
  ports->add_option("--config", *ports_config, "Profile (accepted for uniformity; checked, not needed to list ports)");
  ports->callback([ports_config] {
    if (!ports_config->empty()) load_config(*ports_config);
    run_ports();
  });

  auto send = std::make_shared<SendArguments>();
  CLI::App* send_command =
      app.add_subcommand("send", "Stream a G-code file to a Marlin printer as it is (no scanning)");
  send_command->add_option("file", send->file, "G-code file")->required()->check(CLI::ExistingFile);
  send_command->add_option("--port,-p", send->port, "Serial device or pty (e.g. /dev/ttyUSB0)")->required();
  send_command->add_option("--config", send->config, "Profile; its serial.baud is the default baud rate");
  send_command->add_option("--baud,-b", send->baud, "Baud rate (115200 and 250000 are common; default: profile)")
      ->check(CLI::PositiveNumber);
  send_command->add_option("--window", send->window, "Commands in flight (1; more only for ADVANCED_OK firmware)")
      ->check(CLI::Range(1, 64));
  send_command->add_flag("!--no-safe-stop", send->safe_stop,
                         "On Ctrl-C, only stop sending (default: retract, lift 10 mm, heaters and fan off)");
  send_command
      ->add_option("--timeout", send->timeout_s,
                   "Longest silence before probing with M105 (sooner once the link's round trips are known)")
      ->check(CLI::PositiveNumber);
  send_command->add_option("--log", send->log, "Write the command log (sent/acknowledged) as JSON lines");
  send_command->callback([send] { run_send(*send); });

  auto virtual_printer = std::make_shared<VirtualPrinterArguments>();
  CLI::App* virtual_command = app.add_subcommand(
      "virtual-printer", "Run a simulated Marlin 2 printer behind a pty (prints its path; stops on SIGINT/SIGTERM)");
  virtual_command->add_option("--pty", virtual_printer->pty, "Symlink to create for the pty (e.g. /tmp/printer)");
  virtual_command
      ->add_option("--config", virtual_printer->config,
                   "Profile with \"machine\" and \"virtual_printer\" sections (configs/ender3-virtual.json)")
      ->check(CLI::ExistingFile);
  virtual_command->add_option("--faults", virtual_printer->faults,
                              "Protocol faults, e.g. corrupt=0.01,drop_ok=0.01,dup_ok=0.005,resend_without_ok=1,"
                              "busy_storm=0.002,slow_read=0.001,reset_at=500,halt_at=800");
  virtual_command->add_option("--seed", virtual_printer->seed, "Seed of the fault injector (reproducible runs)");
  virtual_command->add_option("--speedup", virtual_printer->speedup, "Simulated seconds per real second")
      ->check(CLI::PositiveNumber);
  virtual_command->add_option("--executed-log", virtual_printer->executed_log,
                              "Append every executed command as a JSON line to this file");
  virtual_command->add_flag("--advanced-ok", virtual_printer->advanced_ok, "Answer \"ok N.. P.. B..\" (ADVANCED_OK)");
  virtual_command->add_option("--defects", virtual_printer->defects,
                              "Print defects, e.g. skip:z=2.0-2.6,box=100/100/104/104;factor:factor=0.7,z=1-3;"
                              "shift:z=3,dx=0.5;blob:z=2.4,at=110/110,d=1,h=1;detach:z=4,box=90/90/130/130");
  virtual_command
      ->add_option("--snapshot-port", virtual_printer->snapshot_port,
                   "Serve the scanner head's frames at http://127.0.0.1:N/?action=snapshot (0: a free port; the URL "
                   "is printed after the pty)")
      ->check(CLI::Range(0, 65535));
  virtual_command->add_option("--capture-log", virtual_printer->capture_log,
                              "With --snapshot-port: append one JSON line per frame served (head position x/y/z in "
                              "mm, moving, after_command: the executed log's index of the last command started)");
  virtual_command->callback([virtual_printer] { run_virtual_printer(*virtual_printer); });
}

}  // namespace layerscan::daemon
