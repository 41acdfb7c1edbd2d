// `layerscan inject`: plans and injects the scan blocks, proves the result neutral, then writes it atomically.
#include "layerscan/daemon/inject_command.h"

#include <spdlog/spdlog.h>

#include <cstdio>
#include <memory>
#include <string>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/gcode/klipper_blocks.h"
#include "layerscan/gcode/time_estimate.h"

namespace layerscan::daemon {
namespace {

struct InjectArguments {
  std::string input;
  std::string output;
  std::string config;
  std::string scan = "profile";
  std::string method = "profile";
  bool estimate = false;
  bool klipper = false;
};

void run(const InjectArguments& arguments) {
  // Without --config, the shipped profile: what a slicer's post-processing script gets must be the tuned default
  // (sweeps within the time budget), not the parser's fallbacks for a profile that leaves keys out.
  const std::string config = arguments.config.empty() ? shipped_profile_path() : arguments.config;
  const ConfigNode root = load_config(config);
  check_and_log_profile(root);
  const gcode::MachineProfile profile = gcode::MachineProfile::from_config(root["machine"]);
  gcode::InjectionOptions options;
  options.plan = gcode::ScanPlanOptions::from_config(root["scan_plan"]);
  apply_scan_schedule(arguments.scan, options.plan.schedule);
  apply_scan_method(arguments.method, options.plan);
  if (arguments.klipper && options.plan.method != gcode::ScanMethod::kStepped) {
    if (arguments.method != "profile") throw ConfigError("inject --klipper: the Moonraker agent runs stepped scans");
    spdlog::info("inject --klipper: stepped scans (the Moonraker agent captures a frame per step)");
    options.plan.method = gcode::ScanMethod::kStepped;
  }
  const std::string text = read_file(arguments.input);
  gcode::InjectionResult result;
  try {
    result = gcode::inject_scans(text, profile, options);
  } catch (const GcodeError& error) {
    throw GcodeError(arguments.input + ": " + error.what());
  }
  for (const gcode::Warning& warning : result.analysis.warnings) {
    if (warning.kind == gcode::Warning::Kind::kMalformed || warning.kind == gcode::Warning::Kind::kUnsupported) {
      spdlog::warn("{}:{}: {}", arguments.input, warning.line, warning.message);
    }
  }
  if (result.analysis.warning_count > result.analysis.warnings.size()) {
    spdlog::warn("{}: {} more warnings not shown", arguments.input,
                 result.analysis.warning_count - result.analysis.warnings.size());
  }
  for (const std::string& skipped : result.skipped) spdlog::info("{}", skipped);
  const gcode::NeutralityReport report = gcode::verify_injection(text, result.output, profile, options.plan);
  if (!report.neutral) {
    // Never write a block the model cannot prove harmless.
    throw GcodeError(arguments.input + ": internal check failed, nothing written: " + report.problems.front());
  }

  const bool write = !arguments.estimate || !arguments.output.empty();
  const std::string destination = arguments.output.empty() ? arguments.input : arguments.output;
  if (arguments.estimate) {
    const gcode::TimeEstimate before = gcode::estimate_print_time(text, profile, options.plan.snapshot_time_s);
    const gcode::TimeEstimate after = gcode::estimate_print_time(result.output, profile, options.plan.snapshot_time_s);
    std::printf("%-32s %7s %6s %12s %12s %9s\n", "file", "layers", "scans", "print", "scan", "overhead");
    std::printf("%-32s %7zu %6zu %12s %12s %8.1f%%\n", arguments.input.substr(arguments.input.rfind('/') + 1).c_str(),
                result.analysis.layers.size(), result.scans.size(), gcode::format_duration(before.total_s).c_str(),
                gcode::format_duration(after.scan_s).c_str(),
                before.total_s > 0 ? 100.0 * after.scan_s / before.total_s : 0.0);
    if (result.budget) {
      std::printf("%s\n", result.budget->summary().c_str());
      std::printf("scanned layers:");
      for (const gcode::BudgetedLayer& layer : result.budget->layers) {
        std::printf(" %d (%s)", layer.layer_index, std::string(gcode::to_string(layer.reason)).c_str());
      }
      std::printf("\n");
    }
  }
  if (write) {
    write_file_atomically(destination, arguments.klipper
                                           ? gcode::klipper_injected(result.output, options.plan.snapshot_time_s)
                                           : result.output);
    spdlog::info("{}: {}; neutral ({} blocks, {} snapshots, {} passes); wrote {}", arguments.input, result.summary(),
                 report.block_count, report.snapshot_count, report.pass_count, destination);
  }
}

}  // namespace

void add_inject_command(CLI::App& app) {
  auto arguments = std::make_shared<InjectArguments>();
  CLI::App* command = app.add_subcommand(
      "inject",
      "Insert laser-scan moves between layers of a G-code file (in place when only a path is given, so it works "
      "as a PrusaSlicer post-processing script)");
  command->add_option("input", arguments->input, "G-code file to inject")->required()->check(CLI::ExistingFile);
  command->add_option("-o,--output", arguments->output, "Write here instead of editing the input in place");
  command
      ->add_option("--config", arguments->config,
                   "Profile with \"machine\" and \"scan_plan\" sections (default: the shipped "
                   "configs/ender3-virtual.json, an Ender-3 with sweeps within a 5 % time budget)")
      ->check(CLI::ExistingFile);
  command->add_option("--scan", arguments->scan,
                      "Which layers to scan: every, N (every N layers), Hmm (every H mm), 0,5,9, budget[:P%] (the "
                      "scans add at most P % of the print time; 5 by default), or profile");
  command->add_option("--method", arguments->method,
                      "stepped (a snapshot per step), sweep (continuous passes, a streaming camera) or profile");
  command->add_flag("--estimate", arguments->estimate,
                    "Print layers, scans, print time, scan time and overhead; writes nothing unless -o is given");
  command->add_flag("--klipper", arguments->klipper,
                    "Blocks for Klipper's injected mode: markers as layerscan.cfg's macro calls, a dwell per frame "
                    "(integrations/klipper/README.md); stepped scans");
  command->callback([arguments] { run(*arguments); });
}

}  // namespace layerscan::daemon
