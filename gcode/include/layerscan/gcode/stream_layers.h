// Geometric layer detection over a stream of lines, for a host's stream that arrives one line at a time with its
// comments stripped (serial proxy mode). Same rules and same answers as analyze_print's geometric detector
// (layers.h): a new layer when an extruding XY move happens at least min_layer_height above the current layer,
// priming re-labelled, spiral mode followed.
//
//   StreamLayerDetector detector(profile, options);
//   for (const std::string& line : host_lines) {
//     const StreamLayerDetector::Fed fed = detector.feed(line);
//     if (fed.change) scan(detector.state_before_last_line(), fed.change->completed_region, ...);  // before `line`
//     forward(line);
//   }
//
// A layer is only reported complete when the next one starts, i.e. before the line that starts it: that line has
// not been forwarded yet, so a scan block can go in front of it. The last layer has no successor; finish() gives it.
#pragma once

#include <array>
#include <cstddef>
#include <limits>
#include <optional>
#include <string_view>
#include <vector>

#include "layerscan/gcode/layers.h"
#include "layerscan/gcode/machine_state.h"
#include "layerscan/gcode/toolpath.h"

namespace layerscan::gcode {

// A finished layer, with what has been printed up to and including it.
struct CompletedLayer {
  int index = 0;               // 0-based, in print order (priming is not a layer)
  double z_mm = 0.0;           // Z of its first extrusion
  double height_mm = 0.0;      // above the previous layer (the first: above the bed)
  std::size_t start_line = 0;  // 1-based line (counted over the lines fed) where analyze_print starts it
  std::size_t segment_count = 0;
  BedBox bbox;                   // this layer's extrusion
  BedBox bbox_so_far;            // layers 0..index, priming excluded
  double top_z_so_far_mm = 0.0;  // highest extrusion so far, priming included
};

struct LayerChange {
  CompletedLayer completed;  // the layer that has just ended
  int next_index = 0;        // the layer starting at the line just fed
  double next_z_mm = 0.0;
  std::size_t next_start_line = 0;  // analyze_print's start_line of the next layer (after the last extrusion)
};

class StreamLayerDetector {
 public:
  explicit StreamLayerDetector(MachineProfile profile, LayerDetectionOptions options = {});

  struct Fed {
    std::optional<LayerChange> change;  // a layer ended before this line
    bool extruded = false;              // the line extruded with XY motion
  };
  // Parses and executes one line (a command, a comment, anything a host sends). Never throws; invalid lines are
  // counted by the machine model as warnings and not executed.
  Fed feed(std::string_view line);
  // The last layer, once the stream is known to have ended (nullopt when nothing was printed).
  std::optional<CompletedLayer> finish() const;

  // The machine state after every line fed so far, and before the last one (where a block for a change goes).
  const MachineState& state() const { return machine_.state(); }
  const MachineState& state_before_last_line() const { return state_before_; }
  const Machine& machine() const { return machine_; }
  std::size_t lines_fed() const { return line_number_; }
  int layers_started() const { return static_cast<int>(layer_started_ ? completed_count_ + 1 : 0); }
  bool uses_firmware_retraction() const { return machine_.used_firmware_retraction(); }

 private:
  void on_extrusion(const std::array<double, 4>& from, const std::array<double, 4>& to, Fed& fed);
  void start_layer(std::size_t boundary_line, double z, bool completes_previous, Fed& fed);

  Machine machine_;
  LayerDetectionOptions options_;
  MachineState state_before_;
  std::size_t line_number_ = 0;

  // The geometric detector's state (toolpath.cc's GeometricDetector, one layer at a time).
  bool layer_started_ = false;
  int completed_count_ = 0;
  double layer_z_ = 0.0;
  double previous_layer_z_ = 0.0;
  std::size_t layer_start_line_ = 0;
  std::size_t last_extrusion_line_ = 0;
  double travel_max_z_ = -std::numeric_limits<double>::infinity();
  bool prime_resolved_ = false;
  bool spiral_ = false;
  double regular_height_ = 0.0;

  // What has been printed.
  BedBox layer_bbox_;
  std::size_t layer_segments_ = 0;
  BedBox so_far_;       // completed layers, priming excluded
  double top_z_ = 0.0;  // every extrusion fed before the current line, priming included
};

}  // namespace layerscan::gcode
