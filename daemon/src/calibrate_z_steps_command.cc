// `layerscan calibrate z-steps`: fit the in-situ triangulation from the printer's own Z. The head is held over the
// bare bed at several known nozzle heights (highest first, a few head positions along the scan axis at each); the
// leadscrew says how far the bed is from the camera at each, so the laser sheet, the camera's height above the
// nozzle and the bed's slope along the scan are fitted over the whole working range with no phantom
// (inspect/z_step_calibration.h). The result is a calibration file for `print --calibration` and `serve
// --calibration`, with the uncertainty of a height at any level and the range it was calibrated over.
#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>
#include <sstream>

#include "layerscan/common/error.h"
#include "layerscan/daemon/calibrate_z_steps.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/daemon/progress_bar.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/in_situ.h"
#include "layerscan/inspect/z_step_calibration.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/printer/serial_port.h"
#include "layerscan/sim/virtual_rig.h"

namespace layerscan::daemon {
namespace {

struct ZStepArguments {
  bool virtual_printer = false;
  std::string port;
  long long baud = 0;
  std::string config;
  std::string camera;
  std::string at;  // "X,Y" of the nozzle; default: the bed's centre less the camera offset
  ZStepPlan plan;
  std::string out;
  bool json = false;
  bool no_home = false;
  std::optional<double> speedup;
};

// Heights a calibration file states the uncertainty for (mm above the bed, seen from the highest level).
constexpr double kStatedHeights_mm[] = {0.5, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0};

Eigen::Vector2d parse_point(const std::string& text) {
  double x = 0.0, y = 0.0;
  char comma = 0;
  std::istringstream stream(text);
  if (!(stream >> x >> comma >> y) || comma != ',' || !stream.eof()) {
    throw ConfigError("--at: expected X,Y in mm, got \"" + text + "\"");
  }
  return {x, y};
}

void check_arguments(const ZStepArguments& arguments) {
  if (arguments.virtual_printer == !arguments.port.empty()) {
    throw ConfigError("calibrate z-steps: give either --port DEVICE or --virtual");
  }
}

// The printer and its camera, virtual or real.
struct Rig {
  std::unique_ptr<sim::VirtualRig> virtual_rig;
  std::unique_ptr<printer::SerialPort> port;
  std::unique_ptr<printer::Camera> camera;

  printer::SerialPort& link() { return virtual_rig ? virtual_rig->port() : *port; }
  printer::Camera& frames() { return virtual_rig ? virtual_rig->camera() : *camera; }
};

Rig open_rig(const ZStepArguments& arguments, const ConfigNode& profile, PrintJobSettings& settings) {
  Rig rig;
  if (arguments.virtual_printer) {
    sim::VirtualRigOptions options;
    options.speedup = arguments.speedup;
    rig.virtual_rig = std::make_unique<sim::VirtualRig>(profile, options);
    settings.printer_name = rig.virtual_rig->describe();
    settings.client.long_command_timeout = std::chrono::milliseconds(600000);
    return rig;
  }
  const long long baud = arguments.baud > 0 ? arguments.baud : profile["serial"].integer_or("baud", 115200);
  rig.port = printer::open_serial_port(arguments.port, static_cast<int>(baud));
  settings.printer_name = arguments.port;
  rig.camera = open_profile_camera(profile, arguments.camera, settings.scanner.camera.width_px,
                                   settings.scanner.camera.height_px);
  return rig;
}

std::string move_to(const Eigen::Vector3d& nozzle, double feedrate_mm_s) {
  char line[96];
  std::snprintf(line, sizeof(line), "G0 X%.3f Y%.3f Z%.3f F%.0f", nozzle.x(), nozzle.y(), nozzle.z(),
                feedrate_mm_s * 60.0);
  return line;
}

// Every level from the highest down, every head position along the scan axis: one frame each, placed by M114.
std::vector<inspect::ZStepFrame> capture_levels(const ZStepPlan& z_steps, const PrintJobSettings& settings,
                                                printer::SerialPort& link, printer::Camera& camera,
                                                const inspect::InSituScanner& scanner, const Eigen::Vector2d& centre,
                                                const std::function<void(std::size_t, std::size_t)>& progress) {
  const gcode::ScanPlanOptions& plan = settings.injection.plan;
  printer::MarlinClient client(link, settings.client);
  client.connect();
  if (z_steps.home) client.wait_for(client.enqueue("G28"));
  client.wait_for(client.enqueue("G90"));
  const int axis = index_of(plan.scan_axis);
  const double feedrate = std::min(plan.z_feedrate_mm_s, plan.travel_feedrate_mm_s);
  std::vector<inspect::ZStepFrame> frames;
  const std::size_t total = static_cast<std::size_t>(z_steps.levels * z_steps.positions);
  for (int level = 0; level < z_steps.levels; ++level) {
    const double z =
        z_steps.to_mm - (z_steps.to_mm - z_steps.from_mm) * level / static_cast<double>(z_steps.levels - 1);
    for (int position = 0; position < z_steps.positions; ++position) {
      Eigen::Vector3d nozzle(centre.x(), centre.y(), z);
      nozzle(axis) += position - 0.5 * (z_steps.positions - 1);
      client.wait_for(client.enqueue(move_to(nozzle, feedrate)));
      const printer::PositionReport at = client.synchronize_motion();
      inspect::ZStepFrame frame;
      frame.nozzle_mm = Eigen::Vector3d(at.x_mm, at.y_mm, at.z_mm);
      frame.line_px = inspect::line_pixels(camera.capture().image, scanner);
      frames.push_back(std::move(frame));
      if (progress) progress(frames.size(), total);
    }
  }
  client.wait_for(client.enqueue(move_to(Eigen::Vector3d(centre.x(), centre.y(), z_steps.to_mm), feedrate)));
  client.wait_until_idle();
  return frames;
}

nlohmann::json levels_json(const inspect::ZStepFit& fit) {
  nlohmann::json levels = nlohmann::json::array();
  for (const inspect::ZStepLevel& level : fit.levels) {
    levels.push_back({{"nozzle_z_mm", level.nozzle_z_mm},
                      {"frames", level.frames},
                      {"rows", level.rows},
                      {"known_height_mm", level.known_height_mm},
                      {"fitted_height_mm", level.fitted_height_mm},
                      {"profile_height_mm", level.start_height_mm},
                      {"residual_mm", level.residual_mm}});
  }
  return levels;
}

// Two standard deviations of a height h above the bed seen from the highest level (the fixed-camera case: the
// widest spread of depths a scan meets), at the image's centre row.
nlohmann::json uncertainty_json(const inspect::ZStepFit& fit, const inspect::CameraIntrinsics& camera) {
  nlohmann::json stated = nlohmann::json::array();
  for (const double height : kStatedHeights_mm) {
    const double depth = fit.max_depth_mm - height;
    stated.push_back({{"height_mm", height},
                      {"camera_depth_mm", depth},
                      {"within_range", fit.covers_depth(depth)},
                      {"two_sigma_mm", 2.0 * fit.height_sigma_mm(fit.max_depth_mm, height, camera.cy_px, camera)}});
  }
  return stated;
}

void print_result(const inspect::ZStepFit& fit, const nlohmann::json& stated) {
  std::printf("%s\n", fit.brief_report().c_str());
  std::printf("%10s %10s %12s %12s %10s\n", "nozzle Z", "known h", "profile h", "fitted h", "residual");
  for (const inspect::ZStepLevel& level : fit.levels) {
    std::printf("%10.3f %10.3f %12.3f %12.3f %10.4f\n", level.nozzle_z_mm, level.known_height_mm, level.start_height_mm,
                level.fitted_height_mm, level.residual_mm);
  }
  std::printf("height uncertainty (2 sigma) of a surface seen from the highest level:\n");
  for (const auto& row : stated) {
    std::printf("  %5.1f mm: +- %.3f mm%s\n", row["height_mm"].get<double>(), row["two_sigma_mm"].get<double>(),
                row["within_range"].get<bool>() ? "" : "  (beyond the calibrated range: extrapolated)");
  }
}

void run_z_steps(const ZStepArguments& arguments) {
  check_arguments(arguments);
  const ConfigNode profile = load_command_profile("calibrate z-steps", arguments.config, arguments.virtual_printer);
  check_and_log_profile(profile);
  PrintJobSettings settings = PrintJobSettings::from_config(profile);
  ZStepPlan plan = arguments.plan;
  plan.home = !arguments.no_home;
  if (!arguments.at.empty()) plan.at_mm = parse_point(arguments.at);
  check_z_step_plan(plan, settings.machine.max_z_mm);
  Rig rig = open_rig(arguments, profile, settings);
  ProgressBar progress("z-steps");
  const ZStepRun run =
      run_z_step_calibration(rig.link(), rig.frames(), settings, plan,
                             [&](std::size_t done, std::size_t total) { progress.update(done, total); });
  progress.finish();
  if (!arguments.out.empty()) inspect::save_calibration(arguments.out, run.calibration);
  if (arguments.json) {
    std::cout << inspect::calibration_to_json(run.calibration).dump(2) << "\n";
  } else {
    print_result(run.fit, run.calibration.provenance["height_uncertainty"]);
    if (!arguments.out.empty()) std::printf("calibration written to %s\n", arguments.out.c_str());
  }
}

}  // namespace

void check_z_step_plan(const ZStepPlan& plan, double max_z_mm) {
  const auto fail = [](const std::string& what) { throw ConfigError("z-step calibration: " + what); };
  if (!(plan.from_mm >= 0.5)) fail("the lowest nozzle Z (from) must be at least 0.5 mm above the bed");
  if (!(plan.to_mm >= plan.from_mm + 2.0)) {
    fail("the highest nozzle Z (to, " + gcode::format_fixed(plan.to_mm, 2) +
         " mm) must be at least 2 mm above the lowest (from, " + gcode::format_fixed(plan.from_mm, 2) + " mm)");
  }
  if (plan.to_mm > max_z_mm) {
    fail("the highest nozzle Z (to, " + gcode::format_fixed(plan.to_mm, 2) + " mm) is above the machine's max_z_mm " +
         gcode::format_fixed(max_z_mm, 2));
  }
  if (plan.levels < 3 || plan.levels > 200) fail("levels must be within 3..200, got " + std::to_string(plan.levels));
  if (plan.positions < 1 || plan.positions > 50) {
    fail("positions must be within 1..50, got " + std::to_string(plan.positions));
  }
}

ZStepRun run_z_step_calibration(printer::SerialPort& link, printer::Camera& camera, const PrintJobSettings& settings,
                                const ZStepPlan& plan, const std::function<void(std::size_t, std::size_t)>& progress) {
  check_z_step_plan(plan, settings.machine.max_z_mm);
  const gcode::ScanPlanOptions& scan = settings.injection.plan;
  const gcode::MachineProfile& machine = settings.machine;
  const Eigen::Vector2d bed_centre(0.5 * (machine.bed_min_mm[0] + machine.bed_max_mm[0]),
                                   0.5 * (machine.bed_min_mm[1] + machine.bed_max_mm[1]));
  const Eigen::Vector2d centre =
      plan.at_mm ? *plan.at_mm
                 : Eigen::Vector2d(bed_centre - Eigen::Vector2d(scan.camera_offset_mm[0], scan.camera_offset_mm[1]));
  inspect::InSituScanner scanner = inspect::InSituScanner::from_profile(settings.scanner);
  spdlog::info(
      "z-step calibration: nozzle at ({:.1f}, {:.1f}), {} heights from {:.2f} to {:.2f} mm, {} positions "
      "each; the bed under the camera must be bare",
      centre.x(), centre.y(), plan.levels, plan.to_mm, plan.from_mm, plan.positions);
  const std::vector<inspect::ZStepFrame> frames =
      capture_levels(plan, settings, link, camera, scanner, centre, progress);

  inspect::ZStepFitOptions options;
  options.camera = scanner.triangulator.camera;
  options.mount = scanner.mount;
  options.camera_offset_mm = Eigen::Vector2d(scan.camera_offset_mm[0], scan.camera_offset_mm[1]);
  options.scan_axis = scan.scan_axis;
  options.start_plane = scanner.triangulator.plane;
  options.start_camera_above_nozzle_mm = scan.camera_above_nozzle_mm;
  ZStepRun run{inspect::fit_z_steps(frames, options), {}};
  const inspect::ZStepFit& fit = run.fit;
  if (!fit.converged) spdlog::warn("z-step calibration: the fit did not converge; check the frames");

  inspect::Calibration& calibration = run.calibration;
  calibration.camera = options.camera;
  calibration.laser_plane = fit.plane;
  calibration.camera_above_nozzle_mm = fit.camera_above_nozzle_mm;
  calibration.provenance = {{"tool", "layerscan calibrate z-steps"},
                            {"created", local_time()},
                            {"printer", settings.printer_name},
                            {"profile", settings.profile_name},
                            {"nozzle_xy_mm", {centre.x(), centre.y()}},
                            {"camera_depth_range_mm", {fit.min_depth_mm, fit.max_depth_mm}},
                            {"camera_above_nozzle_sigma_mm", fit.camera_above_nozzle_sigma_mm},
                            {"bed_slope_along_scan", fit.slope_fitted ? nlohmann::json(fit.bed_slope) : nullptr},
                            {"rms_residual_mm", fit.rms_residual_mm},
                            {"level_misfit_mm", fit.level_misfit_mm},
                            {"rows_used", fit.rows_used},
                            {"rows_rejected", fit.rows_rejected},
                            {"converged", fit.converged},
                            {"levels", levels_json(fit)},
                            {"height_uncertainty", uncertainty_json(fit, options.camera)}};
  return run;
}

void add_calibrate_z_steps_subcommand(CLI::App& calibrate) {
  auto arguments = std::make_shared<ZStepArguments>();
  CLI::App* command = calibrate.add_subcommand(
      "z-steps", "Fit the laser sheet and camera height from known nozzle heights over the bare bed (no phantom)");
  command->add_flag("--virtual", arguments->virtual_printer, "Calibrate the virtual printer's head");
  command->add_option("--port", arguments->port, "Serial device of the printer");
  command->add_option("--baud", arguments->baud, "Baud rate (default: the profile's serial.baud)");
  command->add_option("--config", arguments->config,
                      "Printer and scanner profile (default with --virtual: configs/ender3-virtual.json)");
  command->add_option("--camera", arguments->camera, "Camera (overrides the profile's camera.source)");
  command->add_option("--at", arguments->at, "Nozzle X,Y to calibrate at (default: the camera over the bed's centre)");
  command->add_option("--from", arguments->plan.from_mm, "Lowest nozzle Z in mm")->capture_default_str();
  command->add_option("--to", arguments->plan.to_mm, "Highest nozzle Z in mm")->capture_default_str();
  command->add_option("--levels", arguments->plan.levels, "Nozzle heights between them")->capture_default_str();
  command
      ->add_option("--positions", arguments->plan.positions, "Head positions 1 mm apart along the scan axis per height")
      ->capture_default_str();
  command->add_flag("--no-home", arguments->no_home, "Do not send G28 first (the printer is homed)");
  command->add_option("--speedup", arguments->speedup, "Virtual printer: simulated seconds per real second");
  command->add_option("-o,--out", arguments->out, "Write the calibration file");
  command->add_flag("--json", arguments->json, "Print the calibration as JSON on stdout");
  command->callback([arguments] { run_z_steps(*arguments); });
}

}  // namespace layerscan::daemon
