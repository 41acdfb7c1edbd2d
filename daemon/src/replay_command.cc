// `layerscan replay`: offline replay of a captured snapshot folder against its reference bed scan; with
// --model, the scan is also checked against the part's STL (report.json, report.html, layers/0000/).
#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <ctime>
#include <iostream>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <sstream>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/commands.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/progress_bar.h"
#include "layerscan/daemon/scan_setup.h"
#include "layerscan/inspect/deviation.h"
#include "layerscan/inspect/job_report.h"
#include "layerscan/inspect/layer_inspector.h"
#include "layerscan/inspect/model.h"
#include "layerscan/inspect/model_registration.h"
#include "layerscan/inspect/replay.h"

namespace layerscan::daemon {
namespace {

struct ReplayArguments {
  ScanSetupArguments setup;
  std::string out;
  bool trace = false;
  bool json = false;
  std::string model;           // STL to check the scan against
  std::string placement;       // "X,Y[,ROT]": where the model's bounding-box centre stands; empty: registered
  std::string defects_config;  // JSON with DefectOptions fields (top level or under "defects")
  bool search_rotation = false;
  std::size_t max_triangles = inspect::ModelLoadOptions{}.max_triangles;
};

// Defect thresholds from a JSON file (top level or under "defects"), as in a profile.
inspect::DefectOptions load_defect_options(const std::string& file) {
  const ConfigNode root = load_config(file);
  return defect_options_from_config(root.has("defects") ? root["defects"] : root);
}

// "X,Y" or "X,Y,ROT" in mm / degrees.
Eigen::Vector3d parse_placement(const std::string& text) {
  std::vector<double> values;
  std::stringstream stream(text);
  std::string item;
  while (std::getline(stream, item, ',')) {
    std::size_t used = 0;
    double value = 0.0;
    try {
      value = std::stod(item, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (used == 0 || item.find_first_not_of(" \t", used) != std::string::npos || !std::isfinite(value)) {
      std::string message = "--placement ";
      message += text;
      message += ": expected X,Y[,ROT] in mm and degrees";
      throw ConfigError(message);
    }
    values.push_back(value);
  }
  if (values.size() != 2 && values.size() != 3) {
    std::string message = "--placement ";
    message += text;
    message += ": expected X,Y[,ROT] in mm and degrees";
    throw ConfigError(message);
  }
  return {values[0], values[1], values.size() == 3 ? values[2] : 0.0};
}

std::string local_time_iso() {
  const std::time_t now = std::chrono::system_clock::to_time_t(std::chrono::system_clock::now());
  std::tm local{};
  localtime_r(&now, &local);
  char text[32];
  std::strftime(text, sizeof(text), "%Y-%m-%dT%H:%M:%S", &local);
  return text;
}

// The scan against the model, computed but not yet written: the job report's one layer and its header.
struct ModelCheck {
  inspect::LayerComparison comparison;
  std::string placement_text;
  inspect::LayerResult layer;
  inspect::JobInfo info;
};

// The inputs of the model check, read before the replay runs so that bad ones fail fast and write nothing.
struct ModelInputs {
  inspect::Model model;
  inspect::DefectOptions defect_options;
  std::optional<Eigen::Vector3d> placement;  // x, y, rotation
};

ModelInputs read_model_inputs(const ReplayArguments& arguments) {
  inspect::ModelLoadOptions load_options;
  load_options.max_triangles = arguments.max_triangles;
  ModelInputs inputs{inspect::Model::load_stl(arguments.model, load_options), {}, std::nullopt};
  for (const auto& warning : inputs.model.report().warnings) spdlog::warn("{}: {}", arguments.model, warning);
  if (!arguments.defects_config.empty()) inputs.defect_options = load_defect_options(arguments.defects_config);
  if (!arguments.placement.empty()) inputs.placement = parse_placement(arguments.placement);
  return inputs;
}

// The scan against the model: registration (or the given placement), expected heights of the whole part on the
// scan's grid and the comparison. Writes nothing, so a failure here leaves no replay output behind.
ModelCheck check_against_model(const inspect::ReplayResult& result, const inspect::ReplayOptions& options,
                               const ReplayArguments& arguments, ModelInputs& inputs) {
  inspect::Model& model = inputs.model;
  const inspect::DefectOptions& defect_options = inputs.defect_options;

  // Every cell column must see a frame: cells at least one scan step wide.
  const double cell_mm = std::max(result.bed_grid.cell_mm, options.profile.step_mm);
  const inspect::BedHeightMap grid_map = cell_mm == result.bed_grid.cell_mm
                                             ? result.bed_grid
                                             : inspect::BedHeightMap::from_points(result.points_mm, cell_mm);
  if (grid_map.height_mm.empty()) throw DataError("replay --model: the scan measured no point to compare");

  inspect::LayerResult layer;
  inspect::JobInfo info;
  Eigen::Vector3d placement;
  if (inputs.placement) {
    placement = *inputs.placement;
    info.placement_source = "explicit";
  } else {
    inspect::HeightRegistrationOptions registration_options;
    registration_options.search_rotation = arguments.search_rotation;
    // On the replay's own fine grid: its cells hold the points of one frame each, so edges are not smeared.
    const inspect::HeightRegistration fit =
        inspect::register_model_to_heights(model, result.bed_grid, registration_options);
    if (!fit.valid) {
      std::string message = arguments.model;
      message += ": cannot place the model on the scan: ";
      message += fit.message;
      message += " (give --placement X,Y[,ROT])";
      throw DataError(message);
    }
    placement = {fit.centre_mm.x(), fit.centre_mm.y(), fit.rotation_deg};
    info.placement_source = "registered to the scan";
    layer.notes.push_back(fit.brief());
    if (fit.model_mismatch) spdlog::warn("{}: {}", arguments.model, fit.message);
  }
  model.place({placement.x(), placement.y(), 0.0}, placement.z());
  const double top_mm = model.placed_max_mm().z();

  layer.id = ScanLayer::layer(0);
  layer.z_mm = top_mm;
  layer.scanned = true;
  layer.frames = static_cast<int>(result.pairing.count);
  const inspect::MeasuredSurface measured{{grid_map.origin_mm, grid_map.cell_mm}, grid_map.height_mm, {}};
  // The cells along the part's vertical walls are not judged, and along the scan (the frames step along X) those
  // within a step of one either.
  const int scan_band_cells = static_cast<int>(std::lround(options.profile.step_mm / grid_map.cell_mm));
  const inspect::ExpectedLayer expected = inspect::expected_from_heights(
      model.expected_heights(grid_map.origin_mm, grid_map.cell_mm, grid_map.height_mm.cols, grid_map.height_mm.rows,
                             top_mm + 1.0),
      defect_options.min_depth_mm, scan_band_cells, BedAxis::kX);
  inspect::LayerInspectorOptions inspector_options;
  inspector_options.defects = defect_options;
  inspect::LayerInspector(inspector_options).inspect(measured, expected, layer);
  {
    std::string note = std::to_string(cv::countNonZero(layer.not_judged));
    note += " cells along vertical walls are not judged (a ";
    std::ostringstream cell;
    cell << cell_mm;
    note += cell.str();
    note += " mm cell there mixes the top and what lies below";
    if (scan_band_cells > 0) note += "; along the scan, a wall is placed only to within a step";
    note += ")";
    layer.notes.push_back(note);
  }
  for (const auto& warning : result.warnings) layer.notes.push_back(warning);

  info.job = std::filesystem::path(options.scan_folder).filename().string();
  if (info.job.empty()) info.job = options.scan_folder.string();
  info.model_file = arguments.model;
  info.model_summary = model.report().brief();
  info.model_placement_mm = {placement.x(), placement.y(), 0.0};
  info.model_rotation_deg = placement.z();
  info.profile = options.profile.source.empty() ? options.profile.name : options.profile.source;
  info.camera = std::to_string(result.frame_size.width);
  info.camera += "x";
  info.camera += std::to_string(result.frame_size.height);
  info.camera += " frames, geometry: ";
  info.camera += options.geometry_source;
  info.printer = "offline replay of ";
  info.printer += options.scan_folder.string();
  info.started_at = local_time_iso();
  info.layer_count = 1;

  ModelCheck check;
  check.comparison = layer.comparison;
  std::ostringstream text;
  text.setf(std::ios::fixed);
  text.precision(2);
  text << "(" << placement.x() << ", " << placement.y() << ") mm, rotation " << placement.z() << " deg ("
       << info.placement_source << ")";
  check.placement_text = text.str();
  check.layer = std::move(layer);
  check.info = std::move(info);
  return check;
}

// report.json, report.html, layers/0000/ and surface.ply of the model check in `out`.
void write_model_report(const ModelCheck& check, const inspect::ReplayResult& result,
                        const ReplayArguments& arguments) {
  inspect::JobReportOptions report_options;
  report_options.surface_file = "surface.ply";  // points.ply is the replay's point cloud
  inspect::JobReportWriter writer(arguments.out, check.info, report_options);
  writer.add_layer(check.layer);
  inspect::JobSummary summary;
  summary.state = "finished";
  summary.message = "offline replay checked against the model";
  summary.print_time_s = result.timings.wall_s;
  summary.layers_printed = 1;
  writer.finish(summary);
}

void run(const ReplayArguments& arguments) {
  inspect::ReplayOptions options = make_replay_options(arguments.setup);
  std::optional<ModelInputs> model_inputs;
  if (!arguments.model.empty()) model_inputs.emplace(read_model_inputs(arguments));
  options.keep_overlays = arguments.trace;
  ProgressBar progress("replay");
  options.progress = [&](std::size_t done, std::size_t total) { progress.update(done, total); };
  const inspect::ReplayResult result = inspect::run_replay(options);
  progress.finish();
  // Everything that can fail on the input runs before the first file is written: a failed replay writes nothing.
  std::optional<ModelCheck> model_check;
  if (model_inputs) model_check = check_against_model(result, options, arguments, *model_inputs);
  inspect::write_replay_outputs(result, options, arguments.out);
  if (model_check) write_model_report(*model_check, result, arguments);
  for (const auto& warning : result.warnings) spdlog::warn("{}", warning);

  if (arguments.json) {
    nlohmann::json summary = inspect::replay_summary(result, options);
    if (model_check) {
      summary["model_check"] = {{"report", "report.json"},
                                {"placement", model_check->placement_text},
                                {"coverage", model_check->comparison.coverage},
                                {"defects", model_check->comparison.defects.size()}};
    }
    std::cout << summary.dump() << "\n";
    return;
  }
  std::printf("%zu frames, %.1f %% of cells measured, %.1f %% occluded (method %s, geometry: %s)\n",
              result.pairing.count, 100.0 * result.heights.valid_fraction(),
              100.0 * result.heights.count(inspect::CellState::kOccluded) / result.heights.state.total(),
              inspect::to_string(options.profile.extraction.method).c_str(), options.geometry_source.c_str());
  std::printf("bare bed: median %+.3f mm, robust spread %.3f mm over %d cells away from the object\n",
              result.bed.stats.median, result.bed.stats.spread, result.bed.stats.count);
  const auto levels = result.object_levels();
  if (levels.empty()) std::printf("no flat level above the bed\n");
  for (const auto& level : levels) {
    std::printf("level %7.3f mm  spread %.3f mm  area %7.1f mm2\n", level.height_mm, level.spread_mm, level.area_mm2);
  }
  if (model_check) {
    const auto& comparison = model_check->comparison;
    std::printf("model %s: coverage %.1f %%, median deviation %+.3f mm, %zu defect(s)\n",
                model_check->placement_text.c_str(), 100.0 * comparison.coverage, comparison.median_deviation_mm,
                comparison.defects.size());
    for (const auto& defect : comparison.defects) {
      std::printf("  %-16s at (%.1f, %.1f) mm, %.1f mm2, max deviation %+.2f mm\n",
                  inspect::to_string(defect.type).c_str(), defect.centroid_mm.x(), defect.centroid_mm.y(),
                  defect.area_mm2, defect.max_deviation_mm);
    }
  }
  std::printf("outputs in %s (heights.csv, heightmap.png, heightmap_bed.tiff, points.ply, summary.json%s%s)\n",
              arguments.out.c_str(), arguments.trace ? ", trace/" : "",
              model_check ? ", report.json, report.html, layers/, surface.ply" : "");
}

}  // namespace

void add_replay_command(CLI::App& app) {
  auto arguments = std::make_shared<ReplayArguments>();
  CLI::App* command = app.add_subcommand("replay", "Replay a captured stepped scan against its reference bed scan");
  add_scan_setup_options(*command, arguments->setup);
  command->add_option("--out,-o", arguments->out, "Output folder")->required();
  command->add_flag("--trace", arguments->trace, "Also write per-frame overlays of the traced line (trace/NNNN.png)");
  command->add_flag("--json", arguments->json, "Print the summary as JSON on stdout");
  CLI::Option* model = command->add_option("--model", arguments->model,
                                           "STL of the scanned part: compare the scan with it (report.html)");
  command
      ->add_option("--placement", arguments->placement,
                   "X,Y[,ROT]: the model's bounding-box centre on the scan (mm) and rotation (deg); default: "
                   "registered to the scan")
      ->needs(model);
  command->add_option("--defects-config", arguments->defects_config, "JSON file of defect thresholds")->needs(model);
  command->add_flag("--search-rotation", arguments->search_rotation, "Let the registration also search the rotation")
      ->needs(model);
  command
      ->add_option("--max-triangles", arguments->max_triangles,
                   "Refuse a model with more triangles (default " + std::to_string(arguments->max_triangles) + ")")
      ->check(CLI::PositiveNumber)
      ->needs(model);
  command->callback([arguments] { run(*arguments); });
}

}  // namespace layerscan::daemon
