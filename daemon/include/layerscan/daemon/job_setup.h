// Pieces shared by the commands that set up a print job: `print`, `demo` and `serve`.
#pragma once

#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/gcode/scan_plan.h"
#include "layerscan/inspect/deviation.h"
#include "layerscan/printer/camera.h"

namespace layerscan::daemon {

// The checkout's folder with configs/, daemon/demo/ and daemon/web/ (the LAYERSCAN_DATA_DIR environment
// variable overrides the one compiled in).
std::filesystem::path data_dir();
// The shipped profile, configs/ender3-virtual.json under data_dir(): the virtual printer's, and what `inject` uses
// when no profile is given.
std::string shipped_profile_path();
// The profile a command runs with, loaded: `config` (its --config), else with --virtual the shipped one. Throws
// ConfigError "COMMAND: --config PROFILE is required NEEDED_WHEN" when there is neither.
ConfigNode load_command_profile(const std::string& command, const std::string& config, bool virtual_printer,
                                const std::string& needed_when = "with a real printer");

// Which layers to scan: "every", "N" (every N layers), "Hmm" (every H mm of height), "0,5,9" (these layers), or
// "profile" (leave the profile's schedule). Throws ConfigError naming `option` for anything else.
void apply_scan_schedule(const std::string& spec, gcode::ScanSchedule& schedule, const std::string& option = "--scan");

// How to scan: "stepped", "sweep", or "profile" (the profile's scan_plan.method). Throws ConfigError naming `option`.
void apply_scan_method(const std::string& spec, gcode::ScanPlanOptions& plan, const std::string& option = "--method");

// Sweeps need a camera that streams: with one that does not (HTTP snapshots, folders) the plan is stepped from
// the start, rather than every block swept and re-run. Returns what was decided ("" when nothing changed).
std::string settle_scan_method(gcode::ScanPlanOptions& plan, const printer::Camera& camera);

// The camera's options from a profile's "camera" section: width_px, height_px and, for streaming cameras,
// frame_rate_hz (0: measured), exposure_ms (0: unknown) and stream_latency_ms (HTTP streams; see CameraOptions).
// Throws ConfigError naming the file, the field and its range.
printer::CameraOptions camera_options_from_profile(const ConfigNode& root);
// The camera of a real printer: `spec` (a command line's --camera) or the profile's camera.source (default
// v4l2:/dev/video0), at the scanner's frame size. Throws CameraError/ConfigError naming the source or field.
std::unique_ptr<printer::Camera> open_profile_camera(const ConfigNode& root, const std::string& spec, int width_px,
                                                     int height_px);

// Defect thresholds from a profile's "defects" section (or a --defects-config file): every DefectOptions field
// is optional and range-checked; an unknown field is refused (a typo would silently keep the default).
// Throws ConfigError naming the file and field.
inspect::DefectOptions defect_options_from_config(const ConfigNode& node);

// Reads every section of a profile the way the commands that use it do (machine, scan plan, scanner, defects,
// inspection, serial, virtual printer), so a bad value fails at start-up and not at the first job, and returns a
// warning for every key no reader asked for, naming file and field. Throws ConfigError for a bad value.
std::vector<std::string> check_profile(const ConfigNode& root);
// check_profile, with its warnings logged once.
void check_and_log_profile(const ConfigNode& root);

// What a stopped or failed print sends to leave the printer safe: a small retraction, the nozzle lifted off the
// part (10 mm, less under a low ceiling), heaters and part fan off.
std::vector<std::string> safe_stop_commands(double max_z_mm);

// The local time now, formatted with strftime: "%Y-%m-%dT%H:%M:%S%z" (ISO 8601) for reports, "%Y%m%d-%H%M%S" for
// job folder names.
std::string local_time(const char* strftime_format = "%Y-%m-%dT%H:%M:%S%z");

}  // namespace layerscan::daemon
