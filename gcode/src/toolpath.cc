#include "layerscan/gcode/toolpath.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstring>
#include <numbers>

#include "layerscan/common/error.h"

namespace layerscan::gcode {
namespace {

bool starts_with(std::string_view text, std::string_view prefix) {
  return text.size() >= prefix.size() && text.compare(0, prefix.size(), prefix) == 0;
}

std::uint64_t fnv_mix(std::uint64_t hash, double value) {
  std::uint64_t bits = 0;
  std::memcpy(&bits, &value, sizeof bits);
  for (int i = 0; i < 8; ++i) {
    hash ^= (bits >> (8 * i)) & 0xFFu;
    hash *= 1099511628211ULL;
  }
  return hash;
}

struct MarkerLayer {
  std::size_t start_line = 0;
  std::optional<long long> number;
  std::optional<double> z_mm;
  std::optional<double> height_mm;
};

struct GeometricLayer {
  std::size_t start_line = 0;
  double z_mm = 0.0;
};

// Streaming geometric layer detector (see layers.h for the rules).
class GeometricDetector {
 public:
  explicit GeometricDetector(const LayerDetectionOptions& options) : options_(options) {}

  void on_travel(const Move& move) { travel_max_z_ = std::max({travel_max_z_, move.from[kZ], move.to[kZ]}); }

  void on_extrusion(const Segment& segment, std::size_t line, std::vector<Warning>& warnings) {
    const double z = segment.to[kZ];
    if (std::abs(segment.to[kZ] - segment.from[kZ]) > 1e-6) spiral_ = true;
    double threshold = options_.min_layer_height_mm;
    if (spiral_ && regular_height_ > 0) threshold = std::max(threshold, 0.9 * regular_height_);
    const std::size_t boundary = last_extrusion_line_ > 0 ? last_extrusion_line_ + 1 : line;
    if (layers_.empty()) {
      start(boundary, z);
    } else if (line != last_extrusion_line_) {
      const double base = layers_.back().z_mm;
      if (z >= base + threshold - 1e-9) {
        if (!spiral_) regular_height_ = z - base;
        start(boundary, z);
        prime_resolved_ = true;
      } else if (z <= base - threshold + 1e-9) {
        if (layers_.size() == 1 && !prime_resolved_) {
          layers_.clear();  // what came first was priming, above the real first layer
          start(boundary, z);
          prime_resolved_ = true;
        } else if (!warned_descent_) {
          warned_descent_ = true;
          warnings.push_back({line, Warning::Kind::kSuspicious,
                              "extrusion below the current layer (sequential printing?): kept in the current layer"});
        }
      } else if (layers_.size() == 1 && !prime_resolved_ && travel_max_z_ - base >= options_.prime_lift_mm) {
        layers_.clear();  // a lift well above the first layer and back: the extrusion before it was priming
        start(boundary, z);
        prime_resolved_ = true;
      }
    }
    last_extrusion_line_ = line;
    travel_max_z_ = -std::numeric_limits<double>::infinity();
  }

  const std::vector<GeometricLayer>& layers() const { return layers_; }

 private:
  void start(std::size_t line, double z) { layers_.push_back({line, z}); }

  const LayerDetectionOptions& options_;
  std::vector<GeometricLayer> layers_;
  std::size_t last_extrusion_line_ = 0;
  double travel_max_z_ = -std::numeric_limits<double>::infinity();
  bool prime_resolved_ = false;
  bool spiral_ = false;
  bool warned_descent_ = false;
  double regular_height_ = 0.0;
};

std::optional<double> comment_number(std::string_view text) {
  while (!text.empty() && text.front() == ' ') text.remove_prefix(1);
  double value = 0.0;
  const auto result = std::from_chars(text.data(), text.data() + text.size(), value);
  if (result.ec != std::errc() || !std::isfinite(value)) return std::nullopt;
  return value;
}

}  // namespace

void BedBox::add(double x, double y) {
  min_x = std::min(min_x, x);
  min_y = std::min(min_y, y);
  max_x = std::max(max_x, x);
  max_y = std::max(max_y, y);
}

void BedBox::add(const BedBox& other) {
  if (other.empty()) return;
  add(other.min_x, other.min_y);
  add(other.max_x, other.max_y);
}

double bead_width_mm(double e_mm, double length_mm, double height_mm, double filament_diameter_mm) {
  if (!(length_mm > 0) || !(height_mm > 0)) return 0.0;
  const double filament_area = std::numbers::pi * filament_diameter_mm * filament_diameter_mm / 4.0;
  const double bead_area = e_mm * filament_area / length_mm;
  // Slic3r's bead: a rectangle with semicircular ends, area = (w - h) h + pi h^2 / 4.
  return bead_area / height_mm + height_mm * (1.0 - std::numbers::pi / 4.0);
}

std::string strip_all_comments(std::string_view text) {
  std::string result;
  result.reserve(text.size() / 2);
  LineSplitter splitter(text);
  std::string_view line;
  std::size_t number = 0;
  while (splitter.next(line, number)) {
    const std::string code = strip_comments(line);
    std::size_t start = code.find_first_not_of(" \t");
    if (start == std::string::npos) continue;
    result.append(code, start, std::string::npos);
    result += '\n';
  }
  return result;
}

PrintAnalysis analyze_print(std::string_view text, const MachineProfile& profile, const AnalysisOptions& options) {
  if (uses_cr_line_endings(text)) {
    throw GcodeError(
        "line 1: the file uses CR line endings (classic Mac OS), so it reads as one line; convert it to LF or CRLF "
        "line endings (e.g. tr '\\r' '\\n')");
  }
  PrintAnalysis result;
  Machine machine(profile);
  Line line;
  LineSplitter splitter(text);
  std::string_view view;
  std::size_t number = 0;

  std::vector<MarkerLayer> marker_layers;
  std::vector<Warning> detector_warnings;
  GeometricDetector geometric(options.layers);
  std::vector<Segment> segments;
  segments.reserve(text.size() / 40);
  std::uint16_t feature = 0;
  double marker_width = std::numeric_limits<double>::quiet_NaN();
  std::size_t last_extrusion_line = 0;

  auto intern_feature = [&](std::string_view name) -> std::uint16_t {
    for (std::size_t i = 0; i < result.feature_names.size(); ++i) {
      if (result.feature_names[i] == name) return static_cast<std::uint16_t>(i);
    }
    if (result.feature_names.size() >= 65535) return 0;
    result.feature_names.emplace_back(name);
    return static_cast<std::uint16_t>(result.feature_names.size() - 1);
  };

  while (splitter.next(view, number)) {
    parse_line(view, line, options.parse);
    if (line.kind == LineKind::kInvalid && line.problem == kNonFiniteNumber && result.first_non_finite_line == 0) {
      result.first_non_finite_line = number;
      const std::size_t word_start = line.problem_column - 1;
      const std::size_t word_end = std::min(line.raw.find_first_of(" \t;(", word_start + 2), line.raw.size());
      result.non_finite_word = std::string(line.raw.substr(word_start, word_end - word_start));
    }
    if (view.size() > options.parse.max_line_bytes && result.first_over_long_line == 0) {
      result.first_over_long_line = number;
      result.over_long_bytes = view.size();
    }
    if (line.kind == LineKind::kEmpty && !line.comment.empty() && line.comment_is_valid_utf8) {
      const std::string_view c = line.comment;
      if (starts_with(c, "TYPE:")) {
        feature = intern_feature(c.substr(5));
      } else if (starts_with(c, "FEATURE: ")) {
        feature = intern_feature(c.substr(9));
      } else if (starts_with(c, "feature ")) {
        feature = intern_feature(c.substr(8));
      } else if (starts_with(c, "WIDTH:")) {
        marker_width = comment_number(c.substr(6)).value_or(std::numeric_limits<double>::quiet_NaN());
      }
    } else if (line.kind == LineKind::kHostCommand && line.name == "layerscan" && result.first_layerscan_line == 0) {
      result.first_layerscan_line = number;
    }
    if (options.layers.use_markers &&
        (line.kind == LineKind::kEmpty ? !line.comment.empty()
                                       : (line.kind == LineKind::kCommand && line.letter == 0))) {
      if (const auto marker = recognize_layer_marker(line)) {
        using Kind = LayerMarker::Kind;
        if (marker->kind == Kind::kLayerStart) {
          if (result.dialect == MarkerDialect::kNone) result.dialect = marker->dialect;
          if (marker->dialect == result.dialect) {
            MarkerLayer layer;
            layer.start_line = number;
            if (marker->value && marker->dialect != MarkerDialect::kPrusaSlicer) {
              layer.number = static_cast<long long>(std::llround(*marker->value));
            }
            layer.z_mm = marker->z_mm;
            marker_layers.push_back(layer);
          }
        } else if (marker->kind == Kind::kLayerCount) {
          if (marker->value) result.declared_layer_count = static_cast<long long>(std::llround(*marker->value));
        } else if (marker->dialect == result.dialect && !marker_layers.empty()) {
          MarkerLayer& layer = marker_layers.back();
          if (marker->kind == Kind::kZ && !layer.z_mm) layer.z_mm = marker->value;
          if (marker->kind == Kind::kHeight && !layer.height_mm) layer.height_mm = marker->value;
        }
      }
    }

    const Move& move = machine.execute(line, number);
    if (move.kind == Move::Kind::kHome && result.first_home_line == 0) result.first_home_line = number;
    if (move.kind != Move::Kind::kLinear && move.kind != Move::Kind::kArc) continue;
    const bool xy_motion =
        move.from[kX] != move.to[kX] || move.from[kY] != move.to[kY] || move.kind == Move::Kind::kArc;
    if (move.e_filament_mm > 0 && xy_motion) {
      const double total_length = move.kind == Move::Kind::kArc ? move.xyz_length_mm() : 0.0;
      std::array<double, 4> previous = move.from;
      for_each_move_point(move, profile.arc_segment_mm, [&](const std::array<double, 4>& point) {
        Segment segment;
        segment.from = {previous[kX], previous[kY], previous[kZ]};
        segment.to = {point[kX], point[kY], point[kZ]};
        const double length = std::hypot(point[kX] - previous[kX], point[kY] - previous[kY]);
        segment.e_mm = move.kind == Move::Kind::kArc && total_length > 0 ? move.e_filament_mm * length / total_length
                                                                         : move.e_filament_mm;
        segment.width_mm = marker_width;  // NaN: computed once the layer height is known
        segment.line = static_cast<std::uint32_t>(number);
        segment.feature = feature;
        previous = point;
        if (length <= 0) return;
        geometric.on_extrusion(segment, number, detector_warnings);
        segments.push_back(segment);
      });
      last_extrusion_line = number;
    } else if (move.has_xyz_motion()) {
      geometric.on_travel(move);
    }
  }
  result.line_count = number;
  result.end_line = last_extrusion_line > 0 ? last_extrusion_line + 1 : number + 1;
  result.uses_firmware_retraction = machine.used_firmware_retraction();
  result.out_of_bounds_count = machine.out_of_bounds_count();
  result.first_out_of_bounds_line = machine.first_out_of_bounds_line();
  result.warnings = machine.warnings();
  result.warnings.insert(result.warnings.end(), detector_warnings.begin(), detector_warnings.end());
  result.warning_count = machine.warning_count() + detector_warnings.size();

  // Layers from the chosen detector.
  if (!marker_layers.empty()) {
    result.source = LayerSource::kMarkers;
    for (const MarkerLayer& marker : marker_layers) {
      Layer layer;
      layer.start_line = marker.start_line;
      layer.slicer_number = marker.number;
      if (marker.z_mm) layer.z_mm = *marker.z_mm;
      if (marker.height_mm) layer.height_mm = *marker.height_mm;
      result.layers.push_back(layer);
    }
  } else {
    result.source = LayerSource::kGeometry;
    result.dialect = MarkerDialect::kNone;
    for (const GeometricLayer& geometric_layer : geometric.layers()) {
      Layer layer;
      layer.start_line = geometric_layer.start_line;
      layer.z_mm = geometric_layer.z_mm;
      result.layers.push_back(layer);
    }
  }
  for (std::size_t i = 0; i < result.layers.size(); ++i) result.layers[i].index = static_cast<int>(i);

  // Assign segments to layers by line, then fill in Z, height, widths, boxes and fingerprints.
  std::size_t s = 0;
  for (; s < segments.size() && (result.layers.empty() || segments[s].line < result.layers[0].start_line); ++s) {
    const Segment& segment = segments[s];
    result.prime_bbox.add(segment.from[kX], segment.from[kY]);
    result.prime_bbox.add(segment.to[kX], segment.to[kY]);
    result.prime_top_z_mm = std::max({result.prime_top_z_mm, segment.from[kZ], segment.to[kZ]});
    if (std::isnan(segments[s].width_mm)) segments[s].width_mm = 0.0;
    ++result.prime_segment_count;
  }
  double top_z = result.prime_top_z_mm;
  BedBox so_far;
  double previous_z = 0.0;
  for (std::size_t i = 0; i < result.layers.size(); ++i) {
    Layer& layer = result.layers[i];
    const std::size_t next_start = i + 1 < result.layers.size() ? result.layers[i + 1].start_line : SIZE_MAX;
    layer.segment_begin = s;
    std::uint64_t hash = 1469598103934665603ULL;
    for (; s < segments.size() && segments[s].line < next_start; ++s) {
      Segment& segment = segments[s];
      if (std::isnan(layer.extrusion_z_mm)) layer.extrusion_z_mm = segment.to[kZ];
      layer.bbox.add(segment.from[kX], segment.from[kY]);
      layer.bbox.add(segment.to[kX], segment.to[kY]);
      layer.extruded_mm += segment.e_mm;
      layer.last_extrusion_line = segment.line;
      top_z = std::max({top_z, segment.from[kZ], segment.to[kZ]});
    }
    layer.segment_end = s;
    layer.segment_count = layer.segment_end - layer.segment_begin;
    if (std::isnan(layer.z_mm)) layer.z_mm = layer.extrusion_z_mm;
    if (!(layer.height_mm > 0)) {
      layer.height_mm = std::isnan(layer.z_mm) ? 0.0 : layer.z_mm - previous_z;
    }
    if (!std::isnan(layer.z_mm)) previous_z = layer.z_mm;
    const double height_for_width = layer.height_mm > 0 ? layer.height_mm : 0.2;
    for (std::size_t k = layer.segment_begin; k < layer.segment_end; ++k) {
      Segment& segment = segments[k];
      if (std::isnan(segment.width_mm)) {
        const double length = std::hypot(segment.to[kX] - segment.from[kX], segment.to[kY] - segment.from[kY]);
        segment.width_mm = bead_width_mm(segment.e_mm, length, height_for_width, profile.filament_diameter_mm);
      }
      for (double v : segment.from) hash = fnv_mix(hash, v);
      for (double v : segment.to) hash = fnv_mix(hash, v);
      hash = fnv_mix(hash, segment.e_mm);
      hash = fnv_mix(hash, segment.width_mm);
      hash = fnv_mix(hash, static_cast<double>(segment.feature));
    }
    layer.fingerprint = hash;
    so_far.add(layer.bbox);
    layer.bbox_so_far = so_far;
    layer.top_z_so_far_mm = top_z;
    result.total_extruded_mm += layer.extruded_mm;
  }
  result.print_bbox = so_far;
  result.top_z_mm = top_z;
  if (options.keep_segments) result.segments = std::move(segments);
  return result;
}

}  // namespace layerscan::gcode
