#include "layerscan/daemon/scan_setup.h"

#include <spdlog/spdlog.h>

#include "layerscan/common/error.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/scanner_profile.h"

namespace layerscan::daemon {

void add_scan_setup_options(CLI::App& command, ScanSetupArguments& arguments, bool with_calibration) {
  command.add_option("--reference", arguments.reference, "Folder of the reference scan of the bare bed")->required();
  command.add_option("--scan", arguments.scan, "Folder of the scan to measure")->required();
  command.add_option("--config", arguments.config, "Scanner profile (configs/*.json); default: the study's geometry");
  if (with_calibration) {
    command.add_option("--calibration", arguments.calibration,
                       "Calibration file (from `layerscan calibrate phantom`) replacing the profile's geometry");
  }
  command.add_option("--method", arguments.method, "Line extraction method: seed, centroid or gauss");
  command.add_flag("--allow-count-mismatch", arguments.allow_count_mismatch,
                   "Use the common prefix when the folders hold different numbers of frames");
  command.add_flag("--no-drift", arguments.no_drift, "Do not re-register frames on the bare bed");
  command.add_option("--threads", arguments.threads, "Worker threads (0: one per core)")->check(CLI::NonNegativeNumber);
}

void log_profile_warnings(const inspect::ScannerProfile& profile) {
  for (const std::string& warning : profile.warnings) spdlog::warn("{}", warning);
}

inspect::ReplayOptions make_replay_options(const ScanSetupArguments& arguments) {
  inspect::ReplayOptions options;
  options.reference_folder = arguments.reference;
  options.scan_folder = arguments.scan;
  if (!arguments.config.empty()) options.profile = inspect::load_scanner_profile(arguments.config);
  log_profile_warnings(options.profile);
  options.geometry = options.profile.geometry;
  options.geometry_source =
      arguments.config.empty() ? "built-in defaults (the study's nominal geometry)" : "profile " + arguments.config;
  if (!arguments.calibration.empty()) {
    const inspect::Calibration calibration = inspect::load_calibration(arguments.calibration);
    if (!calibration.reverse_geometry) {
      throw ConfigError(arguments.calibration +
                        ": reverse_geometry: missing (this calibration has no triangulation "
                        "parameters; make one with `layerscan calibrate phantom`)");
    }
    options.geometry = *calibration.reverse_geometry;
    options.geometry_source = "calibration " + arguments.calibration;
  }
  if (!arguments.method.empty()) {
    const auto method = inspect::parse_line_method(arguments.method);
    if (!method) throw ConfigError("--method: unknown method \"" + arguments.method + "\" (seed, centroid, gauss)");
    options.profile.extraction.method = *method;
  }
  if (arguments.no_drift) options.profile.drift.enabled = false;
  options.allow_count_mismatch = arguments.allow_count_mismatch;
  options.threads = arguments.threads;
  return options;
}

}  // namespace layerscan::daemon
