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

// analyze_print's streaming pass over the file: what it collects line by line before the layers are built.
class PrintScanner {
 public:
  PrintScanner(std::string_view text, const MachineProfile& profile, const AnalysisOptions& options,
               PrintAnalysis& result)
      : profile_(profile), options_(options), result_(result), machine_(profile), geometric_(options.layers) {
    segments_.reserve(text.size() / 40);
  }

  void on_line(std::string_view view, const Line& line, std::size_t number) {
    note_problems(view, line, number);
    note_comment_or_host_command(line, number);
    if (options_.layers.use_markers &&
        (line.kind == LineKind::kEmpty ? !line.comment.empty()
                                       : (line.kind == LineKind::kCommand && line.letter == 0))) {
      if (const auto marker = recognize_layer_marker(line)) note_layer_marker(*marker, number);
    }
    const Move& move = machine_.execute(line, number);
    if (move.kind == Move::Kind::kHome && result_.first_home_line == 0) result_.first_home_line = number;
    if (move.kind != Move::Kind::kLinear && move.kind != Move::Kind::kArc) return;
    const bool xy_motion =
        move.from[kX] != move.to[kX] || move.from[kY] != move.to[kY] || move.kind == Move::Kind::kArc;
    if (move.e_filament_mm > 0 && xy_motion) {
      add_extrusion(move, number);
    } else if (move.has_xyz_motion()) {
      geometric_.on_travel(move);
    }
  }

  // After the last line (number = the line count): the file-wide results, and the layers from the detector chosen.
  void finish(std::size_t number) {
    result_.line_count = number;
    result_.end_line = last_extrusion_line_ > 0 ? last_extrusion_line_ + 1 : number + 1;
    result_.uses_firmware_retraction = machine_.used_firmware_retraction();
    result_.out_of_bounds_count = machine_.out_of_bounds_count();
    result_.first_out_of_bounds_line = machine_.first_out_of_bounds_line();
    result_.warnings = machine_.warnings();
    result_.warnings.insert(result_.warnings.end(), detector_warnings_.begin(), detector_warnings_.end());
    result_.warning_count = machine_.warning_count() + detector_warnings_.size();
    build_layers();
  }

  std::vector<Segment>& segments() { return segments_; }

 private:
  // The first non-finite number and the first over-long line, for the file's diagnostics.
  void note_problems(std::string_view view, const Line& line, std::size_t number) {
    if (line.kind == LineKind::kInvalid && line.problem == kNonFiniteNumber && result_.first_non_finite_line == 0) {
      result_.first_non_finite_line = number;
      const std::size_t word_start = line.problem_column - 1;
      const std::size_t word_end = std::min(line.raw.find_first_of(" \t;(", word_start + 2), line.raw.size());
      result_.non_finite_word = std::string(line.raw.substr(word_start, word_end - word_start));
    }
    if (view.size() > options_.parse.max_line_bytes && result_.first_over_long_line == 0) {
      result_.first_over_long_line = number;
      result_.over_long_bytes = view.size();
    }
  }

  // Slicer comments naming the feature (TYPE:, FEATURE:, feature) or the bead width (WIDTH:); the first
  // @layerscan line (a file injected already).
  void note_comment_or_host_command(const Line& line, std::size_t number) {
    if (line.kind == LineKind::kEmpty && !line.comment.empty() && line.comment_is_valid_utf8) {
      const std::string_view c = line.comment;
      if (starts_with(c, "TYPE:")) {
        feature_ = intern_feature(c.substr(5));
      } else if (starts_with(c, "FEATURE: ")) {
        feature_ = intern_feature(c.substr(9));
      } else if (starts_with(c, "feature ")) {
        feature_ = intern_feature(c.substr(8));
      } else if (starts_with(c, "WIDTH:")) {
        marker_width_ = comment_number(c.substr(6)).value_or(std::numeric_limits<double>::quiet_NaN());
      }
    } else if (line.kind == LineKind::kHostCommand && line.name == "layerscan" && result_.first_layerscan_line == 0) {
      result_.first_layerscan_line = number;
    }
  }

  std::uint16_t intern_feature(std::string_view name) {
    for (std::size_t i = 0; i < result_.feature_names.size(); ++i) {
      if (result_.feature_names[i] == name) return static_cast<std::uint16_t>(i);
    }
    if (result_.feature_names.size() >= 65535) return 0;
    result_.feature_names.emplace_back(name);
    return static_cast<std::uint16_t>(result_.feature_names.size() - 1);
  }

  // A layer start (of the first dialect seen), the declared layer count, or a layer's Z or height.
  void note_layer_marker(const LayerMarker& marker, std::size_t number) {
    using Kind = LayerMarker::Kind;
    if (marker.kind == Kind::kLayerStart) {
      if (result_.dialect == MarkerDialect::kNone) result_.dialect = marker.dialect;
      if (marker.dialect == result_.dialect) {
        MarkerLayer layer;
        layer.start_line = number;
        if (marker.value && marker.dialect != MarkerDialect::kPrusaSlicer) {
          layer.number = static_cast<long long>(std::llround(*marker.value));
        }
        layer.z_mm = marker.z_mm;
        marker_layers_.push_back(layer);
      }
    } else if (marker.kind == Kind::kLayerCount) {
      if (marker.value) result_.declared_layer_count = static_cast<long long>(std::llround(*marker.value));
    } else if (marker.dialect == result_.dialect && !marker_layers_.empty()) {
      MarkerLayer& layer = marker_layers_.back();
      if (marker.kind == Kind::kZ && !layer.z_mm) layer.z_mm = marker.value;
      if (marker.kind == Kind::kHeight && !layer.height_mm) layer.height_mm = marker.value;
    }
  }

  // An extruding move in XY: its segments (an arc split into chords, E shared by length) for the layers.
  void add_extrusion(const Move& move, std::size_t number) {
    const double total_length = move.kind == Move::Kind::kArc ? move.xyz_length_mm() : 0.0;
    std::array<double, 4> previous = move.from;
    for_each_move_point(move, profile_.arc_segment_mm, [&](const std::array<double, 4>& point) {
      Segment segment;
      segment.from = {previous[kX], previous[kY], previous[kZ]};
      segment.to = {point[kX], point[kY], point[kZ]};
      const double length = std::hypot(point[kX] - previous[kX], point[kY] - previous[kY]);
      segment.e_mm = move.kind == Move::Kind::kArc && total_length > 0 ? move.e_filament_mm * length / total_length
                                                                       : move.e_filament_mm;
      segment.width_mm = marker_width_;  // NaN: computed once the layer height is known
      segment.line = static_cast<std::uint32_t>(number);
      segment.feature = feature_;
      previous = point;
      if (length <= 0) return;
      geometric_.on_extrusion(segment, number, detector_warnings_);
      segments_.push_back(segment);
    });
    last_extrusion_line_ = number;
  }

  // The layers from the slicer's markers when there are any, else from the geometry; numbered from 0.
  void build_layers() {
    if (!marker_layers_.empty()) {
      result_.source = LayerSource::kMarkers;
      for (const MarkerLayer& marker : marker_layers_) {
        Layer layer;
        layer.start_line = marker.start_line;
        layer.slicer_number = marker.number;
        if (marker.z_mm) layer.z_mm = *marker.z_mm;
        if (marker.height_mm) layer.height_mm = *marker.height_mm;
        result_.layers.push_back(layer);
      }
    } else {
      result_.source = LayerSource::kGeometry;
      result_.dialect = MarkerDialect::kNone;
      for (const GeometricLayer& geometric_layer : geometric_.layers()) {
        Layer layer;
        layer.start_line = geometric_layer.start_line;
        layer.z_mm = geometric_layer.z_mm;
        result_.layers.push_back(layer);
      }
    }
    for (std::size_t i = 0; i < result_.layers.size(); ++i) result_.layers[i].index = static_cast<int>(i);
  }

  const MachineProfile& profile_;
  const AnalysisOptions& options_;
  PrintAnalysis& result_;
  Machine machine_;
  std::vector<MarkerLayer> marker_layers_;
  std::vector<Warning> detector_warnings_;
  GeometricDetector geometric_;
  std::vector<Segment> segments_;
  std::uint16_t feature_ = 0;
  double marker_width_ = std::numeric_limits<double>::quiet_NaN();
  std::size_t last_extrusion_line_ = 0;
};

// The segments before the first layer are priming: their box and top; returns the index of the first one after.
std::size_t add_prime_segments(std::vector<Segment>& segments, PrintAnalysis& result) {
  std::size_t s = 0;
  for (; s < segments.size() && (result.layers.empty() || segments[s].line < result.layers[0].start_line); ++s) {
    const Segment& segment = segments[s];
    result.prime_bbox.add(segment.from[kX], segment.from[kY]);
    result.prime_bbox.add(segment.to[kX], segment.to[kY]);
    result.prime_top_z_mm = std::max({result.prime_top_z_mm, segment.from[kZ], segment.to[kZ]});
    if (std::isnan(segments[s].width_mm)) segments[s].width_mm = 0.0;
    ++result.prime_segment_count;
  }
  return s;
}

// Widths still unknown (from E, length and the layer height), and the fingerprint of the layer's segments.
std::uint64_t finish_layer_segments(std::vector<Segment>& segments, const Layer& layer, double filament_diameter_mm) {
  std::uint64_t hash = 1469598103934665603ULL;
  const double height_for_width = layer.height_mm > 0 ? layer.height_mm : 0.2;
  for (std::size_t k = layer.segment_begin; k < layer.segment_end; ++k) {
    Segment& segment = segments[k];
    if (std::isnan(segment.width_mm)) {
      const double length = std::hypot(segment.to[kX] - segment.from[kX], segment.to[kY] - segment.from[kY]);
      segment.width_mm = bead_width_mm(segment.e_mm, length, height_for_width, filament_diameter_mm);
    }
    for (double v : segment.from) hash = fnv_mix(hash, v);
    for (double v : segment.to) hash = fnv_mix(hash, v);
    hash = fnv_mix(hash, segment.e_mm);
    hash = fnv_mix(hash, segment.width_mm);
    hash = fnv_mix(hash, static_cast<double>(segment.feature));
  }
  return hash;
}

// Assigns the segments (from index s on) to the layers by line, then fills in each layer's Z, height, widths,
// boxes and fingerprint, and the print's box and top.
void fill_layers(std::vector<Segment>& segments, std::size_t s, double filament_diameter_mm, PrintAnalysis& result) {
  double top_z = result.prime_top_z_mm;
  BedBox so_far;
  double previous_z = 0.0;
  for (std::size_t i = 0; i < result.layers.size(); ++i) {
    Layer& layer = result.layers[i];
    const std::size_t next_start = i + 1 < result.layers.size() ? result.layers[i + 1].start_line : SIZE_MAX;
    layer.segment_begin = s;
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
    layer.fingerprint = finish_layer_segments(segments, layer, filament_diameter_mm);
    so_far.add(layer.bbox);
    layer.bbox_so_far = so_far;
    layer.top_z_so_far_mm = top_z;
    result.total_extruded_mm += layer.extruded_mm;
  }
  result.print_bbox = so_far;
  result.top_z_mm = top_z;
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
  PrintScanner scanner(text, profile, options, result);
  Line line;
  LineSplitter splitter(text);
  std::string_view view;
  std::size_t number = 0;
  while (splitter.next(view, number)) {
    parse_line(view, line, options.parse);
    scanner.on_line(view, line, number);
  }
  scanner.finish(number);

  std::vector<Segment>& segments = scanner.segments();
  const std::size_t first_layer_segment = add_prime_segments(segments, result);
  fill_layers(segments, first_layer_segment, profile.filament_diameter_mm, result);
  if (options.keep_segments) result.segments = std::move(segments);
  return result;
}

}  // namespace layerscan::gcode
