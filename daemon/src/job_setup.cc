#include "layerscan/daemon/job_setup.h"

#include <algorithm>
#include <cstdlib>
#include <ctime>
#include <set>
#include <sstream>
#include <stdexcept>

#include <spdlog/spdlog.h>

#include "layerscan/common/error.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/virtual_printer.h"
#include "layerscan/sim/virtual_scanner.h"
#include "layerscan/sim/virtual_stream_camera.h"

namespace layerscan::daemon {

inspect::DefectOptions defect_options_from_config(const ConfigNode& node) {
  inspect::DefectOptions options;
  struct Field {
    const char* key;
    double* value;
    double min, max;
  };
  const Field fields[] = {
      {"min_depth_mm", &options.min_depth_mm, 0.01, 100},
      {"min_excess_mm", &options.min_excess_mm, 0.01, 100},
      {"min_area_mm2", &options.min_area_mm2, 0, 10000},
      {"outside_margin_mm", &options.outside_margin_mm, 0, 50},
      {"max_shift_mm", &options.max_shift_mm, 0, 50},
      {"min_shift_mm", &options.min_shift_mm, 0.01, 50},
      {"min_ledge_mm", &options.min_ledge_mm, 0.001, 50},
      {"min_ledge_share", &options.min_ledge_share, 0.001, 1},
      {"min_fit_slope", &options.min_fit_slope, 0.01, 100},
      {"max_slope_step_mm", &options.max_slope_step_mm, 0.01, 100},
      {"step_clearance_mm", &options.step_clearance_mm, 0, 10},
      {"drift_threshold_mm", &options.drift_threshold_mm, 0.01, 100},
      {"detached_fraction", &options.detached_fraction, 0.01, 1},
      {"bed_level_mm", &options.bed_level_mm, 0, 10},
      {"under_extrusion_mm", &options.under_extrusion_mm, 0.001, 100},
      {"under_extrusion_window_mm", &options.under_extrusion_window_mm, 0.01, 50},
      {"min_under_extrusion_area_mm2", &options.min_under_extrusion_area_mm2, 0, 10000},
      {"under_extrusion_texture_factor", &options.under_extrusion_texture_factor, 0, 100},
      {"min_thin_depth_mm", &options.min_thin_depth_mm, 0.01, 100},
      {"min_thin_area_mm2", &options.min_thin_area_mm2, 0, 10000},
      {"thin_window_mm", &options.thin_window_mm, 0, 10},
      {"thin_join_mm", &options.thin_join_mm, 0, 20},
      {"min_thin_laid_mm2", &options.min_thin_laid_mm2, 0, 10000},
  };
  std::set<std::string> known;
  for (const Field& field : fields) {
    *field.value = node.number_in_or(field.key, field.min, field.max, *field.value);
    known.insert(field.key);
  }
  if (node.json() != nullptr && node.json()->is_object()) {
    for (const auto& item : node.json()->items()) {
      if (known.count(item.key()) == 0) node.fail(item.key(), "unknown field");
    }
  }
  if (const auto problem = options.check(); !problem.empty()) node.fail("", problem);
  return options;
}

printer::CameraOptions camera_options_from_profile(const ConfigNode& root) {
  const ConfigNode camera = root["camera"];
  printer::CameraOptions options;
  options.width_px = static_cast<int>(camera.integer_in_or("width_px", 8, 20000, options.width_px));
  options.height_px = static_cast<int>(camera.integer_in_or("height_px", 8, 20000, options.height_px));
  options.frame_rate_hz = camera.number_in_or("frame_rate_hz", 0.0, 1000.0, options.frame_rate_hz);
  options.exposure_ms = camera.number_in_or("exposure_ms", 0.0, 10000.0, options.exposure_ms);
  options.stream_latency =
      std::chrono::milliseconds(camera.integer_in_or("stream_latency_ms", 0, 10000, options.stream_latency.count()));
  if (const std::string problem = options.check(); !problem.empty()) camera.fail("", problem);
  return options;
}

std::unique_ptr<printer::Camera> open_profile_camera(const ConfigNode& root, const std::string& spec, int width_px,
                                                     int height_px) {
  printer::CameraOptions options = camera_options_from_profile(root);
  options.width_px = width_px;
  options.height_px = height_px;
  return printer::open_camera(spec.empty() ? root["camera"].string_or("source", "v4l2:/dev/video0") : spec, options);
}

std::vector<std::string> check_profile(const ConfigNode& root) {
  root.mark_read("name");
  root.mark_read("description");
  std::vector<std::string> warnings;
  if (root.has("machine")) {
    const PrintJobSettings settings = PrintJobSettings::from_config(root);  // machine, scan plan, scanner, defects
    warnings = settings.scanner.warnings;
  } else {
    warnings = inspect::scanner_profile_from_config(root).warnings;
    if (root.has("scan_plan")) gcode::ScanPlanOptions::from_config(root["scan_plan"]);
    if (root.has("defects")) defect_options_from_config(root["defects"]);
  }
  root["serial"].integer_in_or("baud", 300, 4000000, 115200);
  camera_options_from_profile(root);
  if (root.has("virtual_printer")) {
    root["virtual_printer"].number_in_or("speedup", 0.001, 1e7, 1.0);
    sim::virtual_firmware_options_from_config(root);
    sim::DepositionOptions::from_config(root);
    sim::VirtualScannerOptions::from_config(root);
    sim::VirtualStreamOptions::from_config(root);
  }
  for (std::string& warning : root.take_unread_keys()) warnings.push_back(std::move(warning));
  return warnings;
}

std::vector<std::string> safe_stop_commands(double max_z_mm) {
  const double lift = std::max(0.0, std::min(10.0, max_z_mm - 1.0));
  return {"M83", "G1 E-2 F2400", "G91",     "G1 Z" + gcode::format_fixed(lift, 1) + " F600",
          "G90", "M104 S0",      "M140 S0", "M107"};
}

void check_and_log_profile(const ConfigNode& root) {
  for (const std::string& warning : check_profile(root)) spdlog::warn("{}", warning);
}

std::string local_time(const char* strftime_format) {
  const std::time_t now = std::time(nullptr);
  std::tm local{};
  localtime_r(&now, &local);
  char text[64];
  std::strftime(text, sizeof text, strftime_format, &local);
  return text;
}

std::filesystem::path data_dir() {
  if (const char* override_dir = std::getenv("LAYERSCAN_DATA_DIR")) return override_dir;
  return LAYERSCAN_DATA_DIR;
}

std::string shipped_profile_path() { return (data_dir() / "configs" / "ender3-virtual.json").string(); }

ConfigNode load_command_profile(const std::string& command, const std::string& config, bool virtual_printer,
                                const std::string& needed_when) {
  if (!config.empty()) return load_config(config);
  if (virtual_printer) return load_config(shipped_profile_path());
  throw ConfigError(command + ": --config PROFILE is required " + needed_when);
}

void apply_scan_schedule(const std::string& spec, gcode::ScanSchedule& schedule, const std::string& option) {
  if (spec == "profile") return;
  gcode::ScanSchedule chosen;
  chosen.every_n_layers = 0;
  chosen.include_last = true;
  try {
    if (spec == "every") {
      chosen.every_n_layers = 1;
    } else if (spec == "budget" || spec.rfind("budget:", 0) == 0) {
      // "budget" (5 % of the print time) or "budget:8%".
      std::string percent = spec == "budget" ? "5" : spec.substr(7);
      if (!percent.empty() && percent.back() == '%') percent.pop_back();
      std::size_t used = 0;
      chosen.overhead_budget = std::stod(percent, &used) / 100.0;
      if (used != percent.size() || !(chosen.overhead_budget > 0 && chosen.overhead_budget <= 10)) {
        throw std::invalid_argument("budget");
      }
    } else if (spec.size() > 2 && spec.compare(spec.size() - 2, 2, "mm") == 0) {
      chosen.every_mm = std::stod(spec.substr(0, spec.size() - 2));
      if (!(chosen.every_mm > 0)) throw std::invalid_argument("height");
    } else if (spec.find(',') != std::string::npos) {
      std::stringstream list(spec);
      for (std::string item; std::getline(list, item, ',');) chosen.layers.push_back(std::stoi(item));
    } else {
      std::size_t used = 0;
      chosen.every_n_layers = std::stoi(spec, &used);
      if (used != spec.size() || chosen.every_n_layers < 1) throw std::invalid_argument("count");
    }
  } catch (const std::logic_error&) {
    std::string message = option;
    message += " ";
    message += spec;
    message +=
        ": expected every, N (every N layers), Hmm (every H mm), a list 0,5,9 or budget[:P%] (the scans add at "
        "most P % of the print time, 5 by default)";
    throw ConfigError(message);
  }
  schedule = chosen;
}

std::string settle_scan_method(gcode::ScanPlanOptions& plan, const printer::Camera& camera) {
  if (plan.method != gcode::ScanMethod::kSweep || camera.streams()) return "";
  plan.method = gcode::ScanMethod::kStepped;
  return camera.describe() + " takes snapshots and does not stream: scanning stepped instead of sweeping";
}

void apply_scan_method(const std::string& spec, gcode::ScanPlanOptions& plan, const std::string& option) {
  if (spec == "profile") return;
  if (spec == "stepped") {
    plan.method = gcode::ScanMethod::kStepped;
  } else if (spec == "sweep") {
    plan.method = gcode::ScanMethod::kSweep;
  } else {
    throw ConfigError(option + " " + spec + ": expected stepped, sweep or profile");
  }
}

}  // namespace layerscan::daemon
