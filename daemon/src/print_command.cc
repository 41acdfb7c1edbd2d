// `layerscan print`: a print that is scanned between layers and checked against its model while it prints,
// and `layerscan demo`: the same on the virtual printer with a bundled model and a defect injected part-way.
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <cstdio>
#include <iostream>
#include <sstream>
#include <thread>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/daemon/progress_bar.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/daemon/stop_signals.h"
#include "layerscan/gcode/time_estimate.h"
#include "layerscan/sim/virtual_rig.h"

namespace layerscan::daemon {
namespace {

struct PrintArguments {
  std::string gcode;
  std::string model;
  std::string port;
  bool virtual_printer = false;
  std::string config;
  std::string out;
  std::string scan = "profile";
  std::string method = "profile";
  std::string on_defect = "continue";
  std::string camera;
  std::string placement;
  std::string reference;
  std::string calibration;
  int baud = 0;
  // Virtual printer only.
  std::string defects;
  std::string faults;
  std::optional<double> speedup;
  std::optional<std::uint64_t> seed;
  bool serve_snapshots = false;
};

Eigen::Vector3d parse_placement(const std::string& text) {
  std::stringstream list(text);
  std::vector<double> values;
  try {
    for (std::string item; std::getline(list, item, ',');) values.push_back(std::stod(item));
  } catch (const std::logic_error&) {
    values.clear();
  }
  if (values.size() != 2 && values.size() != 3)
    throw ConfigError("--placement " + text + ": expected X,Y[,ROTATION_DEG]");
  return {values[0], values[1], values.size() == 3 ? values[2] : 0.0};
}

std::string default_job_folder(const std::string& gcode) {
  std::string name = "jobs/";
  name += std::filesystem::path(gcode).stem().string();
  name += local_time("-%Y%m%d-%H%M%S");
  return name;
}

void print_summary(const PrintJobResult& result, const PrintJob& job, double speedup) {
  const auto& summary = result.summary;
  std::printf("%s: %d layers printed, %d scanned, %d unscanned; %zu defect%s\n",
              std::string(to_string(result.state)).c_str(), summary.layers_printed, result.layers_scanned,
              result.layers_unscanned, result.defect_tracks.size(), result.defect_tracks.size() == 1 ? "" : "s");
  if (!summary.message.empty()) std::printf("  %s\n", summary.message.c_str());
  for (const std::string& alert : summary.alerts) std::printf("  %s\n", alert.c_str());
  for (const inspect::UnscannedGroup& group : result.unscanned)
    std::printf("  not scanned: %s\n", group.describe().c_str());
  for (const auto& track : result.defect_tracks) {
    std::printf("  %s at (%.1f, %.1f) mm: first seen on layer %d (z %.2f mm)", track.type.c_str(),
                track.centroid_mm.x(), track.centroid_mm.y(), track.first_layer, track.first_z_mm);
    if (track.layers > 1) std::printf(", on %d scans up to layer %d", track.layers, track.last_layer);
    std::printf("; up to %.1f mm2, %+.2f mm\n", track.max_area_mm2, track.worst_deviation_mm);
  }
  if (job.placement_source().rfind("no model", 0) == 0) {
    std::printf("%s\n", job.placement_source().c_str());
  } else {
    std::printf("model placed at (%.2f, %.2f), rotation %.1f deg (%s)\n", job.placement().x(), job.placement().y(),
                job.placement().z(), job.placement_source().c_str());
  }
  if (speedup > 1.0) {
    std::printf(
        "wall time %.1f s, scanning %.1f s of it (the virtual printer moves %.0fx faster than real time; "
        "its frames are rendered)\n",
        summary.print_time_s, summary.scan_overhead_s, speedup);
  } else {
    const double printing = summary.print_time_s - summary.scan_overhead_s;
    std::printf("time %.0f s, of which the scans added %.0f s (%.0f %% of the printing time)\n", summary.print_time_s,
                summary.scan_overhead_s, printing > 0 ? 100.0 * summary.scan_overhead_s / printing : 0.0);
  }
  std::printf("on the real machine (kinematic estimate): print %s, scans %s (%.0f %%)\n",
              gcode::format_duration(result.estimated_print_s).c_str(),
              gcode::format_duration(result.estimated_scan_s).c_str(),
              result.estimated_print_s > 0 ? 100.0 * result.estimated_scan_s / result.estimated_print_s : 0.0);
  std::printf("report: %s\n", (result.folder / "report.html").c_str());
}

int run_print(const PrintArguments& arguments, bool demo) {
  if (arguments.virtual_printer == !arguments.port.empty()) {
    throw ConfigError("print: give either --port DEVICE or --virtual");
  }
  const ConfigNode profile = load_command_profile("print", arguments.config, arguments.virtual_printer);
  check_and_log_profile(profile);
  PrintJobSettings settings = PrintJobSettings::from_config(profile);
  settings.gcode_file = arguments.gcode;
  settings.model_file = arguments.model;
  settings.out_folder = arguments.out.empty() ? default_job_folder(arguments.gcode) : arguments.out;
  apply_scan_schedule(arguments.scan, settings.injection.plan.schedule);
  apply_scan_method(arguments.method, settings.injection.plan);
  const auto on_defect = parse_on_defect(arguments.on_defect);
  if (!on_defect) throw ConfigError("--on-defect " + arguments.on_defect + ": expected continue, pause or stop");
  settings.on_defect = *on_defect;
  if (!arguments.placement.empty()) settings.placement = parse_placement(arguments.placement);
  settings.reference_file = arguments.reference;
  if (!arguments.calibration.empty()) settings.use_calibration(arguments.calibration);

  StopSignals signals;  // before any thread starts
  JobControl control;
  signals.forward_to(&control.stop);

  std::unique_ptr<sim::VirtualRig> rig;
  std::unique_ptr<printer::SerialPort> port;
  std::unique_ptr<printer::Camera> camera;
  if (arguments.virtual_printer) {
    sim::VirtualRigOptions options;
    options.defects = sim::parse_print_defects(arguments.defects);
    options.faults = arguments.faults;
    options.seed = arguments.seed;
    options.speedup = arguments.speedup;
    options.serve_snapshots = arguments.serve_snapshots || arguments.camera.rfind("http", 0) == 0;
    rig = std::make_unique<sim::VirtualRig>(profile, options);
    settings.printer_name = rig->describe();
    settings.printer_time_scale = rig->sweep_speedup();
    // At a speed-up the printer's seconds pass quickly: the link's timeouts must not be shorter than its work.
    settings.client.long_command_timeout = std::chrono::milliseconds(600000);
  } else {
    const long long baud = arguments.baud > 0 ? arguments.baud : profile["serial"].integer_or("baud", 115200);
    port = printer::open_serial_port(arguments.port, static_cast<int>(baud));
    settings.printer_name = arguments.port;
    camera = open_profile_camera(profile, arguments.camera, settings.scanner.camera.width_px,
                                 settings.scanner.camera.height_px);
  }
  printer::SerialPort& link = rig ? rig->port() : *port;
  printer::Camera& frames = rig ? rig->camera() : *camera;
  settings.camera_name = frames.describe();
  if (const std::string decided = settle_scan_method(settings.injection.plan, frames); !decided.empty()) {
    spdlog::warn("{}", decided);
  }

  ProgressBar progress(demo ? "demo" : "print");
  PrintJobHooks hooks;
  hooks.progress = [&](std::size_t layer, std::size_t count) { progress.update(layer, count); };
  hooks.state_changed = [&](JobState state, const std::string& message) {
    if (state == JobState::kPaused) {
      progress.finish();
      std::fprintf(stderr, "%s: type 'resume' and Enter to continue, 'stop' to end the print safely\n",
                   message.c_str());
    } else if (state != JobState::kPrinting && state != JobState::kConnecting) {
      spdlog::info("job {}{}{}", to_string(state), message.empty() ? "" : ": ", message);
    }
  };
  PrintJob job(settings, hooks);
  if (arguments.model.empty()) {
    spdlog::info("{}: {}; {}", arguments.gcode, job.injection().summary(), job.placement_source());
  } else {
    spdlog::info("{}: {}; model {} placed at ({:.2f}, {:.2f}) ({})", arguments.gcode, job.injection().summary(),
                 arguments.model, job.placement().x(), job.placement().y(), job.placement_source());
  }
  // Commands on standard input while printing: resume, pause, stop.
  std::thread console([&control] {
    for (std::string line; std::getline(std::cin, line);) {
      if (line == "resume" || line == "r") control.resume = true;
      if (line == "pause" || line == "p") control.pause = true;
      if (line == "stop" || line == "s") control.stop = true;
    }
  });
  console.detach();  // blocked in getline until stdin closes; nothing of the job is left for it to touch
  const PrintJobResult result = job.run(link, frames, control);
  progress.finish();
  print_summary(result, job, rig ? rig->speedup() : 1.0);
  return result.state == JobState::kFinished ? 0 : 1;
}

void add_print_options(CLI::App& command, PrintArguments& arguments) {
  command.add_option("--config", arguments.config,
                     "Printer and scanner profile (default with --virtual: configs/ender3-virtual.json)");
  command.add_option("--out,-o", arguments.out, "Job folder for the reports (default: jobs/<file>-<time>)");
  command.add_option("--scan", arguments.scan,
                     "Which layers to scan: every, N (every N layers), Hmm (every H mm), 0,5,9, budget[:P%] (the "
                     "scans add at most P % of the print time; 5 by default), or profile");
  command.add_option("--method", arguments.method,
                     "stepped (a snapshot per step), sweep (continuous passes; needs a streaming camera) or profile");
  command.add_option("--on-defect", arguments.on_defect, "continue, pause (park and wait for resume) or stop");
  command.add_option("--placement", arguments.placement,
                     "X,Y[,ROT]: the model's bounding-box centre on the bed (default: from the G-code)");
  command.add_option("--reference", arguments.reference, "Reuse this stored bed reference (reference.json of a job)");
  command.add_option("--calibration", arguments.calibration,
                     "Triangulation from a calibration file (calibrate z-steps or phantom) over the profile's");
  command.add_option("--defects", arguments.defects,
                     "Virtual printer: print defects to inject, e.g. skip:z=2-2.6,box=100/100/104/104");
  command.add_option("--faults", arguments.faults, "Virtual printer: protocol faults, e.g. corrupt=0.01,drop_ok=0.01");
  command.add_option("--speedup", arguments.speedup, "Virtual printer: simulated seconds per real second");
  command.add_option("--seed", arguments.seed, "Virtual printer: fault seed");
  command.add_flag("--serve-snapshots", arguments.serve_snapshots,
                   "Virtual printer: take frames through its HTTP snapshot URL (like mjpg-streamer)");
}

}  // namespace

void add_print_commands(CLI::App& app) {
  auto arguments = std::make_shared<PrintArguments>();
  CLI::App* print = app.add_subcommand("print",
                                       "Print a G-code file, scanning between layers and checking each "
                                       "scanned layer against the model");
  print->add_option("gcode", arguments->gcode, "G-code file")->required()->check(CLI::ExistingFile);
  print->add_option("--model", arguments->model,
                    "The part's STL (binary or ASCII); without it layers are judged against the G-code's toolpaths");
  print->add_option("--port", arguments->port, "Serial port of the printer");
  print->add_flag("--virtual", arguments->virtual_printer, "Print on the virtual printer and its scanner");
  print->add_option(
      "--camera", arguments->camera,
      "v4l2:/dev/video0, http://HOST:PORT/?action=snapshot, folder:DIR or virtual (overrides the profile)");
  print->add_option("--baud", arguments->baud, "Baud rate (default: the profile's serial.baud)");
  add_print_options(*print, *arguments);
  print->callback([arguments] {
    const int status = run_print(*arguments, false);
    if (status != 0) throw CLI::RuntimeError(status);
  });

  auto demo = std::make_shared<PrintArguments>();
  CLI::App* demo_command = app.add_subcommand(
      "demo",
      "No hardware: print the bundled part on the virtual printer with a defect injected part-way, scan, "
      "compare, report");
  demo_command->add_option("--out,-o", demo->out, "Job folder (default: demo-job)");
  demo_command->add_option("--defects", demo->defects, "Print defects to inject instead of the demo's");
  demo_command->add_option("--speedup", demo->speedup, "Virtual printer speed-up (default 400)");
  demo_command->callback([demo] {
    PrintArguments arguments = *demo;
    const std::filesystem::path folder = data_dir() / "daemon" / "demo";
    arguments.gcode = (folder / "demo_step.gcode").string();
    arguments.model = (folder / "demo_step.stl").string();
    arguments.virtual_printer = true;
    if (arguments.out.empty()) arguments.out = "demo-job";
    // A 4 x 4 mm patch of the base's solid top left out for its three top layers (2.4-3.0 mm): missing material.
    if (arguments.defects.empty()) arguments.defects = "skip:z=2.35-3.05,box=100/106/104/110";
    if (!arguments.speedup) arguments.speedup = 400.0;
    const int status = run_print(arguments, true);
    if (status != 0) throw CLI::RuntimeError(status);
  });
}

}  // namespace layerscan::daemon
