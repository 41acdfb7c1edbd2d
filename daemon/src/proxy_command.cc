// `layerscan proxy`: the command line and the wiring (printer or virtual rig, camera, the host's pty) around the
// proxy engine (layerscan/daemon/proxy.h).
#include <spdlog/spdlog.h>

#include <cstdio>
#include <memory>
#include <optional>
#include <string>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/proxy.h"
#include "layerscan/daemon/stop_signals.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/serial_port.h"
#include "layerscan/sim/virtual_rig.h"

namespace layerscan::daemon {
namespace {

struct ProxyArguments {
  std::string printer;
  bool virtual_printer = false;
  std::string listen;
  std::string config;
  std::string camera;
  std::string out = "proxy-scans";
  std::string scan = "profile";
  int baud = 0;
  std::string faults;
  std::optional<double> speedup;
  std::optional<std::uint64_t> seed;
  std::string executed_log;
  std::string capture_log;
  double position_tolerance_mm = 0.05;
};

int run_proxy(const ProxyArguments& arguments) {
  if (arguments.virtual_printer == !arguments.printer.empty()) {
    throw ConfigError("proxy: give either --printer DEVICE or --virtual");
  }
  const ConfigNode profile = load_command_profile("proxy", arguments.config, arguments.virtual_printer);
  check_and_log_profile(profile);

  StopSignals signals;  // before any thread starts
  std::unique_ptr<sim::VirtualRig> rig;
  std::unique_ptr<printer::SerialPort> port;
  std::unique_ptr<printer::Camera> camera;
  if (arguments.virtual_printer) {
    sim::VirtualRigOptions rig_options;
    rig_options.faults = arguments.faults;
    rig_options.seed = arguments.seed;
    rig_options.speedup = arguments.speedup;
    rig_options.executed_log = arguments.executed_log;
    rig_options.capture_log = arguments.capture_log;
    rig = std::make_unique<sim::VirtualRig>(profile, rig_options);
  } else {
    const long long baud = arguments.baud > 0 ? arguments.baud : profile["serial"].integer_or("baud", 115200);
    port = printer::open_serial_port(arguments.printer, static_cast<int>(baud));
    const printer::CameraOptions camera_options = camera_options_from_profile(profile);
    const std::string spec =
        arguments.camera.empty() ? profile["camera"].string_or("source", "v4l2:/dev/video0") : arguments.camera;
    camera = printer::open_camera(spec, camera_options);
  }
  printer::Pty pty;
  pty.create_symlink(arguments.listen);
  const std::unique_ptr<printer::SerialPort> host_port = pty.master_port();
  ProxyOptions options;
  options.out = arguments.out;
  options.scan = arguments.scan;
  options.position_tolerance_mm = arguments.position_tolerance_mm;
  options.fast_link = arguments.virtual_printer;
  Proxy proxy(options, profile, rig ? rig->port() : *port, rig ? rig->camera() : *camera, *host_port,
              signals.requested());
  proxy.connect();
  spdlog::info("proxy: {} <-> host on {} ({})", rig ? rig->describe() : arguments.printer, arguments.listen,
               pty.slave_path());
  std::printf("%s\n", arguments.listen.c_str());  // ready: hosts may connect now
  std::fflush(stdout);
  int status = 0;
  try {
    proxy.run();
  } catch (const Error& error) {
    spdlog::error("proxy stopped: {}", error.what());
    host_port->write(std::string("Error:layerscan proxy: printer link failed: ") + error.what() + "\n");
    status = 1;
  }
  proxy.write_records();
  spdlog::info("proxy: {}", proxy.summary());
  std::printf("%s\n", proxy.summary().c_str());
  return status;
}

}  // namespace

void add_proxy_command(CLI::App& app) {
  auto arguments = std::make_shared<ProxyArguments>();
  CLI::App* command =
      app.add_subcommand("proxy", "Serve a printer host (OctoPrint, Printrun) on a pty and scan at its layer changes");
  command->add_option("--printer", arguments->printer, "The printer's serial device");
  command->add_flag("--virtual", arguments->virtual_printer, "Use the virtual printer and camera instead");
  command->add_option("--listen", arguments->listen, "Path of the pty (a symlink) the host connects to")->required();
  command->add_option("--config", arguments->config, "Printer profile (default for --virtual: ender3-virtual)");
  command->add_option("--camera", arguments->camera, "Camera spec (default: the profile's camera.source)");
  command->add_option("--out", arguments->out, "Folder for the snapshots and scans.json")->capture_default_str();
  command
      ->add_option("--scan", arguments->scan,
                   "Layers to scan: profile, every, N (every N-th layer), Hmm (every H mm) or 0,5,9")
      ->capture_default_str();
  command->add_option("--baud", arguments->baud, "Printer baud rate (default: the profile's)");
  command->add_option("--faults", arguments->faults, "Virtual printer: link faults, e.g. corrupt=0.01,drop_ok=0.01");
  command->add_option("--speedup", arguments->speedup, "Virtual printer: simulated seconds per real second");
  command->add_option("--seed", arguments->seed, "Virtual printer: fault seed");
  command->add_option("--executed-log", arguments->executed_log, "Virtual printer: executed commands (JSON lines)");
  command->add_option("--capture-log", arguments->capture_log,
                      "Virtual printer: one JSON line per camera frame (the head's true position, moving or not)");
  command
      ->add_option("--position-tolerance", arguments->position_tolerance_mm,
                   "Largest M114 distance from a planned snapshot position, mm")
      ->capture_default_str();
  command->callback([arguments] {
    const int status = run_proxy(*arguments);
    if (status != 0) throw CLI::RuntimeError(status);
  });
}

}  // namespace layerscan::daemon
