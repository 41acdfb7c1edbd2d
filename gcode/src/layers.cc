#include "layerscan/gcode/layers.h"

#include <cctype>
#include <charconv>
#include <sstream>

namespace layerscan::gcode {
namespace {

bool starts_with(std::string_view text, std::string_view prefix) {
  return text.size() >= prefix.size() && text.compare(0, prefix.size(), prefix) == 0;
}

std::optional<double> number_in(std::string_view text) {
  while (!text.empty() && (text.front() == ' ' || text.front() == '\t')) text.remove_prefix(1);
  if (!text.empty() && text.front() == '+') text.remove_prefix(1);
  if (text.empty()) return std::nullopt;
  double value = 0.0;
  const char* first = text.data();
  std::string buffer;
  if (text.front() == '.' || (text.size() > 1 && text[0] == '-' && text[1] == '.')) {
    // from_chars does not accept ".2"; PrusaSlicer writes `;Z:.2`? (it does not, but be lenient)
    if (text[0] == '-') {
      buffer.assign("-0");
      buffer.append(text.substr(1));
    } else {
      buffer.assign("0");
      buffer.append(text);
    }
    first = buffer.data();
    text = buffer;
  }
  const auto result = std::from_chars(first, first + text.size(), value);
  if (result.ec != std::errc() || result.ptr == first) return std::nullopt;
  for (const char* p = result.ptr; p < first + text.size(); ++p) {
    if (*p != ' ' && *p != '\t') return std::nullopt;  // `;Z:0.2abc` is not a marker
  }
  if (!(value == value)) return std::nullopt;
  return value;
}

bool iequals(std::string_view a, std::string_view b) {
  if (a.size() != b.size()) return false;
  for (std::size_t i = 0; i < a.size(); ++i) {
    if (std::toupper(static_cast<unsigned char>(a[i])) != std::toupper(static_cast<unsigned char>(b[i]))) return false;
  }
  return true;
}

LayerMarker make(LayerMarker::Kind kind, MarkerDialect dialect, std::optional<double> value = std::nullopt) {
  LayerMarker marker;
  marker.kind = kind;
  marker.dialect = dialect;
  marker.value = value;
  return marker;
}

}  // namespace

std::string_view to_string(MarkerDialect dialect) {
  switch (dialect) {
    case MarkerDialect::kNone:
      return "none";
    case MarkerDialect::kPrusaSlicer:
      return "PrusaSlicer";
    case MarkerDialect::kCura:
      return "Cura";
    case MarkerDialect::kSimplify3d:
      return "Simplify3D";
    case MarkerDialect::kBambu:
      return "Bambu";
    case MarkerDialect::kKlipper:
      return "Klipper";
  }
  return "none";
}

std::string LayerDetectionOptions::check() const {
  std::ostringstream problems;
  if (!(min_layer_height_mm > 0 && min_layer_height_mm < 2)) problems << "min_layer_height_mm outside (0, 2); ";
  if (!(prime_lift_mm > 0)) problems << "prime_lift_mm must be positive; ";
  return problems.str();
}

std::optional<LayerMarker> recognize_layer_marker(const Line& line) {
  using Kind = LayerMarker::Kind;
  if (line.kind == LineKind::kCommand && line.letter == 0) {
    if (!iequals(line.name, "SET_PRINT_STATS_INFO")) return std::nullopt;
    if (const auto current = line.argument("CURRENT_LAYER")) {
      return make(Kind::kLayerStart, MarkerDialect::kKlipper, number_in(*current));
    }
    if (const auto total = line.argument("TOTAL_LAYER")) {
      return make(Kind::kLayerCount, MarkerDialect::kKlipper, number_in(*total));
    }
    return std::nullopt;
  }
  if (line.kind != LineKind::kEmpty || line.comment.empty() || !line.comment_is_valid_utf8) return std::nullopt;
  const std::string_view c = line.comment;
  switch (c.front()) {
    case 'L':
      if (c == "LAYER_CHANGE") return make(Kind::kLayerStart, MarkerDialect::kPrusaSlicer);
      if (starts_with(c, "LAYER:")) {
        const auto number = number_in(c.substr(6));
        if (number) return make(Kind::kLayerStart, MarkerDialect::kCura, number);
        return std::nullopt;
      }
      if (starts_with(c, "LAYER_COUNT:")) return make(Kind::kLayerCount, MarkerDialect::kCura, number_in(c.substr(12)));
      if (starts_with(c, "LAYER_HEIGHT:")) return make(Kind::kHeight, MarkerDialect::kBambu, number_in(c.substr(13)));
      return std::nullopt;
    case 'Z':
      if (starts_with(c, "Z:")) return make(Kind::kZ, MarkerDialect::kPrusaSlicer, number_in(c.substr(2)));
      if (starts_with(c, "Z_HEIGHT:")) return make(Kind::kZ, MarkerDialect::kBambu, number_in(c.substr(9)));
      return std::nullopt;
    case 'H':
      if (starts_with(c, "HEIGHT:")) return make(Kind::kHeight, MarkerDialect::kPrusaSlicer, number_in(c.substr(7)));
      return std::nullopt;
    case 'C':
      if (c == "CHANGE_LAYER") return make(Kind::kLayerStart, MarkerDialect::kBambu);
      return std::nullopt;
    case 'l': {
      // Simplify3D: "; layer 3, Z = 0.600"
      if (!starts_with(c, "layer ")) return std::nullopt;
      const std::size_t comma = c.find(',');
      const std::size_t equals = c.find("Z = ");
      if (comma == std::string_view::npos || equals == std::string_view::npos || equals < comma) return std::nullopt;
      const auto number = number_in(c.substr(6, comma - 6));
      std::string_view z_text = c.substr(equals + 4);
      z_text = z_text.substr(0, z_text.find(','));
      const auto z = number_in(z_text);
      if (!number || !z) return std::nullopt;
      LayerMarker marker = make(Kind::kLayerStart, MarkerDialect::kSimplify3d, number);
      marker.z_mm = z;
      return marker;
    }
    default:
      return std::nullopt;
  }
}

}  // namespace layerscan::gcode
