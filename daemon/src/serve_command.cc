// `layerscan serve`: the long-running service for one printer (foreground, logs to stderr, stops cleanly on
// SIGTERM/SIGINT), with the HTTP API, the OctoPrint-compatible upload and the live web page.
#include <malloc.h>
#include <spdlog/spdlog.h>

#include <optional>
#include <thread>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/moonraker_agent.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/daemon/service.h"
#include "layerscan/daemon/stop_signals.h"
#include "layerscan/printer/moonraker_client.h"
#include "layerscan/sim/virtual_rig.h"

namespace layerscan::daemon {
namespace {

struct ServeArguments {
  std::string config;
  bool virtual_printer = false;
  std::string port;
  std::string camera;
  int baud = 0;
  int http_port = 8080;
  std::string bind = "127.0.0.1";
  std::vector<std::string> allow_hosts;
  std::string api_key;
  std::string data = "layerscan-data";
  double max_upload_mb = 256;
  int max_subscribers = 200;
  double heartbeat_s = 15.0;
  std::string scan = "profile";
  std::string calibration;
  std::string moonraker;  // unix:PATH: a Klipper printer through Moonraker, layerscan as its agent
  std::string on_defect;  // Moonraker prints: continue, pause or stop
  std::string moonraker_calls = "auto";
  // Virtual printer only.
  std::optional<double> speedup;
  std::string virtual_defects;
  std::string faults;
};

class VirtualSession : public PrinterSession {
 public:
  VirtualSession(const ConfigNode& profile, const sim::VirtualRigOptions& options) : rig_(profile, options) {}
  printer::SerialPort& port() override { return rig_.port(); }
  printer::Camera& camera() override { return rig_.camera(); }
  std::string describe() const override { return rig_.describe(); }

 private:
  sim::VirtualRig rig_;
};

class HardwareSession : public PrinterSession {
 public:
  HardwareSession(std::unique_ptr<printer::SerialPort> port, std::unique_ptr<printer::Camera> camera)
      : port_(std::move(port)), camera_(std::move(camera)) {}
  printer::SerialPort& port() override { return *port_; }
  printer::Camera& camera() override { return *camera_; }
  std::string describe() const override { return port_->name(); }

 private:
  std::unique_ptr<printer::SerialPort> port_;
  std::unique_ptr<printer::Camera> camera_;
};

std::function<std::unique_ptr<printer::Camera>()> camera_opener(const std::string& spec, const ConfigNode& profile) {
  const printer::CameraOptions camera_options = camera_options_from_profile(profile);
  return [spec, camera_options] { return printer::open_camera(spec, camera_options); };
}

PrinterAccess printer_access(const ServeArguments& arguments, const ConfigNode& profile) {
  PrinterAccess access;
  const std::string camera_spec =
      arguments.camera.empty() ? profile["camera"].string_or("source", "v4l2:/dev/video0") : arguments.camera;
  if (!arguments.virtual_printer && arguments.port.empty()) {
    // Host mode: the host (OctoPrint with the bridge plugin) owns the printer; layerscan owns the camera.
    access.open_camera = camera_opener(camera_spec, profile);
    access.description = "no printer of its own (a host prints through the bridge), camera " + camera_spec;
    access.port_name = "HOST";
    return access;
  }
  if (arguments.virtual_printer) {
    // The rig's camera sees the rig's own print; a host's print needs a camera of its own (--camera).
    if (!arguments.camera.empty()) access.open_camera = camera_opener(arguments.camera, profile);
    sim::VirtualRigOptions options;
    options.defects = sim::parse_print_defects(arguments.virtual_defects);  // checked now, not at the first job
    options.faults = arguments.faults;
    options.speedup = arguments.speedup;
    const double speedup = arguments.speedup.value_or(profile["virtual_printer"].number_or("speedup", 1.0));
    access.open = [profile, options] { return std::make_unique<VirtualSession>(profile, options); };
    access.description = "virtual printer (speed-up " + std::to_string(static_cast<int>(speedup)) + "x)";
    access.port_name = "VIRTUAL";
    access.is_virtual = true;
    access.long_link_timeouts = true;
    const double streaming = profile["virtual_printer"]["scanner"].number_or("stream_speedup", 0.0);
    access.time_scale = streaming > 0.0 ? streaming : speedup;
    if (speedup > 1.0) {
      access.time_scale_note =
          "virtual printer at " + std::to_string(static_cast<int>(speedup)) + "x speed-up: wall times are compressed";
    }
    return access;
  }
  const int baud = arguments.baud > 0 ? arguments.baud : static_cast<int>(profile["serial"].integer_or("baud", 115200));
  access.open_camera = camera_opener(camera_spec, profile);
  const printer::CameraOptions camera_options = camera_options_from_profile(profile);
  const std::string device = arguments.port;
  access.open = [device, baud, camera_spec, camera_options] {
    auto port = printer::open_serial_port(device, baud);
    auto camera = printer::open_camera(camera_spec, camera_options);
    return std::make_unique<HardwareSession>(std::move(port), std::move(camera));
  };
  access.description = device + " at " + std::to_string(baud) + " baud, camera " + camera_spec;
  access.port_name = device;
  access.baud = baud;
  return access;
}

// The camera of a Klipper printer from Moonraker's webcam database (server.webcams.list): the first enabled one,
// its snapshot URL, else its stream; a URL without a host is Moonraker's web server's (usually nginx on port 80 of
// this machine).
std::string moonraker_camera(const std::string& address) {
  printer::MoonrakerClient client(address, {});
  const nlohmann::json webcams = client.call("server.webcams.list").value("webcams", nlohmann::json::array());
  for (const nlohmann::json& webcam : webcams) {
    if (!webcam.value("enabled", true)) continue;
    // The agent runs stepped scans (the bridge), a frame after each stop: a snapshot, where the webcam has one.
    std::string url = webcam.value("snapshot_url", "");
    if (url.empty()) url = webcam.value("stream_url", "");
    if (url.empty()) continue;
    if (url.front() == '/') url = "http://127.0.0.1" + url;
    spdlog::info("camera: Moonraker's webcam \"{}\": {}", webcam.value("name", "?"), url);
    return url;
  }
  throw ConfigError(
      "serve --moonraker: Moonraker lists no enabled webcam with a stream or snapshot URL; give --camera");
}

void run_serve(const ServeArguments& arguments) {
  if (!arguments.moonraker.empty() && (arguments.virtual_printer || !arguments.port.empty())) {
    throw ConfigError("serve: --moonraker follows a Klipper printer; it takes neither --port nor --virtual");
  }
  if (arguments.moonraker.empty() && !arguments.on_defect.empty()) {
    throw ConfigError("serve: --on-defect applies to --moonraker (other jobs say it when they start)");
  }
  if (!arguments.moonraker.empty() && arguments.camera.empty()) {
    ServeArguments with_camera = arguments;
    with_camera.camera = moonraker_camera(arguments.moonraker);
    run_serve(with_camera);
    return;
  }
  if (arguments.virtual_printer && !arguments.port.empty())
    throw ConfigError("serve: give either --port DEVICE or --virtual");
  const bool host_mode = !arguments.virtual_printer && arguments.port.empty();
  if (host_mode && arguments.camera.empty()) {
    throw ConfigError(
        "serve: give --port DEVICE, --virtual, or (for a host that prints through the bridge) --camera SPEC");
  }
  if (!arguments.virtual_printer &&
      (!arguments.virtual_defects.empty() || arguments.speedup || !arguments.faults.empty())) {
    throw ConfigError("serve: --speedup, --virtual-defects and --faults apply to --virtual only");
  }
  if (!(arguments.max_upload_mb >= 0.001 && arguments.max_upload_mb <= 1 << 20)) {
    throw ConfigError("serve: --max-upload-mb must be within 0.001..1048576");
  }
  const ConfigNode profile =
      load_command_profile("serve", arguments.config, arguments.virtual_printer, "with a real printer or a host");

  ServiceOptions options;
  options.data_folder = arguments.data;
  options.bind_address = arguments.bind;
  options.allowed_hosts = arguments.allow_hosts;
  options.http_port = arguments.http_port;
  options.api_key = arguments.api_key;
  options.max_upload_bytes = static_cast<std::size_t>(arguments.max_upload_mb * 1024.0 * 1024.0);
  options.web_folder = data_dir() / "daemon" / "web";
  options.default_scan = arguments.scan;
  options.calibration_file = arguments.calibration;
  if (!arguments.calibration.empty()) {  // a bad file fails now, not at the first job
    PrintJobSettings::from_config(profile).use_calibration(arguments.calibration);
  }
  options.heartbeat = std::chrono::milliseconds(static_cast<long long>(arguments.heartbeat_s * 1000.0));
  options.events.max_subscribers = static_cast<std::size_t>(std::max(1, arguments.max_subscribers));

  // A long-running service must not grow from print to print. Frames and height maps (0.3-20 MB) come and go with
  // every job; under glibc's dynamic mmap threshold they soon land in per-thread arenas, which keep their pages
  // (RSS grew ~20 MB per job, with under 8 MB in use). A fixed threshold maps and unmaps them, and two arenas
  // bound what the smaller allocations of the job's threads can keep. Before any thread starts.
  mallopt(M_MMAP_THRESHOLD, 256 * 1024);
  mallopt(M_ARENA_MAX, 2);
  StopSignals signals;  // before any thread starts, so that every thread inherits the blocked signals
  Service service(options, profile, printer_access(arguments, profile));
  if (arguments.bind != "127.0.0.1" && arguments.bind != "localhost" && arguments.bind != "::1") {
    spdlog::warn("listening on {}: reads need the API key from other machines", arguments.bind);
  }
  spdlog::info("layerscan serve: http://{}:{}/ ({}, profile {})", arguments.bind, service.port(),
               arguments.virtual_printer ? "virtual printer"
               : !arguments.moonraker.empty()
                   ? "Moonraker agent " + arguments.moonraker + ", camera " + arguments.camera
               : host_mode ? "host mode: " + arguments.camera
                           : arguments.port,
               profile.file());
  if (service.api_key_file().empty()) {
    spdlog::info("API key: the one given with --api-key");
  } else {
    spdlog::info("API key file: {}", service.api_key_file().string());
  }
  std::optional<MoonrakerAgent> agent;
  std::thread agent_thread;
  if (!arguments.moonraker.empty()) {
    MoonrakerAgentOptions agent_options;
    agent_options.address = arguments.moonraker;
    agent_options.service_url = "http://127.0.0.1:" + std::to_string(service.port());
    agent_options.api_key = service.api_key();
    agent_options.on_defect = arguments.on_defect;
    agent_options.calls = arguments.moonraker_calls;
    if (arguments.scan != "profile") agent_options.scan = arguments.scan;
    agent.emplace(agent_options);
    agent_thread = std::thread([&] { agent->run(signals.requested()); });
  }
  service.run(signals.requested());
  if (agent_thread.joinable()) {
    agent->interrupt();
    agent_thread.join();
  }
  spdlog::info("layerscan serve: stopped");
}

}  // namespace

void add_serve_command(CLI::App& app) {
  auto arguments = std::make_shared<ServeArguments>();
  CLI::App* serve = app.add_subcommand(
      "serve", "Run the service for one printer: HTTP API (own and OctoPrint-compatible), live web page, jobs");
  serve->add_option("--config", arguments->config,
                    "Printer and scanner profile (default with --virtual: configs/ender3-virtual.json)");
  serve->add_flag("--virtual", arguments->virtual_printer, "Drive the virtual printer and its scanner");
  serve->add_option("--port", arguments->port, "Serial port of the printer");
  serve->add_option("--baud", arguments->baud, "Baud rate (default: the profile's serial.baud)");
  serve->add_option("--camera", arguments->camera,
                    "v4l2:/dev/video0, http://HOST:PORT/?action=snapshot or folder:DIR (default: the profile's)");
  serve->add_option("--http-port", arguments->http_port, "HTTP port (0: any free port, logged)")
      ->capture_default_str()
      ->check(CLI::Range(0, 65535));
  serve->add_option("--allow-host", arguments->allow_hosts,
                    "A host name the page may be reached by (Host header), besides IP addresses and localhost; "
                    "repeatable (e.g. --allow-host octopi.local)");
  serve->add_option("--bind", arguments->bind, "Address to listen on; other than loopback only on purpose")
      ->capture_default_str();
  serve->add_option("--api-key", arguments->api_key, "API key (default: DATA/api_key, generated on first start)");
  serve->add_option("--data", arguments->data, "Folder for uploads, jobs and the API key")->capture_default_str();
  serve->add_option("--max-upload-mb", arguments->max_upload_mb, "Largest accepted upload in MB")
      ->capture_default_str();
  serve->add_option("--max-subscribers", arguments->max_subscribers, "Most concurrent event-stream clients")
      ->capture_default_str();
  serve
      ->add_option("--heartbeat-s", arguments->heartbeat_s,
                   "Comment line on idle event streams every this many seconds")
      ->capture_default_str()
      ->check(CLI::Range(0.1, 3600.0));
  serve
      ->add_option("--scan", arguments->scan,
                   "Layers to scan in jobs that do not say (uploads): every, N, Hmm, 0,5,9 or profile")
      ->capture_default_str();
  serve->add_option("--calibration", arguments->calibration,
                    "Triangulation from a calibration file (calibrate z-steps or phantom) for every job");
  serve->add_option("--moonraker", arguments->moonraker,
                    "Follow a Klipper printer as a Moonraker agent: unix:PATH of Moonraker's socket "
                    "(e.g. unix:~/printer_data/comms/moonraker.sock); needs layerscan.cfg in Klipper");
  serve
      ->add_option("--moonraker-calls", arguments->moonraker_calls,
                   "How layerscan.cfg's macros call the agent: remote (methods, Moonraker >= v0.9), respond (RESPOND "
                   "lines, older Moonraker) or auto")
      ->capture_default_str()
      ->check(CLI::IsMember({"auto", "remote", "respond"}));
  serve->add_option("--on-defect", arguments->on_defect, "With --moonraker: continue, pause or stop on a defect")
      ->check(CLI::IsMember({"continue", "pause", "stop"}));
  serve->add_option("--speedup", arguments->speedup, "Virtual printer: simulated seconds per real second");
  serve->add_option("--virtual-defects", arguments->virtual_defects,
                    "Virtual printer: print defects to inject in every job, e.g. skip:z=4.2-4.8,box=121/100/125/104");
  serve->add_option("--faults", arguments->faults, "Virtual printer: protocol faults, e.g. corrupt=0.01");
  serve->callback([arguments] { run_serve(*arguments); });
}

}  // namespace layerscan::daemon
