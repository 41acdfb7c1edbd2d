// Placing the model on the bed and checking it against the print (model_placement.h).
#include "model_placement.h"

#include <algorithm>
#include <array>
#include <cctype>
#include <cmath>
#include <vector>

#include "layerscan/common/error.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/inspect/model_registration.h"

namespace layerscan::daemon {
namespace {

// The first layers' extrusion, skirts and brims left out: what the model's footprint is registered onto.
std::vector<std::array<Eigen::Vector2d, 2>> footprint_segments(const gcode::PrintAnalysis& analysis,
                                                               std::size_t layers) {
  std::vector<std::array<Eigen::Vector2d, 2>> segments;
  for (std::size_t l = 0; l < layers; ++l) {
    const gcode::Layer& layer = analysis.layers[l];
    for (std::size_t i = layer.segment_begin; i < layer.segment_end && i < analysis.segments.size(); ++i) {
      const gcode::Segment& segment = analysis.segments[i];
      std::string feature = analysis.feature_names[segment.feature];
      std::transform(feature.begin(), feature.end(), feature.begin(), [](unsigned char c) { return std::tolower(c); });
      if (feature.find("skirt") != std::string::npos || feature.find("brim") != std::string::npos) continue;
      segments.push_back(
          {Eigen::Vector2d(segment.from[0], segment.from[1]), Eigen::Vector2d(segment.to[0], segment.to[1])});
    }
  }
  return segments;
}

ModelPlacement register_to_toolpaths(const inspect::Model& model, const gcode::PrintAnalysis& analysis,
                                     const PrintJobSettings& settings) {
  const std::size_t layers = std::min<std::size_t>(2, analysis.layers.size());
  inspect::ToolpathRegistrationOptions options;
  options.first_layer_height_mm = analysis.layers.front().height_mm > 0 ? analysis.layers.front().height_mm : 0.2;
  options.toolpath_top_mm = analysis.layers[layers - 1].z_mm;
  const inspect::ToolpathRegistration fit =
      inspect::register_model_to_toolpaths(model, footprint_segments(analysis, layers), options);
  if (!fit.valid || fit.model_mismatch) {
    throw DataError("model does not match the G-code: " + fit.brief() + " (" + settings.model_file.string() + " vs " +
                    settings.gcode_file.string() + "); give --placement X,Y[,ROT] if it is placed on purpose");
  }
  return {Eigen::Vector3d(fit.centre_mm.x(), fit.centre_mm.y(), fit.rotation_deg),
          "registered to the first layers' toolpaths (score " + gcode::format_fixed(fit.score, 2) + ")"};
}

// Why the placed model does not match the print ("" when it does): a model that does not would flag every layer.
std::string mismatch(const inspect::Model& model, const gcode::PrintAnalysis& analysis) {
  const gcode::BedBox& box = analysis.print_bbox;
  const Eigen::Vector3d low = model.placed_min_mm();
  const Eigen::Vector3d high = model.placed_max_mm();
  const double height = high.z() - low.z();
  const double tolerance = std::max(1.0, 2.0 * analysis.layers.back().height_mm);
  if (std::abs(height - analysis.top_z_mm) > tolerance) {
    return "the model is " + gcode::format_fixed(height, 2) + " mm tall, the G-code prints " +
           gcode::format_fixed(analysis.top_z_mm, 2) + " mm";
  }
  if (low.x() < box.min_x - 2.0 || low.y() < box.min_y - 2.0 || high.x() > box.max_x + 2.0 ||
      high.y() > box.max_y + 2.0) {
    return "the placed model (" + gcode::format_fixed(high.x() - low.x(), 1) + " x " +
           gcode::format_fixed(high.y() - low.y(), 1) + " mm) reaches beyond the printed area (" +
           gcode::format_fixed(box.max_x - box.min_x, 1) + " x " + gcode::format_fixed(box.max_y - box.min_y, 1) +
           " mm)";
  }
  return "";
}

}  // namespace

ModelPlacement place_model(inspect::Model& model, const gcode::PrintAnalysis& analysis,
                           const PrintJobSettings& settings) {
  if (analysis.layers.empty()) throw GcodeError(settings.gcode_file.string() + ": no layers to print");
  const ModelPlacement placed = settings.placement ? ModelPlacement{*settings.placement, "explicit"}
                                                   : register_to_toolpaths(model, analysis, settings);
  model.place(Eigen::Vector3d(placed.placement.x(), placed.placement.y(), 0.0), placed.placement.z());
  if (const std::string problem = mismatch(model, analysis); !problem.empty()) {
    throw DataError("model does not match the G-code: " + problem + " (" + settings.model_file.string() + " vs " +
                    settings.gcode_file.string() + ")");
  }
  return placed;
}

}  // namespace layerscan::daemon
