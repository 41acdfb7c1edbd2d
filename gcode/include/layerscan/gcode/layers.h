// Layer detection: from slicer markers, or from geometry when a host stripped the comments.
//
// Markers: PrusaSlicer/SuperSlicer/Orca (`;LAYER_CHANGE`, `;Z:`, `;HEIGHT:`), Cura (`;LAYER_COUNT:`, `;LAYER:n`,
// negative raft layers), Simplify3D (`; layer n, Z = z`), Bambu/Orca-BBL (`; CHANGE_LAYER`, `; Z_HEIGHT:`,
// `; LAYER_HEIGHT:`), Klipper (`SET_PRINT_STATS_INFO CURRENT_LAYER=n`). Only comment-only lines count, so a
// marker-like text in a command's comment is not a layer. The first dialect that starts a layer is used.
//
// Geometry: a new layer when extrusion (an extruding move with XY motion) happens at a Z at least
// `min_layer_height_mm` above the current layer; travel lifts and z-hops never extrude, so they are not layers.
// Extrusion before the first layer is priming: the first extrusion's layer is re-labelled as priming when the
// next extrusion is lower (PrusaSlicer's prime line at 0.28 mm before a 0.2 mm first layer) or follows a lift of
// `prime_lift_mm` or more back down to the same height (Cura's Ender-3 start: prime at Z0.3, lift to Z2, back).
// Spiral (vase) mode, detected from extrusion that moves Z, starts a layer every `layer height` of climb.
#pragma once

#include <cstddef>
#include <optional>
#include <string_view>

#include "layerscan/gcode/parser.h"

namespace layerscan::gcode {

enum class MarkerDialect { kNone, kPrusaSlicer, kCura, kSimplify3d, kBambu, kKlipper };
enum class LayerSource { kMarkers, kGeometry };

std::string_view to_string(MarkerDialect dialect);

struct LayerMarker {
  enum class Kind { kLayerStart, kZ, kHeight, kLayerCount };
  Kind kind = Kind::kLayerStart;
  MarkerDialect dialect = MarkerDialect::kNone;
  std::optional<double> value;  // Z, height, layer count, or the layer number for kLayerStart
  std::optional<double> z_mm;   // a layer start that also names its Z (Simplify3D)
};

// The marker on this line, if any (cheap for lines that are not markers).
std::optional<LayerMarker> recognize_layer_marker(const Line& line);

struct LayerDetectionOptions {
  bool use_markers = true;  // false: geometry only (as if comments had been stripped)
  double min_layer_height_mm = 0.05;
  double prime_lift_mm = 1.5;
  std::string check() const;
};

}  // namespace layerscan::gcode
