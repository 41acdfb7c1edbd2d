// One pass over a G-code file: parser + machine model + layer detection, giving the layers with their
// extrusion segments (width, feature type), each layer's Z and height, and what has been printed so far.
//
//   PrintAnalysis print = analyze_print(text, MachineProfile{});
//   for (const Layer& layer : print.layers) use(layer.z_mm, layer.bbox_so_far, layer.top_z_so_far_mm);
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/gcode/layers.h"
#include "layerscan/gcode/machine_state.h"
#include "layerscan/gcode/parser.h"

namespace layerscan::gcode {

// Axis-aligned box in bed XY (machine coordinates, mm).
struct BedBox {
  double min_x = std::numeric_limits<double>::infinity();
  double min_y = std::numeric_limits<double>::infinity();
  double max_x = -std::numeric_limits<double>::infinity();
  double max_y = -std::numeric_limits<double>::infinity();
  bool empty() const { return !(max_x >= min_x && max_y >= min_y); }
  void add(double x, double y);
  void add(const BedBox& other);
  bool operator==(const BedBox&) const = default;
};

// An extruding move with XY motion (arcs are expanded into chords).
struct Segment {
  std::array<double, 3> from{};  // machine mm
  std::array<double, 3> to{};
  double e_mm = 0.0;      // filament pushed (> 0)
  double width_mm = 0.0;  // `;WIDTH:` when the slicer says, else from E, filament and layer height
  std::uint32_t line = 0;
  std::uint16_t feature = 0;  // index into PrintAnalysis::feature_names (0 = unknown)
};

struct Layer {
  int index = 0;                                           // 0-based, in print order
  std::optional<long long> slicer_number;                  // Cura `;LAYER:n` (negative for raft), Klipper CURRENT_LAYER
  double z_mm = std::numeric_limits<double>::quiet_NaN();  // the marker's Z, else the first extrusion's
  double extrusion_z_mm = std::numeric_limits<double>::quiet_NaN();  // Z of its first segment (NaN: none)
  double height_mm = 0.0;
  std::size_t start_line = 0;  // 1-based: a scan block for the previous layer goes right before this line
  std::size_t last_extrusion_line = 0;
  std::size_t segment_begin = 0;  // into PrintAnalysis::segments (when kept)
  std::size_t segment_end = 0;
  std::size_t segment_count = 0;
  double extruded_mm = 0.0;       // sum of segment E
  std::uint64_t fingerprint = 0;  // hash of every segment's exact numbers: equal layers, equal hash
  BedBox bbox;                    // this layer's segments
  BedBox bbox_so_far;             // layers 0..index (priming excluded)
  double top_z_so_far_mm = 0.0;   // highest extrusion so far, priming included
};

struct AnalysisOptions {
  ParseOptions parse;
  LayerDetectionOptions layers;
  bool keep_segments = true;
};

struct PrintAnalysis {
  std::size_t line_count = 0;
  LayerSource source = LayerSource::kGeometry;
  MarkerDialect dialect = MarkerDialect::kNone;
  std::optional<long long> declared_layer_count;  // `;LAYER_COUNT:` / TOTAL_LAYER=
  std::vector<Layer> layers;
  std::vector<Segment> segments;  // empty unless keep_segments
  std::vector<std::string> feature_names{"unknown"};
  BedBox print_bbox;  // every layer (priming excluded)
  BedBox prime_bbox;
  std::size_t prime_segment_count = 0;
  double prime_top_z_mm = 0.0;
  double top_z_mm = 0.0;
  std::size_t end_line = 0;         // the line after the last extrusion (a block for the last layer goes before it)
  std::size_t first_home_line = 0;  // first G28 (or homing command), 0 if none
  std::size_t first_layerscan_line = 0;  // an `@layerscan` line: the file was injected already
  bool uses_firmware_retraction = false;
  std::size_t out_of_bounds_count = 0;
  std::size_t first_out_of_bounds_line = 0;
  // The first line with a NaN or Inf number (0: none) and that word ("Xnan"): a firmware would execute it.
  std::size_t first_non_finite_line = 0;
  std::string non_finite_word;
  // The first line longer than ParseOptions::max_line_bytes (0: none) and its length: no firmware takes it.
  std::size_t first_over_long_line = 0;
  std::size_t over_long_bytes = 0;
  std::vector<Warning> warnings;
  std::size_t warning_count = 0;
  double total_extruded_mm = 0.0;
};

// Throws GcodeError for a file with CR-only line endings (see uses_cr_line_endings).
PrintAnalysis analyze_print(std::string_view text, const MachineProfile& profile, const AnalysisOptions& options = {});

// The text with every `;` and `( )` comment removed (lines left empty by it dropped): what a host that strips
// comments sends. For testing the geometric detector on real files.
std::string strip_all_comments(std::string_view text);

// Width of a rounded-rectangle bead (Slic3r's model) that carries `e_mm` of filament over `length_mm`.
double bead_width_mm(double e_mm, double length_mm, double height_mm, double filament_diameter_mm);

}  // namespace layerscan::gcode
