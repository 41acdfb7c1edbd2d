// `layerscan replay`: offline replay of a captured snapshot folder against its reference bed scan.
#include <spdlog/spdlog.h>

#include <iostream>

#include "layerscan/common/error.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/progress_bar.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/inspect/replay.h"

namespace layerscan::daemon {
namespace {

struct ReplayArguments {
  ScanSetupArguments setup;
  std::string out;
  bool trace = false;
  bool json = false;
};

void run(const ReplayArguments& arguments) {
  inspect::ReplayOptions options = make_replay_options(arguments.setup);
  options.keep_overlays = arguments.trace;
  ProgressBar progress("replay");
  options.progress = [&](std::size_t done, std::size_t total) { progress.update(done, total); };
  const inspect::ReplayResult result = inspect::run_replay(options);
  progress.finish();
  inspect::write_replay_outputs(result, options, arguments.out);
  for (const auto& warning : result.warnings) spdlog::warn("{}", warning);

  if (arguments.json) {
    std::cout << inspect::replay_summary(result, options).dump() << "\n";
    return;
  }
  std::printf("%zu frames, %.1f %% of cells measured, %.1f %% occluded (method %s, geometry: %s)\n",
              result.pairing.count, 100.0 * result.heights.valid_fraction(),
              100.0 * result.heights.count(inspect::CellState::Occluded) / result.heights.state.total(),
              inspect::to_string(options.profile.extraction.method).c_str(), options.geometry_source.c_str());
  std::printf("bare bed: median %+.3f mm, robust spread %.3f mm over %d cells away from the object\n",
              result.bed.stats.median, result.bed.stats.spread, result.bed.stats.count);
  const auto levels = result.object_levels();
  if (levels.empty()) std::printf("no flat level above the bed\n");
  for (const auto& level : levels) {
    std::printf("level %7.3f mm  spread %.3f mm  area %7.1f mm2\n", level.height_mm, level.spread_mm,
                level.area_mm2);
  }
  std::printf("outputs in %s (heights.csv, heightmap.png, heightmap_bed.tiff, points.ply, summary.json%s)\n",
              arguments.out.c_str(), arguments.trace ? ", trace/" : "");
}

}  // namespace

void add_replay_command(CLI::App& app) {
  auto arguments = std::make_shared<ReplayArguments>();
  CLI::App* command = app.add_subcommand("replay", "Replay a captured stepped scan against its reference bed scan");
  add_scan_setup_options(*command, arguments->setup);
  command->add_option("--out,-o", arguments->out, "Output folder")->required();
  command->add_flag("--trace", arguments->trace, "Also write per-frame overlays of the traced line (trace/NNNN.png)");
  command->add_flag("--json", arguments->json, "Print the summary as JSON on stdout");
  command->callback([arguments] { run(*arguments); });
}

}  // namespace layerscan::daemon
