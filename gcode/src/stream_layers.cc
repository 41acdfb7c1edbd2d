#include "layerscan/gcode/stream_layers.h"

#include <algorithm>
#include <cmath>
#include <utility>

#include "layerscan/gcode/parser.h"

namespace layerscan::gcode {

StreamLayerDetector::StreamLayerDetector(MachineProfile profile, LayerDetectionOptions options)
    : machine_(std::move(profile)), options_(options), state_before_(machine_.state()) {}

StreamLayerDetector::Fed StreamLayerDetector::feed(std::string_view text) {
  Fed fed;
  ++line_number_;
  state_before_ = machine_.state();
  Line line;
  parse_line(text, line);
  const Move& move = machine_.execute(line, line_number_);
  if (move.kind != Move::Kind::kLinear && move.kind != Move::Kind::kArc) return fed;
  const bool xy_motion = move.from[kX] != move.to[kX] || move.from[kY] != move.to[kY] || move.kind == Move::Kind::kArc;
  if (move.e_filament_mm > 0 && xy_motion) {
    std::array<double, 4> previous = move.from;
    for_each_move_point(move, machine_.profile().arc_segment_mm, [&](const std::array<double, 4>& point) {
      const std::array<double, 4> from = previous;
      previous = point;
      if (std::hypot(point[kX] - from[kX], point[kY] - from[kY]) <= 0) return;
      on_extrusion(from, point, fed);
    });
  } else if (move.has_xyz_motion()) {
    travel_max_z_ = std::max({travel_max_z_, move.from[kZ], move.to[kZ]});
  }
  return fed;
}

void StreamLayerDetector::on_extrusion(const std::array<double, 4>& from, const std::array<double, 4>& to, Fed& fed) {
  fed.extruded = true;
  const std::size_t line = line_number_;
  const double z = to[kZ];
  if (std::abs(to[kZ] - from[kZ]) > 1e-6) spiral_ = true;
  double threshold = options_.min_layer_height_mm;
  if (spiral_ && regular_height_ > 0) threshold = std::max(threshold, 0.9 * regular_height_);
  const std::size_t boundary = last_extrusion_line_ > 0 ? last_extrusion_line_ + 1 : line;
  const bool tentative_first = layer_started_ && completed_count_ == 0 && !prime_resolved_;
  if (!layer_started_) {
    start_layer(boundary, z, false, fed);
  } else if (line != last_extrusion_line_) {
    if (z >= layer_z_ + threshold - 1e-9) {
      if (!spiral_) regular_height_ = z - layer_z_;
      start_layer(boundary, z, true, fed);
      prime_resolved_ = true;
    } else if (z <= layer_z_ - threshold + 1e-9) {
      if (tentative_first) {  // what came first was priming, above the real first layer
        start_layer(boundary, z, false, fed);
        prime_resolved_ = true;
      }
    } else if (tentative_first && travel_max_z_ - layer_z_ >= options_.prime_lift_mm) {
      start_layer(boundary, z, false, fed);  // a lift well above the first layer and back: that was priming
      prime_resolved_ = true;
    }
  }
  layer_bbox_.add(from[kX], from[kY]);
  layer_bbox_.add(to[kX], to[kY]);
  ++layer_segments_;
  // After the checks: a layer that ends before this line must not count this line's material.
  top_z_ = std::max({top_z_, from[kZ], to[kZ]});
  last_extrusion_line_ = line;
  travel_max_z_ = -std::numeric_limits<double>::infinity();
}

void StreamLayerDetector::start_layer(std::size_t boundary_line, double z, bool completes_previous, Fed& fed) {
  if (completes_previous) {                      // (only ever with a layer started)
    const CompletedLayer completed = *finish();  // the layer so far is the layer done
    so_far_.add(layer_bbox_);
    previous_layer_z_ = layer_z_;
    ++completed_count_;
    LayerChange change;
    change.completed = completed;
    change.next_index = completed_count_;
    change.next_z_mm = z;
    change.next_start_line = boundary_line;
    fed.change = change;
  }
  // Otherwise the current layer (if any) was priming: its box is dropped, its height stays in top_z_.
  layer_started_ = true;
  layer_z_ = z;
  layer_start_line_ = boundary_line;
  layer_bbox_ = BedBox{};
  layer_segments_ = 0;
}

std::optional<CompletedLayer> StreamLayerDetector::finish() const {
  if (!layer_started_) return std::nullopt;
  CompletedLayer last;
  last.index = completed_count_;
  last.z_mm = layer_z_;
  last.height_mm = layer_z_ - previous_layer_z_;
  last.start_line = layer_start_line_;
  last.segment_count = layer_segments_;
  last.bbox = layer_bbox_;
  last.bbox_so_far = so_far_;
  last.bbox_so_far.add(layer_bbox_);
  last.top_z_so_far_mm = top_z_;
  return last;
}

}  // namespace layerscan::gcode
