// Where is the model on the bed? Registration of a model's footprint onto what the printer was told to print
// (the first layers' extrusion segments from the G-code), or of its expected heights onto a measured height map.
//
//   ToolpathRegistration fit = register_model_to_toolpaths(model, first_layer_segments, {});
//   if (fit.model_mismatch) warn(fit.brief());          // "model does not match the G-code"
//   else model.place({fit.centre_mm.x(), fit.centre_mm.y(), 0.0}, fit.rotation_deg);
//
// The result is in Model::place terms: the bed position of the model's bounding-box centre and the rotation
// about it. The footprint is taken from the model as it is placed when called, which must be unrotated (as
// loaded, or placed with rotation 0 anywhere); DataError otherwise.
#pragma once

#include <Eigen/Core>
#include <array>
#include <string>
#include <vector>

#include "layerscan/inspect/height_map.h"
#include "layerscan/inspect/model.h"

namespace layerscan::inspect {

struct ToolpathRegistrationOptions {
  double cell_mm = 0.1;                // raster of the distance fields
  double first_layer_height_mm = 0.2;  // the footprint is the model's slice at half this height ...
  double toolpath_top_mm = 0.0;        // ... united with its slices up to this height (the top of the layers
                                       // passed; 0: the first layer only)
  double search_mm = 6.0;              // translation search around the segments' bounding-box centre
  bool search_rotation = false;        // also search the rotation about Z (coarse to fine over a full turn)
  double coarse_rotation_step_deg = 5.0;
  double inside_tolerance_mm = 0.5;    // a segment point this close to the footprint counts as inside
  double covered_tolerance_mm = 0.75;  // an outline point this close to an extrusion counts as covered
  double min_score = 0.8;              // below: model_mismatch
  double clip_mm = 3.0;                // distances beyond this count as this (a skirt, a stray line)

  std::string check() const;
};

struct ToolpathRegistration {
  bool valid = false;               // false: nothing to register (no segments or an empty footprint)
  Eigen::Vector2d centre_mm{0, 0};  // Model::place centre (x, y)
  double rotation_deg = 0.0;
  double inside_fraction = 0.0;   // share of the segments' length inside the placed footprint
  double covered_fraction = 0.0;  // share of the footprint's outline that an extrusion runs along
  double score = 0.0;             // min(inside, covered)
  double mean_distance_mm = 0.0;  // final cost: mean clipped distances, both directions
  bool model_mismatch = true;     // score < min_score: the model does not match the G-code
  Eigen::Vector2d initial_centre_mm{0, 0};
  int evaluations = 0;
  std::string message;  // why invalid, or what the mismatch looks like

  std::string brief() const;
};

// `segments`: extrusion moves [from, to] in bed mm (leave out skirt and brim when the G-code marks them).
ToolpathRegistration register_model_to_toolpaths(const Model& model,
                                                 const std::vector<std::array<Eigen::Vector2d, 2>>& segments,
                                                 const ToolpathRegistrationOptions& options = {});

struct HeightRegistrationOptions {
  double model_cell_mm = 0.25;  // resolution of the model's expected height map (bilinear between cells)
  double z_printed_mm = 1e9;    // the model printed up to this height (default: all of it)
  double search_mm = 6.0;       // translation search around the initial guess
  bool search_rotation = false;
  double coarse_rotation_step_deg = 10.0;
  double agreement_tolerance_mm = 0.5;  // a measured cell within this of the expected height agrees
  double min_score = 0.8;               // below: model_mismatch
  double clip_mm = 2.0;                 // |measured - expected| beyond this counts as this
  int max_cells = 40000;                // measured cells used per evaluation (evenly subsampled)

  std::string check() const;
};

struct HeightRegistration {
  bool valid = false;
  Eigen::Vector2d centre_mm{0, 0};  // Model::place centre (x, y); the model's bottom on the bed
  double rotation_deg = 0.0;
  double agreement = 0.0;               // share of measured cells on the model and its 3 mm margin that agree
  double object_agreement = 0.0;        // the same over cells where the model has material
  double score = 0.0;                   // min(agreement, object_agreement)
  double mean_abs_difference_mm = 0.0;  // clipped, over all measured cells used
  bool model_mismatch = true;
  Eigen::Vector2d initial_centre_mm{0, 0};
  int evaluations = 0;
  std::string message;

  std::string brief() const;
};

// Placement maximising the agreement of the model's expected heights with `measured` (NaN cells ignored).
// The initial guess puts the model's centroid of material on the centroid of measured cells that stand out of
// the bed.
HeightRegistration register_model_to_heights(const Model& model, const BedHeightMap& measured,
                                             const HeightRegistrationOptions& options = {});

}  // namespace layerscan::inspect
