// `layerscan calibrate phantom`: fit the triangulation parameters from a scan of a stepped object of known
// heights (the calibration-phantom method). The levels are measured with the profile's geometry, matched to
// the known heights in order, and D and d refitted on their displacements.
#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <iostream>
#include <sstream>

#include "layerscan/common/error.h"
#include "layerscan/daemon/calibrate_phantom.h"
#include "layerscan/daemon/progress_bar.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/phantom_calibration.h"

namespace layerscan::daemon {
namespace {

struct PhantomArguments {
  ScanSetupArguments setup;
  std::string levels;  // "4.69,9.63,14.55"
  std::string out;
  bool json = false;
};

std::vector<double> parse_levels(const std::string& text) {
  std::vector<double> levels;
  std::stringstream stream(text);
  std::string item;
  while (std::getline(stream, item, ',')) {
    try {
      std::size_t used = 0;
      const double value = std::stod(item, &used);
      if (used != item.size() || !(value > 0)) throw std::invalid_argument("not positive");
      levels.push_back(value);
    } catch (const std::exception&) {
      throw ConfigError("--levels: \"" + item + "\" is not a positive height in mm");
    }
  }
  if (levels.size() < 2) throw ConfigError("--levels: give at least two known heights, e.g. 4.69,9.63,14.55");
  std::sort(levels.begin(), levels.end());
  return levels;
}

// The measured levels that stand for the known ones: the `count` largest by area, in height order.
std::vector<inspect::HeightLevel> pick_levels(std::vector<inspect::HeightLevel> found, std::size_t count,
                                              const std::vector<double>& known) {
  if (found.size() < count) {
    std::string list;
    for (const auto& level : found) list += (list.empty() ? "" : ", ") + std::to_string(level.height_mm);
    throw DataError("the scan shows " + std::to_string(found.size()) + " flat level(s) above the bed (" +
                    (list.empty() ? std::string("none") : list) + " mm) but --levels names " +
                    std::to_string(known.size()));
  }
  std::sort(found.begin(), found.end(), [](const auto& a, const auto& b) { return a.area_mm2 > b.area_mm2; });
  found.resize(count);
  std::sort(found.begin(), found.end(), [](const auto& a, const auto& b) { return a.height_mm < b.height_mm; });
  return found;
}

// Heights a calibration states the uncertainty for, in mm above the bed.
constexpr double kStatedHeights_mm[] = {0.5, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0};

// Two standard deviations of a height at each stated level (null with two levels: not determined).
nlohmann::json uncertainty_json(const inspect::PhantomFit& fit) {
  nlohmann::json stated = nlohmann::json::array();
  for (const double height : kStatedHeights_mm) {
    const double sigma = fit.height_sigma_mm(height);
    stated.push_back({{"height_mm", height},
                      {"within_range", fit.covers_height(height)},
                      {"two_sigma_mm", std::isfinite(sigma) ? nlohmann::json(2.0 * sigma) : nlohmann::json()}});
  }
  return stated;
}

void print_uncertainty(const inspect::PhantomFit& fit) {
  if (!fit.residual_checked) {
    std::printf("height uncertainty: not determined with two levels (a third level shows the scatter)\n");
    return;
  }
  std::printf("height uncertainty (2 sigma; each level counted once):\n");
  for (const double height : kStatedHeights_mm) {
    std::printf("  %5.1f mm: +- %.3f mm%s\n", height, 2.0 * fit.height_sigma_mm(height),
                fit.covers_height(height) ? "" : "  (beyond the calibrated levels: extrapolated)");
  }
  spdlog::warn("the phantom calibrates up to {:.2f} mm; heights above it are extrapolated (see the uncertainty)",
               fit.max_known_height_mm);
}

void run(const PhantomArguments& arguments) {
  const std::vector<double> known = parse_levels(arguments.levels);
  inspect::ReplayOptions options = make_replay_options(arguments.setup);
  ProgressBar progress("phantom");
  options.progress = [&](std::size_t done, std::size_t total) { progress.update(done, total); };
  const inspect::ReplayResult result = inspect::run_replay(options);
  progress.finish();
  for (const auto& warning : result.warnings) spdlog::warn("{}", warning);

  // Each level's median displacement over the cells that make it up.
  const auto levels = pick_levels(result.object_levels(), known.size(), known);
  std::vector<inspect::PhantomLevel> observations;
  for (std::size_t i = 0; i < levels.size(); ++i) {
    std::vector<double> displacements;
    for (int step = 0; step < result.heights.steps(); ++step) {
      for (int row = 0; row < result.heights.image_rows(); ++row) {
        const float height = result.heights.height_mm(step, row);
        if (std::isfinite(height) && std::abs(height - levels[i].height_mm) <= options.levels.half_width_mm) {
          displacements.push_back(result.heights.displacement_px(step, row));
        }
      }
    }
    const auto stats = inspect::robust_stats(displacements);
    observations.push_back({known[i], stats.median, stats.count});
  }
  inspect::PhantomFitOptions fit_options;
  fit_options.pixels_per_mm = options.geometry.pixels_per_mm;
  const inspect::PhantomFit fit = inspect::fit_phantom(observations, fit_options);

  inspect::Calibration calibration;
  calibration.reverse_geometry = fit.geometry;
  nlohmann::json residuals = nlohmann::json::array();
  for (std::size_t i = 0; i < fit.levels.size(); ++i) {
    residuals.push_back({{"known_height_mm", fit.levels[i].known_height_mm},
                         {"measured_with_start_geometry_mm", levels[i].height_mm},
                         {"displacement_px", fit.levels[i].displacement_px},
                         {"fitted_height_mm", fit.levels[i].fitted_height_mm},
                         {"residual_mm", fit.levels[i].residual_mm},
                         {"cells", observations[i].sample_count}});
  }
  calibration.provenance = {{"tool", "layerscan calibrate phantom"},
                            {"reference_folder", arguments.setup.reference},
                            {"scan_folder", arguments.setup.scan},
                            {"start_geometry",
                             {{"camera_to_bed_mm", options.geometry.camera_to_bed_mm},
                              {"baseline_mm", options.geometry.baseline_mm},
                              {"pixels_per_mm", options.geometry.pixels_per_mm},
                              {"source", options.geometry_source}}},
                            {"method", inspect::to_string(options.profile.extraction.method)},
                            {"levels", residuals},
                            {"rms_residual_mm", fit.rms_residual_mm},
                            {"residual_checked", fit.residual_checked},
                            {"height_uncertainty", uncertainty_json(fit)}};
  inspect::save_calibration(arguments.out, calibration);

  if (arguments.json) {
    std::cout << inspect::calibration_to_json(calibration).dump() << "\n";
    return;
  }
  std::printf("fitted: D = %.3f mm, d = %.3f mm (k = %.4f px/mm held fixed)\n", fit.geometry.camera_to_bed_mm,
              fit.geometry.baseline_mm, fit.geometry.pixels_per_mm);
  for (std::size_t i = 0; i < fit.levels.size(); ++i) {
    std::printf("level %6.2f mm: measured %7.3f mm before, %7.3f mm after (residual %+.3f mm, %d cells)\n",
                fit.levels[i].known_height_mm, levels[i].height_mm, fit.levels[i].fitted_height_mm,
                fit.levels[i].residual_mm, observations[i].sample_count);
  }
  std::printf("rms residual %.3f mm%s\n", fit.rms_residual_mm,
              fit.residual_checked ? "" : " (two levels: the fit is exact, nothing is checked)");
  print_uncertainty(fit);
  std::printf("calibration written to %s\n", arguments.out.c_str());
}

}  // namespace

void add_calibrate_phantom_subcommand(CLI::App& calibrate) {
  auto arguments = std::make_shared<PhantomArguments>();
  CLI::App* command = calibrate.add_subcommand(
      "phantom", "Fit the triangulation geometry from a scan of a stepped object of known heights");
  add_scan_setup_options(*command, arguments->setup, /*with_calibration=*/false);
  command->add_option("--levels", arguments->levels, "Known heights of the object's levels in mm, e.g. 4.69,9.63,14.55")
      ->required();
  command->add_option("-o,--out", arguments->out, "Calibration file to write")->required();
  command->add_flag("--json", arguments->json, "Print the calibration as JSON");
  command->callback([arguments] { run(*arguments); });
}

}  // namespace layerscan::daemon
