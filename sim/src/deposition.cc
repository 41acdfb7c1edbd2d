#include "layerscan/sim/deposition.h"

#include <algorithm>
#include <cmath>
#include <cstdint>

#include "layerscan/common/error.h"

namespace layerscan::sim {
namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kEpsilon = 1e-9;

// Parameter interval [t0, t1] of a -> b inside the box (Liang-Barsky); false when the segment misses it.
bool clip_to_box(double ax, double ay, double bx, double by, const std::array<double, 4>& box, double& t0, double& t1) {
  t0 = 0.0;
  t1 = 1.0;
  const double d[2] = {bx - ax, by - ay};
  const double a[2] = {ax, ay};
  for (int axis = 0; axis < 2; ++axis) {
    const double low = box[static_cast<std::size_t>(axis)];
    const double high = box[static_cast<std::size_t>(axis + 2)];
    if (std::abs(d[axis]) < 1e-12) {
      if (a[axis] < low || a[axis] > high) return false;
      continue;
    }
    double enter = (low - a[axis]) / d[axis];
    double leave = (high - a[axis]) / d[axis];
    if (enter > leave) std::swap(enter, leave);
    t0 = std::max(t0, enter);
    t1 = std::min(t1, leave);
    if (t0 > t1) return false;
  }
  return true;
}

bool z_in(const PrintDefect& defect, double z_mm) {
  return z_mm >= defect.from_z_mm - 1e-6 && z_mm <= defect.to_z_mm + 1e-6;
}

}  // namespace

// ---------------------------------------------------------------------------------------------------------------
// Options

std::string DepositionOptions::check() const {
  if (!(bed_size_mm[0] > 0 && bed_size_mm[1] > 0 && bed_size_mm[0] <= 2000 && bed_size_mm[1] <= 2000))
    return "bed_size_mm must be in (0, 2000]";
  if (!(cell_mm >= 0.005 && cell_mm <= 0.1)) return "cell_mm must be in [0.005, 0.1]";
  if ((bed_size_mm[0] / cell_mm) * (bed_size_mm[1] / cell_mm) > 6e7)
    return "bed_size_mm / cell_mm gives more than 60 million cells";
  if (!(filament_diameter_mm > 0.1 && filament_diameter_mm <= 5)) return "filament_diameter_mm must be in (0.1, 5]";
  if (!(bead_width_mm >= 0.1 && bead_width_mm <= 3)) return "bead_width_mm must be in [0.1, 3]";
  if (!(contact_gap_mm > 0 && contact_gap_mm <= 10)) return "contact_gap_mm must be in (0, 10]";
  if (!(max_bridge_mm >= 0 && max_bridge_mm <= 1000)) return "max_bridge_mm must be in [0, 1000]";
  if (!(spread_factor >= 1 && spread_factor <= 10)) return "spread_factor must be in [1, 10]";
  if (!(station_mm >= 0.01 && station_mm <= 10)) return "station_mm must be in [0.01, 10]";
  if (!(max_pile_mm >= 0 && max_pile_mm <= 10)) return "max_pile_mm must be in [0, 10]";
  if (!(std::abs(bed_tilt_mm[0]) <= 10 && std::abs(bed_tilt_mm[1]) <= 10)) return "bed_tilt_mm must be within +-10";
  if (!(std::abs(bed_warp_mm) <= 10)) return "bed_warp_mm must be within +-10";
  if (!(surface_texture_mm >= 0 && surface_texture_mm <= 1)) return "surface_texture_mm must be in [0, 1]";
  if (!(surface_texture_scale_mm >= 0.05 && surface_texture_scale_mm <= 20))
    return "surface_texture_scale_mm must be in [0.05, 20]";
  return {};
}

DepositionOptions DepositionOptions::from_config(const ConfigNode& root) {
  DepositionOptions options;
  const ConfigNode machine = root["machine"];
  if (const auto size = machine.numbers_if("bed_size_mm")) {
    if (size->size() != 2) machine.fail("bed_size_mm", "expected [x, y]");
    options.bed_size_mm = {(*size)[0], (*size)[1]};
  }
  options.filament_diameter_mm = machine.number_in_or("filament_diameter_mm", 0.1, 5.0, options.filament_diameter_mm);
  const ConfigNode section = root["virtual_printer"]["deposition"];
  options.cell_mm = section.number_in_or("cell_mm", 0.005, 0.1, options.cell_mm);
  options.bead_width_mm = section.number_in_or("bead_width_mm", 0.1, 3.0, options.bead_width_mm);
  options.contact_gap_mm = section.number_in_or("contact_gap_mm", 0.01, 10.0, options.contact_gap_mm);
  options.max_bridge_mm = section.number_in_or("max_bridge_mm", 0.0, 1000.0, options.max_bridge_mm);
  options.spread_factor = section.number_in_or("spread_factor", 1.0, 10.0, options.spread_factor);
  options.station_mm = section.number_in_or("station_mm", 0.01, 10.0, options.station_mm);
  options.max_pile_mm = section.number_in_or("max_pile_mm", 0.0, 10.0, options.max_pile_mm);
  if (const auto tilt = section.numbers_if("bed_tilt_mm")) {
    if (tilt->size() != 2) section.fail("bed_tilt_mm", "expected [x, y]");
    options.bed_tilt_mm = {(*tilt)[0], (*tilt)[1]};
  }
  options.bed_warp_mm = section.number_in_or("bed_warp_mm", -10.0, 10.0, options.bed_warp_mm);
  options.surface_texture_mm = section.number_in_or("surface_texture_mm", 0.0, 1.0, options.surface_texture_mm);
  options.surface_texture_scale_mm =
      section.number_in_or("surface_texture_scale_mm", 0.05, 20.0, options.surface_texture_scale_mm);
  if (const std::string problem = options.check(); !problem.empty()) {
    throw ConfigError(root.file() + ": virtual_printer.deposition: " + problem);
  }
  return options;
}

// ---------------------------------------------------------------------------------------------------------------
// Defect specs

std::string to_string(PrintDefectType type) {
  switch (type) {
    case PrintDefectType::kSkippedExtrusion:
      return "skip";
    case PrintDefectType::kExtrusionFactor:
      return "factor";
    case PrintDefectType::kLayerShift:
      return "shift";
    case PrintDefectType::kBlob:
      return "blob";
    case PrintDefectType::kDetachedPart:
      return "detach";
  }
  return "unknown";
}

namespace {

std::string_view trimmed(std::string_view text) {
  while (!text.empty() && (text.front() == ' ' || text.front() == '\t')) text.remove_prefix(1);
  while (!text.empty() && (text.back() == ' ' || text.back() == '\t')) text.remove_suffix(1);
  return text;
}

std::vector<std::string_view> split(std::string_view text, char separator) {
  std::vector<std::string_view> parts;
  std::size_t start = 0;
  while (true) {
    const std::size_t end = text.find(separator, start);
    parts.push_back(trimmed(text.substr(start, end == std::string_view::npos ? std::string_view::npos : end - start)));
    if (end == std::string_view::npos) break;
    start = end + 1;
  }
  return parts;
}

class DefectEntryParser {
 public:
  DefectEntryParser(std::size_t number, std::string_view entry) {
    prefix_ = "--defects: entry ";
    prefix_ += std::to_string(number);
    prefix_ += " \"";
    prefix_ += entry;
    prefix_ += "\": ";
  }
  [[noreturn]] void fail(const std::string& problem) const {
    std::string message = prefix_;
    message += problem;
    throw ConfigError(message);
  }
  double number(std::string_view key, std::string_view text) const {
    const std::string value(text);
    try {
      std::size_t used = 0;
      const double parsed = std::stod(value, &used);
      if (used != value.size() || !std::isfinite(parsed)) throw std::invalid_argument(value);
      return parsed;
    } catch (const std::exception&) {
      std::string problem(key);
      problem += ": \"";
      problem += value;
      problem += "\" is not a number";
      fail(problem);
    }
  }
  std::vector<double> numbers(std::string_view key, std::string_view text, std::size_t count) const {
    const auto parts = split(text, '/');
    if (parts.size() != count) {
      std::string problem(key);
      problem += ": expected ";
      problem += std::to_string(count);
      problem += " numbers separated by '/'";
      fail(problem);
    }
    std::vector<double> values;
    for (const auto part : parts) values.push_back(number(key, part));
    return values;
  }

 private:
  std::string prefix_;
};

}  // namespace

std::vector<PrintDefect> parse_print_defects(std::string_view spec) {
  std::vector<PrintDefect> defects;
  std::size_t number = 0;
  for (const std::string_view entry : split(spec, ';')) {
    if (entry.empty()) continue;
    ++number;
    const DefectEntryParser parser(number, entry);
    const std::size_t colon = entry.find(':');
    const std::string_view type_name = trimmed(entry.substr(0, colon));
    PrintDefect defect;
    if (type_name == "skip") {
      defect.type = PrintDefectType::kSkippedExtrusion;
    } else if (type_name == "factor") {
      defect.type = PrintDefectType::kExtrusionFactor;
    } else if (type_name == "shift") {
      defect.type = PrintDefectType::kLayerShift;
    } else if (type_name == "blob") {
      defect.type = PrintDefectType::kBlob;
    } else if (type_name == "detach") {
      defect.type = PrintDefectType::kDetachedPart;
    } else {
      std::string problem = "unknown defect \"";
      problem += type_name;
      problem += "\" (known: skip, factor, shift, blob, detach)";
      parser.fail(problem);
    }
    bool has_z = false, has_box = false, has_factor = false, has_shift = false, has_at = false;
    const std::string_view fields = colon == std::string_view::npos ? std::string_view() : entry.substr(colon + 1);
    for (const std::string_view field : split(fields, ',')) {
      if (field.empty()) continue;
      const std::size_t equals = field.find('=');
      if (equals == std::string_view::npos) {
        std::string problem = "\"";
        problem += field;
        problem += "\": expected key=value";
        parser.fail(problem);
      }
      const std::string_view key = trimmed(field.substr(0, equals));
      const std::string_view value = trimmed(field.substr(equals + 1));
      const PrintDefectType type = defect.type;
      auto allowed = [&](std::initializer_list<PrintDefectType> types, const char* known) {
        if (std::find(types.begin(), types.end(), type) != types.end()) return;
        std::string problem = "field \"";
        problem += key;
        problem += "\" does not apply to ";
        problem += to_string(type);
        problem += " (its fields: ";
        problem += known;
        problem += ")";
        parser.fail(problem);
      };
      const char* known = type == PrintDefectType::kSkippedExtrusion  ? "z, box"
                          : type == PrintDefectType::kExtrusionFactor ? "z, box, factor"
                          : type == PrintDefectType::kLayerShift      ? "z, dx, dy"
                          : type == PrintDefectType::kBlob            ? "z, at, d, h"
                                                                      : "z, box";
      if (key == "z") {
        // "A" (from A on) or "A-B"; the dash after the first character separates.
        const std::size_t dash = value.find('-', 1);
        defect.from_z_mm = parser.number("z", value.substr(0, dash));
        if (dash != std::string_view::npos) {
          defect.to_z_mm = parser.number("z", value.substr(dash + 1));
          if (defect.to_z_mm < defect.from_z_mm) parser.fail("z: the range's end is below its start");
        }
        if (defect.from_z_mm < 0) parser.fail("z: must be >= 0");
        has_z = true;
      } else if (key == "box") {
        allowed({PrintDefectType::kSkippedExtrusion, PrintDefectType::kExtrusionFactor, PrintDefectType::kDetachedPart},
                known);
        const auto box = parser.numbers("box", value, 4);
        if (!(box[0] < box[2] && box[1] < box[3])) parser.fail("box: expected xmin/ymin/xmax/ymax with min < max");
        defect.region_mm = {box[0], box[1], box[2], box[3]};
        has_box = true;
      } else if (key == "factor") {
        allowed({PrintDefectType::kExtrusionFactor}, known);
        defect.factor = parser.number("factor", value);
        if (!(defect.factor >= 0.0 && defect.factor <= 10.0)) parser.fail("factor: must be in [0, 10]");
        has_factor = true;
      } else if (key == "dx" || key == "dy") {
        allowed({PrintDefectType::kLayerShift}, known);
        const double shift = parser.number(key, value);
        if (std::abs(shift) > 100.0) parser.fail(std::string(key) + ": must be within +-100 mm");
        defect.shift_mm[key == "dx" ? 0 : 1] = shift;
        has_shift = true;
      } else if (key == "at") {
        allowed({PrintDefectType::kBlob}, known);
        const auto at = parser.numbers("at", value, 2);
        defect.centre_mm = {at[0], at[1]};
        has_at = true;
      } else if (key == "d" || key == "h") {
        allowed({PrintDefectType::kBlob}, known);
        const double size = parser.number(key, value);
        if (!(size > 0.0 && size <= 100.0)) parser.fail(std::string(key) + ": must be in (0, 100] mm");
        (key == "d" ? defect.diameter_mm : defect.height_mm) = size;
      } else {
        std::string problem = "unknown field \"";
        problem += key;
        problem += "\" (";
        problem += to_string(type);
        problem += " takes: ";
        problem += known;
        problem += ")";
        parser.fail(problem);
      }
    }
    switch (defect.type) {
      case PrintDefectType::kSkippedExtrusion:
        if (!has_z && !has_box) parser.fail("skip needs z=A-B and/or box=xmin/ymin/xmax/ymax");
        break;
      case PrintDefectType::kExtrusionFactor:
        if (!has_factor) parser.fail("factor needs factor=F");
        break;
      case PrintDefectType::kLayerShift:
        if (!has_z || !has_shift) parser.fail("shift needs z=A and dx= and/or dy=");
        break;
      case PrintDefectType::kBlob:
        if (!has_z || !has_at) parser.fail("blob needs z=A and at=x/y");
        break;
      case PrintDefectType::kDetachedPart:
        if (!has_z || !has_box) parser.fail("detach needs z=A and box=xmin/ymin/xmax/ymax");
        break;
    }
    defects.push_back(defect);
  }
  return defects;
}

// ---------------------------------------------------------------------------------------------------------------
// Model

DepositionModel::DepositionModel(DepositionOptions options, std::vector<PrintDefect> defects)
    : options_(std::move(options)), defects_(std::move(defects)), fired_(defects_.size(), false) {
  if (const std::string problem = options_.check(); !problem.empty()) throw ConfigError("deposition: " + problem);
  const int columns = static_cast<int>(std::ceil(options_.bed_size_mm[0] / options_.cell_mm - 1e-9));
  const int rows = static_cast<int>(std::ceil(options_.bed_size_mm[1] / options_.cell_mm - 1e-9));
  field_.create(rows, columns);
  for (int r = 0; r < rows; ++r) {
    float* row = field_[r];
    for (int c = 0; c < columns; ++c) {
      row[c] = static_cast<float>(bed_height((c + 0.5) * options_.cell_mm, (r + 0.5) * options_.cell_mm));
    }
  }
  recompute_max_locked();
}

const DepositionOptions& DepositionModel::options() const { return options_; }

double DepositionModel::bed_height(double x_mm, double y_mm) const {
  const double u = x_mm / options_.bed_size_mm[0] - 0.5;  // -0.5 .. 0.5 across the bed
  const double v = y_mm / options_.bed_size_mm[1] - 0.5;
  return options_.bed_tilt_mm[0] * u + options_.bed_tilt_mm[1] * v +
         options_.bed_warp_mm * (1.0 - 2.0 * (u * u + v * v));
}

void DepositionModel::recompute_max_locked() {
  double low = 0.0, high = 0.0;
  cv::minMaxLoc(field_, &low, &high);
  max_height_mm_ = std::max(0.0, high);
}

double DepositionModel::sample_locked(double x_mm, double y_mm) const {
  if (!(x_mm >= 0.0 && y_mm >= 0.0 && x_mm < options_.bed_size_mm[0] && y_mm < options_.bed_size_mm[1])) return 0.0;
  const double fx = x_mm / options_.cell_mm - 0.5;
  const double fy = y_mm / options_.cell_mm - 0.5;
  const int c0 = static_cast<int>(std::floor(fx));
  const int r0 = static_cast<int>(std::floor(fy));
  const double wx = fx - c0;
  const double wy = fy - r0;
  const int last_c = field_.cols - 1;
  const int last_r = field_.rows - 1;
  const int ca = std::clamp(c0, 0, last_c), cb = std::clamp(c0 + 1, 0, last_c);
  const int ra = std::clamp(r0, 0, last_r), rb = std::clamp(r0 + 1, 0, last_r);
  const double top = field_(ra, ca) * (1.0 - wx) + field_(ra, cb) * wx;
  const double bottom = field_(rb, ca) * (1.0 - wx) + field_(rb, cb) * wx;
  return top * (1.0 - wy) + bottom * wy;
}

double DepositionModel::height_at(double x_mm, double y_mm) const {
  std::lock_guard lock(mutex_);
  return sample_locked(x_mm, y_mm);
}

cv::Mat1f DepositionModel::heights() const {
  std::lock_guard lock(mutex_);
  return field_.clone();
}

double DepositionModel::max_height_mm() const {
  std::lock_guard lock(mutex_);
  return max_height_mm_;
}

AxesPosition DepositionModel::head_position() const {
  std::lock_guard lock(mutex_);
  AxesPosition position = commanded_;
  position.x_mm += offset_mm_[0];
  position.y_mm += offset_mm_[1];
  return position;
}

std::array<double, 2> DepositionModel::head_offset_mm() const {
  std::lock_guard lock(mutex_);
  return offset_mm_;
}

DepositionModel::Statistics DepositionModel::statistics() const {
  std::lock_guard lock(mutex_);
  return statistics_;
}

// Value noise: standard normal values at the corners of a lattice surface_texture_scale_mm apart (a hash of the
// corner, so the relief is the same on every layer, print and run), interpolated smoothly between them.
double DepositionModel::texture_at(double x_mm, double y_mm) const {
  const double scale = options_.surface_texture_scale_mm;
  const double u = x_mm / scale, v = y_mm / scale;
  const double iu = std::floor(u), iv = std::floor(v);
  const auto corner = [](long long i, long long j) {
    std::uint64_t h =
        static_cast<std::uint64_t>(i) * 0x9E3779B97F4A7C15ull ^ static_cast<std::uint64_t>(j) * 0xC2B2AE3D27D4EB4Full;
    h ^= h >> 31;
    h *= 0xBF58476D1CE4E5B9ull;
    h ^= h >> 29;
    // Two uniform numbers to one standard normal (Box-Muller).
    const double a = (static_cast<double>(h >> 40) + 0.5) / 16777216.0;
    const double b = (static_cast<double>(h & 0xFFFFFF) + 0.5) / 16777216.0;
    return std::sqrt(-2.0 * std::log(a)) * std::cos(2.0 * M_PI * b);
  };
  const auto smooth = [](double t) { return t * t * (3.0 - 2.0 * t); };
  const double su = smooth(u - iu), sv = smooth(v - iv);
  const long long i = static_cast<long long>(iu), j = static_cast<long long>(iv);
  const double value = (corner(i, j) * (1 - su) + corner(i + 1, j) * su) * (1 - sv) +
                       (corner(i, j + 1) * (1 - su) + corner(i + 1, j + 1) * su) * sv;
  // Interpolation narrows the spread of the corner values (to about 0.7 of it): scaled back to the one asked for.
  return options_.surface_texture_mm * value / 0.7;
}

void DepositionModel::with_surface(const std::function<void(const HeightField&)>& f) const {
  std::lock_guard lock(mutex_);
  const bool textured = options_.surface_texture_mm > 0.0;
  const HeightField surface{[this, textured](double x_mm, double y_mm) {
                              const double height = sample_locked(x_mm, y_mm);
                              // Over the plastic only: the bare bed is the reference's, smooth.
                              if (!textured || height <= bed_height(x_mm, y_mm) + 0.05) return height;
                              return height + texture_at(x_mm, y_mm);
                            },
                            max_height_mm_ + 4.0 * options_.surface_texture_mm};
  f(surface);
}

void DepositionModel::on_reset() {
  std::lock_guard lock(mutex_);
  commanded_ = AxesPosition{};  // Marlin restarts at 0 wherever the head is; G28 will find it
  anchored_ = false;
  free_length_mm_ = 0.0;
}

void DepositionModel::fire_one_shot_locked(double z_mm, bool extruding) {
  for (std::size_t i = 0; i < defects_.size(); ++i) {
    const PrintDefect& defect = defects_[i];
    if (fired_[i] || z_mm < defect.from_z_mm - 1e-6) continue;
    if (defect.type == PrintDefectType::kLayerShift) {
      // With z=A-B the steps are lost at a move in that range only (not on a scan or travel above it).
      if (z_mm > defect.to_z_mm + 1e-6) continue;
      offset_mm_[0] += defect.shift_mm[0];
      offset_mm_[1] += defect.shift_mm[1];
    } else if (extruding && defect.type == PrintDefectType::kBlob) {
      add_blob_locked(defect);
    } else if (extruding && defect.type == PrintDefectType::kDetachedPart) {
      detach_locked(defect);
    } else {
      continue;
    }
    fired_[i] = true;
    statistics_.defects_fired.push_back(defect.type);
  }
}

void DepositionModel::add_blob_locked(const PrintDefect& blob) {
  const double radius = blob.diameter_mm / 2.0;
  const double base = sample_locked(blob.centre_mm[0], blob.centre_mm[1]);
  const double cell = options_.cell_mm;
  const int c0 = std::max(0, static_cast<int>(std::floor((blob.centre_mm[0] - radius) / cell)));
  const int c1 = std::min(field_.cols - 1, static_cast<int>(std::floor((blob.centre_mm[0] + radius) / cell)));
  const int r0 = std::max(0, static_cast<int>(std::floor((blob.centre_mm[1] - radius) / cell)));
  const int r1 = std::min(field_.rows - 1, static_cast<int>(std::floor((blob.centre_mm[1] + radius) / cell)));
  for (int r = r0; r <= r1; ++r) {
    for (int c = c0; c <= c1; ++c) {
      const double dx = (c + 0.5) * cell - blob.centre_mm[0];
      const double dy = (r + 0.5) * cell - blob.centre_mm[1];
      const double q = 1.0 - (dx * dx + dy * dy) / (radius * radius);
      if (q < 0.0) continue;
      const float dome = static_cast<float>(base + blob.height_mm * std::sqrt(q));
      field_(r, c) = std::max(field_(r, c), dome);
      max_height_mm_ = std::max(max_height_mm_, static_cast<double>(field_(r, c)));
    }
  }
}

void DepositionModel::detach_locked(const PrintDefect& detach) {
  const double cell = options_.cell_mm;
  for (int r = 0; r < field_.rows; ++r) {
    for (int c = 0; c < field_.cols; ++c) {
      const double x = (c + 0.5) * cell, y = (r + 0.5) * cell;
      if (detach.in_region(x, y)) field_(r, c) = static_cast<float>(bed_height(x, y));
    }
  }
  recompute_max_locked();
  anchored_ = false;
}

void DepositionModel::on_move(const PlannedMove& move) {
  std::lock_guard lock(mutex_);
  ++statistics_.moves;
  if (move.homing) {
    // The endstops give the true position back: lost steps are forgotten.
    commanded_ = move.to;
    offset_mm_ = {0.0, 0.0};
    anchored_ = false;
    return;
  }
  commanded_ = move.to;
  fire_one_shot_locked(move.to.z_mm, false);
  const double ax = move.from.x_mm + offset_mm_[0], ay = move.from.y_mm + offset_mm_[1];
  const double bx = move.to.x_mm + offset_mm_[0], by = move.to.y_mm + offset_mm_[1];
  const double length = std::hypot(bx - ax, by - ay);
  const double extruded_mm = move.to.e_mm - move.from.e_mm;
  if (length < 1e-6 || extruded_mm <= kEpsilon) {
    // Travel (or a Z move) breaks the strand; an extruder-only move (retract, unretract) does not.
    if (length >= 1e-6 || std::abs(move.to.z_mm - move.from.z_mm) > 1e-9) {
      anchored_ = false;
      free_length_mm_ = 0.0;
    }
    return;
  }
  const double z = move.to.z_mm;
  fire_one_shot_locked(z, true);
  ++statistics_.extruding_moves;
  const double filament_area = kPi * options_.filament_diameter_mm * options_.filament_diameter_mm / 4.0;
  const double area_mm2 = extruded_mm * filament_area / length;

  // Split the path where skip/factor regions begin and end, then give each piece its flow factor.
  std::vector<double> cuts{0.0, 1.0};
  for (const PrintDefect& defect : defects_) {
    if (defect.type != PrintDefectType::kSkippedExtrusion && defect.type != PrintDefectType::kExtrusionFactor) continue;
    if (!z_in(defect, z)) continue;
    double t0 = 0.0, t1 = 1.0;
    if (clip_to_box(ax, ay, bx, by, defect.region_mm, t0, t1)) {
      cuts.push_back(t0);
      cuts.push_back(t1);
    }
  }
  std::sort(cuts.begin(), cuts.end());
  for (std::size_t i = 0; i + 1 < cuts.size(); ++i) {
    const double t0 = cuts[i], t1 = cuts[i + 1];
    if (t1 - t0 < 1e-9) continue;
    const double tm = 0.5 * (t0 + t1);
    const double mx = ax + (bx - ax) * tm, my = ay + (by - ay) * tm;
    double factor = 1.0;
    for (const PrintDefect& defect : defects_) {
      if (!z_in(defect, z) || !defect.in_region(mx, my)) continue;
      if (defect.type == PrintDefectType::kSkippedExtrusion) factor = 0.0;
      if (defect.type == PrintDefectType::kExtrusionFactor) factor *= defect.factor;
    }
    const double x0 = ax + (bx - ax) * t0, y0 = ay + (by - ay) * t0;
    const double x1 = ax + (bx - ax) * t1, y1 = ay + (by - ay) * t1;
    if (factor <= 0.0) {
      anchored_ = false;  // nothing leaves the nozzle: no strand to carry on
      free_length_mm_ = 0.0;
      continue;
    }
    deposit_locked(x0, y0, x1, y1, z, area_mm2 * factor);
  }
}

void DepositionModel::deposit_locked(double ax, double ay, double bx, double by, double z, double area_mm2) {
  const double length = std::hypot(bx - ax, by - ay);
  const int stations = std::max(1, static_cast<int>(std::ceil(length / options_.station_mm)));
  for (int i = 0; i < stations; ++i) {
    const double t0 = static_cast<double>(i) / stations, t1 = static_cast<double>(i + 1) / stations;
    deposit_station_locked(ax + (bx - ax) * t0, ay + (by - ay) * t0, ax + (bx - ax) * t1, ay + (by - ay) * t1, z,
                           area_mm2 * length / stations, i == 0, i == stations - 1);
  }
  statistics_.extruded_volume_mm3 += area_mm2 * length;
}

void DepositionModel::deposit_station_locked(double ax, double ay, double bx, double by, double z, double volume_mm3,
                                             bool first_station, bool last_station) {
  const double cell = options_.cell_mm;
  const double cell_area = cell * cell;
  const double half_width = options_.bead_width_mm / 2.0;
  const double reach = options_.spread_factor * half_width;
  const double dx = bx - ax, dy = by - ay;
  const double length = std::max(std::hypot(dx, dy), 1e-9);
  const double length_squared = std::max(dx * dx + dy * dy, 1e-18);
  const double area_mm2 = volume_mm3 / length;  // cross-section A
  const int c0 = std::max(0, static_cast<int>(std::floor((std::min(ax, bx) - reach) / cell)));
  const int c1 = std::min(field_.cols - 1, static_cast<int>(std::floor((std::max(ax, bx) + reach) / cell)));
  const int r0 = std::max(0, static_cast<int>(std::floor((std::min(ay, by) - reach) / cell)));
  const int r1 = std::min(field_.rows - 1, static_cast<int>(std::floor((std::max(ay, by) + reach) / cell)));
  // Cells beside this piece of path (stations tile their move: half-open spans) are keyed by their distance to
  // it; the round caps beyond the move's ends by distance + reach, so they only count where no span cell does.
  scratch_.clear();
  bool contact = false;
  double nearest_mm = 1e9, nearest_gap_mm = 0.0;
  for (int r = r0; r <= r1; ++r) {
    const double y = (r + 0.5) * cell;
    for (int c = c0; c <= c1; ++c) {
      const double x = (c + 0.5) * cell;
      const double along = ((x - ax) * dx + (y - ay) * dy) / length_squared;
      const double t = std::clamp(along, 0.0, 1.0);
      const double distance = std::hypot(x - (ax + t * dx), y - (ay + t * dy));
      if (distance > reach) continue;
      const bool in_span = along >= 0.0 && (along < 1.0 || (last_station && along <= 1.0));
      if (!in_span && !((along < 0.0 && first_station) || (along > 1.0 && last_station))) continue;
      const double gap = z - field_(r, c);
      if (distance <= half_width && gap <= options_.contact_gap_mm) contact = true;
      if (in_span && distance < nearest_mm) {
        nearest_mm = distance;
        nearest_gap_mm = gap;
      }
      scratch_.emplace_back(static_cast<float>(in_span ? distance : distance + reach), r * field_.cols + c);
    }
  }
  if (scratch_.empty()) return;  // off the bed: the plastic is lost
  if (nearest_mm > half_width) {
    // A piece of path too short to hold a cell centre: its caps are all it has.
    for (auto& entry : scratch_) {
      if (entry.first > reach) entry.first -= static_cast<float>(reach);
    }
  }
  float* cells = field_[0];
  auto raise = [&](int index, double height) {
    cells[index] = static_cast<float>(height);
    max_height_mm_ = std::max(max_height_mm_, height);
  };
  // Spreads `volume` evenly over the cells keyed within `radius` that `accepts` (a pile, or fallen spaghetti).
  auto pile = [&](double volume, double radius, auto&& accepts) {
    int count = 0;
    for (const auto& [key, index] : scratch_) count += key <= radius && accepts(cells[index]) ? 1 : 0;
    if (count == 0) return false;
    const double rise = volume / (count * cell_area);
    for (const auto& [key, index] : scratch_) {
      if (key <= radius && accepts(cells[index])) raise(index, cells[index] + rise);
    }
    return true;
  };

  if (contact && nearest_gap_mm > options_.contact_gap_mm) {
    // The path runs over a hole (an infill gap under a solid layer) but the bead rests on its edge: it spans
    // the hole like a bridge, anchored there; the height field keeps its top.
    anchored_ = true;
    free_length_mm_ = 0.0;
    for (const auto& [key, index] : scratch_) {
      if (key <= half_width) raise(index, std::max(static_cast<double>(cells[index]), z));
    }
    return;
  }
  if (contact) {
    anchored_ = true;
    free_length_mm_ = 0.0;
    // Squeezed into the gap under the nozzle: the bead is as wide as its cross-section over that gap, and fills
    // the cells in contact within that half-width to the nozzle. What the band has no room for piles up on it.
    constexpr double kMinimumGapMm = 0.02;
    const double gap = std::max(nearest_gap_mm, kMinimumGapMm);
    const double band = std::min(reach, area_mm2 / (2.0 * gap));
    double room_mm3 = 0.0;
    for (const auto& [key, index] : scratch_) {
      if (key > band) continue;
      const double old = cells[index];
      if (z - old > options_.contact_gap_mm || old >= z) continue;  // over an edge / already full
      room_mm3 += (z - old) * cell_area;
      raise(index, z);
    }
    // Cells are whole: the band's room is off by up to one cell row along the path either way, and that much
    // goes to (or comes from) the neighbouring line. Beyond it the surplus piles on the bead, not on anything
    // standing higher than the nozzle (a blob in the way smears it off).
    const double allowance_mm3 = 0.5 * cell * length * gap;
    double surplus_mm3 = volume_mm3 - room_mm3 - allowance_mm3;
    if (surplus_mm3 <= 0.0) return;
    // The surplus first runs over the edges beside the bead (into a hole, down a wall), nearest first ...
    for (const auto& [key, index] : scratch_) {
      const double old = cells[index];
      if (key > reach || z - old <= options_.contact_gap_mm) continue;
      const double take = std::min(surplus_mm3, (z - old) * cell_area);
      raise(index, old + take / cell_area);
      surplus_mm3 -= take;
      if (surplus_mm3 <= 0.0) return;
    }
    // ... then piles on the bead, at most max_pile_mm above the nozzle (which wipes off the rest).
    int count = 0;
    for (const auto& [key, index] : scratch_) {
      count += key <= half_width && cells[index] <= z + 1e-6 && z - cells[index] <= options_.contact_gap_mm;
    }
    if (count > 0) {
      const double rise = std::min(surplus_mm3 / (count * cell_area), options_.max_pile_mm);
      for (const auto& [key, index] : scratch_) {
        const double old = cells[index];
        if (key > half_width || old > z + 1e-6 || z - old > options_.contact_gap_mm) continue;
        const double top = std::min(old + rise, z + options_.max_pile_mm);
        surplus_mm3 -= (top - old) * cell_area;
        raise(index, top);
      }
    }
    if (surplus_mm3 > 0.0) statistics_.wiped_volume_mm3 += surplus_mm3;
    return;
  }
  if (anchored_ && free_length_mm_ + length <= options_.max_bridge_mm) {
    // A bridge: the strand hangs from the nozzle; the height field keeps its top, not the void below it.
    free_length_mm_ += length;
    for (const auto& [key, index] : scratch_) {
      if (key <= half_width) raise(index, std::max(static_cast<double>(cells[index]), z));
    }
    return;
  }
  // Nothing to hold the strand: it falls onto whatever is below.
  anchored_ = false;
  statistics_.fallen_volume_mm3 += volume_mm3;
  if (!pile(volume_mm3, half_width, [](double) { return true; })) statistics_.fallen_volume_mm3 -= volume_mm3;
}

// ---------------------------------------------------------------------------------------------------------------
// Fan-out

void FanoutObserver::add(FirmwareObserver* observer) {
  if (observer != nullptr) observers_.push_back(observer);
}

void FanoutObserver::on_command_executed(const ExecutedCommand& command) {
  for (FirmwareObserver* observer : observers_) observer->on_command_executed(command);
}

void FanoutObserver::on_move(const PlannedMove& move) {
  for (FirmwareObserver* observer : observers_) observer->on_move(move);
}

void FanoutObserver::on_reset() {
  for (FirmwareObserver* observer : observers_) observer->on_reset();
}

}  // namespace layerscan::sim
