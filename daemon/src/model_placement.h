// Where the model stands on the bed for a print: given on the command line, or registered onto the first layers'
// extrusion; either way checked against what the G-code prints.
#pragma once

#include <Eigen/Core>
#include <string>

#include "layerscan/gcode/toolpath.h"
#include "layerscan/inspect/model.h"

namespace layerscan::daemon {

struct PrintJobSettings;

struct ModelPlacement {
  Eigen::Vector3d placement{0, 0, 0};  // the bounding-box centre's x, y, and the rotation in degrees
  std::string source;                  // "explicit", "registered to the first layers' toolpaths (score 0.93)"
};

// Places `model` (settings.placement, else registered to `analysis`, the original file's, with its segments)
// and checks that it matches the print. Throws GcodeError (no layers) or DataError ("model does not match the
// G-code: ...").
ModelPlacement place_model(inspect::Model& model, const gcode::PrintAnalysis& analysis,
                           const PrintJobSettings& settings);

}  // namespace layerscan::daemon
