#include "layerscan/gcode/machine_state.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <numbers>
#include <sstream>

#include "layerscan/common/config.h"

namespace layerscan::gcode {
namespace {

constexpr std::size_t kMaxStoredWarnings = 2000;
constexpr char kAxisLetters[] = {'X', 'Y', 'Z', 'E'};

std::array<double, 4> axis_values(const ConfigNode& node, const std::string& key, std::array<double, 4> fallback) {
  if (!node.has(key)) return fallback;
  const ConfigNode child = node[key];
  const char* names[] = {"x", "y", "z", "e"};
  for (int i = 0; i < 4; ++i) fallback[i] = child.number_in_or(names[i], 1e-6, 1e6, fallback[i]);
  return fallback;
}

// The axes (X, Y, Z, E, either case) a malformed line names after its G, its ';' comment and a leading line
// number left out; none when it is not a G command. The first 4096 bytes are looked at.
std::array<bool, 4> axes_named_by_malformed_move(std::string_view raw) {
  std::array<bool, 4> named{};
  std::string_view code = raw.substr(0, std::min<std::size_t>(raw.size(), 4096));
  if (const std::size_t semicolon = code.find(';'); semicolon != std::string_view::npos) {
    code = code.substr(0, semicolon);
  }
  std::size_t start = code.find_first_not_of(" \t");
  if (start != std::string_view::npos && (code[start] == 'N' || code[start] == 'n')) {
    start = code.find_first_of(" \t", start);
    if (start != std::string_view::npos) start = code.find_first_not_of(" \t", start);
  }
  if (start == std::string_view::npos || (code[start] != 'G' && code[start] != 'g')) return named;
  for (int axis = 0; axis < 4; ++axis) {
    const char upper = kAxisLetters[axis];
    const char lower = static_cast<char>(upper - 'A' + 'a');
    named[axis] =
        code.find(upper, start + 1) != std::string_view::npos || code.find(lower, start + 1) != std::string_view::npos;
  }
  return named;
}

}  // namespace

bool MachineState::e_relative(ExtruderModeRule rule) const {
  switch (rule) {
    case ExtruderModeRule::kMarlin:
      return e_override ? e_relative_flag : !absolute_xyz;
    case ExtruderModeRule::kKlipper:
      return e_relative_flag || !absolute_xyz;
    case ExtruderModeRule::kIndependent:
      return e_relative_flag;
  }
  return e_relative_flag;
}

bool Move::has_xyz_motion() const { return from[kX] != to[kX] || from[kY] != to[kY] || from[kZ] != to[kZ]; }

double Move::xyz_length_mm() const {
  if (kind == Kind::kArc) {
    const double planar = std::abs(sweep_rad) * radius_mm;
    const double helical = to[plane_axes[2]] - from[plane_axes[2]];
    return std::hypot(planar, helical);
  }
  return std::sqrt((to[kX] - from[kX]) * (to[kX] - from[kX]) + (to[kY] - from[kY]) * (to[kY] - from[kY]) +
                   (to[kZ] - from[kZ]) * (to[kZ] - from[kZ]));
}

std::size_t arc_segment_count(const Move& move, double max_segment_mm) {
  if (move.kind != Move::Kind::kArc) return 1;
  const double arc_length = std::abs(move.sweep_rad) * move.radius_mm;
  const double segments = std::floor(arc_length / (max_segment_mm > 0 ? max_segment_mm : 1.0)) + 1;
  if (!(segments < static_cast<double>(kMaxArcSegments))) return kMaxArcSegments;  // NaN included
  return static_cast<std::size_t>(segments);
}

std::string MachineProfile::check() const {
  std::ostringstream problems;
  for (int i = 0; i < 2; ++i) {
    if (!(bed_max_mm[i] > bed_min_mm[i])) problems << "bed size must be positive; ";
  }
  if (!(max_z_mm > 0)) problems << "max_z_mm must be positive; ";
  for (int i = 0; i < 3; ++i) {
    if (!(travel_max_mm[i] > travel_min_mm[i])) problems << "travel limits must be increasing; ";
  }
  if (!(filament_diameter_mm > 0.5 && filament_diameter_mm < 5)) problems << "filament_diameter_mm implausible; ";
  if (retract_length_mm < 0 || retract_length_mm > 20) problems << "retract_length_mm outside [0, 20]; ";
  if (!(arc_segment_mm > 0)) problems << "arc_segment_mm must be positive; ";
  if (!(max_arc_radius_mm > 0)) problems << "max_arc_radius_mm must be positive; ";
  if (max_arc_segments < 1 || max_arc_segments > kMaxArcSegments) {
    problems << "max_arc_segments must be in [1, " << kMaxArcSegments << "]; ";
  }
  return problems.str();
}

MachineProfile MachineProfile::from_config(const ConfigNode& machine) {
  MachineProfile profile;
  if (!machine.is_object()) machine.fail("", "missing (the \"machine\" section is required)");
  profile.name = machine.string_or("name", profile.name);
  if (auto bed = machine.numbers_if("bed_size_mm")) {
    // 10 m: larger than any printer, small enough that every grid over the bed stays bounded.
    if (bed->size() != 2 || !((*bed)[0] > 0 && (*bed)[0] <= 10000) || !((*bed)[1] > 0 && (*bed)[1] <= 10000)) {
      machine.fail("bed_size_mm", "expected [x, y], each in (0, 10000]");
    }
    profile.bed_max_mm = {profile.bed_min_mm[0] + (*bed)[0], profile.bed_min_mm[1] + (*bed)[1]};
  }
  if (auto origin = machine.numbers_if("bed_origin_mm")) {
    if (origin->size() != 2) machine.fail("bed_origin_mm", "expected [x, y]");
    const double width = profile.bed_max_mm[0] - profile.bed_min_mm[0];
    const double depth = profile.bed_max_mm[1] - profile.bed_min_mm[1];
    profile.bed_min_mm = {(*origin)[0], (*origin)[1]};
    profile.bed_max_mm = {(*origin)[0] + width, (*origin)[1] + depth};
  }
  profile.max_z_mm = machine.number_in_or("max_z_mm", 1, 2000, profile.max_z_mm);
  profile.travel_min_mm = {profile.bed_min_mm[0], profile.bed_min_mm[1], 0};
  profile.travel_max_mm = {profile.bed_max_mm[0], profile.bed_max_mm[1], profile.max_z_mm};
  if (auto travel_min = machine.numbers_if("travel_min_mm")) {
    if (travel_min->size() != 3) machine.fail("travel_min_mm", "expected [x, y, z]");
    profile.travel_min_mm = {(*travel_min)[0], (*travel_min)[1], (*travel_min)[2]};
  }
  if (auto travel_max = machine.numbers_if("travel_max_mm")) {
    if (travel_max->size() != 3) machine.fail("travel_max_mm", "expected [x, y, z]");
    profile.travel_max_mm = {(*travel_max)[0], (*travel_max)[1], (*travel_max)[2]};
  }
  if (auto home = machine.numbers_if("home_position_mm")) {
    if (home->size() != 3) machine.fail("home_position_mm", "expected [x, y, z]");
    profile.home_position_mm = {(*home)[0], (*home)[1], (*home)[2]};
  }
  MotionLimits& limits = profile.limits;
  limits.max_feedrate_mm_s = axis_values(machine, "max_feedrate_mm_s", limits.max_feedrate_mm_s);
  limits.max_acceleration_mm_s2 = axis_values(machine, "max_acceleration_mm_s2", limits.max_acceleration_mm_s2);
  limits.print_acceleration_mm_s2 =
      machine.number_in_or("print_acceleration_mm_s2", 1, 1e6, limits.print_acceleration_mm_s2);
  limits.retract_acceleration_mm_s2 =
      machine.number_in_or("retract_acceleration_mm_s2", 1, 1e6, limits.retract_acceleration_mm_s2);
  limits.travel_acceleration_mm_s2 =
      machine.number_in_or("travel_acceleration_mm_s2", 1, 1e6, limits.travel_acceleration_mm_s2);
  limits.junction_deviation_mm = machine.number_in_or("junction_deviation_mm", 0, 10, limits.junction_deviation_mm);
  profile.filament_diameter_mm = machine.number_in_or("filament_diameter_mm", 0.5, 5, profile.filament_diameter_mm);
  profile.arc_segment_mm = machine.number_in_or("arc_segment_mm", 0.01, 10, profile.arc_segment_mm);
  profile.max_arc_radius_mm = machine.number_in_or("max_arc_radius_mm", 1, 1e6, profile.max_arc_radius_mm);
  profile.max_arc_segments =
      static_cast<std::size_t>(machine.integer_in_or("max_arc_segments", 1, static_cast<long long>(kMaxArcSegments),
                                                     static_cast<long long>(profile.max_arc_segments)));

  const ConfigNode firmware = machine["firmware"];
  const bool g90_sets_e_mode = firmware.boolean_or("g90_sets_e_mode", true);
  profile.e_mode_rule = g90_sets_e_mode ? ExtruderModeRule::kMarlin : ExtruderModeRule::kIndependent;
  const std::string rule = firmware.choice_or("e_mode_rule", {"", "marlin", "klipper", "independent"}, "");
  if (rule == "marlin") profile.e_mode_rule = ExtruderModeRule::kMarlin;
  if (rule == "klipper") profile.e_mode_rule = ExtruderModeRule::kKlipper;
  if (rule == "independent") profile.e_mode_rule = ExtruderModeRule::kIndependent;
  profile.bare_g92_zeroes_all_axes = firmware.boolean_or("bare_g92_zeroes_all_axes", false);
  if (firmware.has("homing_commands")) {
    const nlohmann::json* list = firmware.json() == nullptr ? nullptr : &(*firmware.json())["homing_commands"];
    if (list == nullptr || !list->is_array()) firmware.fail("homing_commands", "expected an array of names");
    for (const auto& item : *list) {
      if (!item.is_string()) firmware.fail("homing_commands", "expected an array of names");
      profile.homing_commands.push_back(item.get<std::string>());
    }
  }
  const ConfigNode fw = firmware["firmware_retraction"];
  profile.firmware_retraction.length_mm = fw.number_in_or("length_mm", 0, 20, profile.firmware_retraction.length_mm);
  profile.firmware_retraction.feedrate_mm_min =
      60.0 * fw.number_in_or("feedrate_mm_s", 0.1, 1000, profile.firmware_retraction.feedrate_mm_min / 60.0);
  profile.firmware_retraction.z_lift_mm = fw.number_in_or("z_lift_mm", 0, 10, profile.firmware_retraction.z_lift_mm);
  profile.firmware_retraction.extra_restart_mm =
      fw.number_in_or("extra_restart_mm", -5, 5, profile.firmware_retraction.extra_restart_mm);
  profile.firmware_retraction.restart_feedrate_mm_min =
      60.0 *
      fw.number_in_or("restart_feedrate_mm_s", 0.1, 1000, profile.firmware_retraction.restart_feedrate_mm_min / 60.0);

  const ConfigNode retraction = machine["retraction"];
  profile.retract_length_mm = retraction.number_in_or("length_mm", 0, 20, profile.retract_length_mm);
  profile.retract_feedrate_mm_s = retraction.number_in_or("feedrate_mm_s", 0.1, 1000, profile.retract_feedrate_mm_s);
  profile.unretract_feedrate_mm_s =
      retraction.number_in_or("unretract_feedrate_mm_s", 0.1, 1000, profile.retract_feedrate_mm_s);
  const std::string problems = profile.check();
  if (!problems.empty()) machine.fail("", problems);
  return profile;
}

std::string describe_differences(const MachineState& a, const MachineState& b, double tolerance) {
  std::ostringstream out;
  auto near = [&](double x, double y) { return std::abs(x - y) <= tolerance * std::max(1.0, std::abs(x)); };
  for (int i = 0; i < 4; ++i) {
    if (a.position_known[i] != b.position_known[i]) out << kAxisLetters[i] << " known differs; ";
    if (a.position_known[i] && b.position_known[i] && !near(a.position[i], b.position[i])) {
      out << kAxisLetters[i] << " " << format_exact(a.position[i]) << " vs " << format_exact(b.position[i]) << "; ";
    }
  }
  for (int i = 0; i < 3; ++i) {
    if (!near(a.offset[i], b.offset[i]) || a.offset_known[i] != b.offset_known[i]) {
      out << kAxisLetters[i] << " offset differs; ";
    }
    if (a.homed[i] != b.homed[i]) out << kAxisLetters[i] << " homed differs; ";
  }
  if (a.absolute_xyz != b.absolute_xyz) out << "G90/G91 differs; ";
  if (a.e_relative_flag != b.e_relative_flag || a.e_override != b.e_override) out << "M82/M83 differs; ";
  if (a.inches != b.inches) out << "G20/G21 differs; ";
  if (a.plane != b.plane) out << "plane differs; ";
  if (!near(a.feedrate_mm_min, b.feedrate_mm_min)) {
    out << "feedrate " << a.feedrate_mm_min << " vs " << b.feedrate_mm_min << "; ";
  }
  if (a.tool != b.tool) out << "tool differs; ";
  if (!near(a.retracted_mm, b.retracted_mm)) {
    out << "retracted " << a.retracted_mm << " vs " << b.retracted_mm << "; ";
  }
  if (a.firmware_retracted != b.firmware_retracted) out << "G10/G11 state differs; ";
  if (!(a.firmware_retraction == b.firmware_retraction)) out << "M207/M208 differs; ";
  if (a.feedrate_percent != b.feedrate_percent || a.flow_percent != b.flow_percent) out << "M220/M221 differs; ";
  if (a.volumetric_diameter_mm != b.volumetric_diameter_mm) out << "M200 differs; ";
  if (a.hotend_target_c != b.hotend_target_c || a.bed_target_c != b.bed_target_c ||
      a.chamber_target_c != b.chamber_target_c) {
    out << "temperatures differ; ";
  }
  if (a.fan_speed != b.fan_speed) out << "fans differ; ";
  if (!(a.limits == b.limits)) out << "motion limits differ; ";
  return out.str();
}

Machine::Machine(MachineProfile profile) : profile_(std::move(profile)) {
  state_.firmware_retraction = profile_.firmware_retraction;
  state_.limits = profile_.limits;
}

void Machine::warn(std::size_t line, Warning::Kind kind, std::string message) {
  ++warning_count_;
  if (warnings_.size() < kMaxStoredWarnings) warnings_.push_back({line, kind, std::move(message)});
}

void Machine::lose_position(int axis, std::size_t line_number) {
  state_.position_known[axis] = false;
  position_lost_line_ = line_number;
}

double Machine::e_to_filament(double e_mm) const {
  if (state_.volumetric_diameter_mm <= 0) return e_mm;
  const double radius = state_.volumetric_diameter_mm / 2.0;
  return e_mm / (std::numbers::pi * radius * radius);
}

void Machine::account_e(double e_filament_mm) {
  if (e_filament_mm < 0) {
    state_.retracted_mm -= e_filament_mm;
  } else if (e_filament_mm > 0) {
    state_.retracted_mm = std::max(0.0, state_.retracted_mm - e_filament_mm);
    if (state_.retracted_mm < 1e-9) state_.retracted_mm = 0.0;
  }
}

void Machine::out_of_bounds(std::size_t line_number, std::string message) {
  if (out_of_bounds_count_++ == 0) first_out_of_bounds_line_ = line_number;
  warn(line_number, Warning::Kind::kOutOfBounds, std::move(message));
}

void Machine::check_bounds(std::size_t line_number) {
  constexpr double kTolerance = 1e-3;
  for (int axis = 0; axis < 3; ++axis) {
    if (!state_.position_known[axis]) continue;
    const double where = state_.machine(static_cast<Axis>(axis));
    if (where < profile_.travel_min_mm[axis] - kTolerance || where > profile_.travel_max_mm[axis] + kTolerance) {
      std::ostringstream message;
      message << "move to " << kAxisLetters[axis] << "=" << format_fixed(where, 3) << " outside the machine ["
              << format_fixed(profile_.travel_min_mm[axis], 3) << ", " << format_fixed(profile_.travel_max_mm[axis], 3)
              << "]";
      out_of_bounds(line_number, message.str());
    }
  }
}

// The arc in move_ against the machine: its radius, the box its sweep covers (not only its end points, which
// check_bounds saw) and the chords it needs. Returns false (with an out-of-bounds warning) when it is refused.
bool Machine::check_arc(std::size_t line_number) {
  const int a = move_.plane_axes[0];
  const int b = move_.plane_axes[1];
  if (!(move_.radius_mm <= profile_.max_arc_radius_mm)) {
    out_of_bounds(line_number, "arc radius " + format_fixed(move_.radius_mm, 3) +
                                   " mm is beyond the machine's limit (" + format_fixed(profile_.max_arc_radius_mm, 3) +
                                   " mm, machine.max_arc_radius_mm)");
    return false;
  }
  const std::size_t segments = arc_segment_count(move_, profile_.arc_segment_mm);
  if (segments > profile_.max_arc_segments) {
    out_of_bounds(line_number, "arc of " + format_fixed(std::abs(move_.sweep_rad) * move_.radius_mm, 1) + " mm needs " +
                                   std::to_string(segments) + " chords of " + format_fixed(profile_.arc_segment_mm, 3) +
                                   " mm, more than machine.max_arc_segments (" +
                                   std::to_string(profile_.max_arc_segments) + ")");
    return false;
  }
  if (!state_.position_known[a] || !state_.position_known[b]) return true;
  // The swept box: the end points and every quadrant point (0, 90, 180, 270 degrees) the sweep passes.
  constexpr double kTwoPi = 2 * std::numbers::pi;
  const double start_angle = std::atan2(move_.from[b] - move_.centre[1], move_.from[a] - move_.centre[0]);
  std::array<double, 2> low{std::min(move_.from[a], move_.to[a]), std::min(move_.from[b], move_.to[b])};
  std::array<double, 2> high{std::max(move_.from[a], move_.to[a]), std::max(move_.from[b], move_.to[b])};
  for (int quadrant = 0; quadrant < 4; ++quadrant) {
    const double angle = quadrant * std::numbers::pi / 2;
    double travelled = move_.sweep_rad > 0 ? angle - start_angle : start_angle - angle;
    travelled = std::fmod(std::fmod(travelled, kTwoPi) + kTwoPi, kTwoPi);
    if (travelled > std::abs(move_.sweep_rad)) continue;
    const double point[2] = {move_.centre[0] + move_.radius_mm * std::cos(angle),
                             move_.centre[1] + move_.radius_mm * std::sin(angle)};
    for (int i = 0; i < 2; ++i) {
      low[i] = std::min(low[i], point[i]);
      high[i] = std::max(high[i], point[i]);
    }
  }
  constexpr double kTolerance = 1e-3;
  const int axes[2] = {a, b};
  for (int i = 0; i < 2; ++i) {
    const int axis = axes[i];
    // In machine coordinates, as move_ is; travel limits are machine coordinates too.
    double outside = 0.0;
    if (low[i] < profile_.travel_min_mm[axis] - kTolerance) {
      outside = low[i];
    } else if (high[i] > profile_.travel_max_mm[axis] + kTolerance) {
      outside = high[i];
    } else {
      continue;
    }
    out_of_bounds(line_number, "arc sweeps to " + std::string(1, kAxisLetters[axis]) + "=" + format_fixed(outside, 3) +
                                   " outside the machine [" + format_fixed(profile_.travel_min_mm[axis], 3) + ", " +
                                   format_fixed(profile_.travel_max_mm[axis], 3) + "] (radius " +
                                   format_fixed(move_.radius_mm, 3) + " mm)");
    return false;
  }
  return true;
}

void Machine::linear_move(const Line& line, std::size_t line_number, bool rapid) {
  move_.rapid = rapid;
  for (int axis = 0; axis < 4; ++axis) {
    move_.from[axis] = axis < 3 ? state_.machine(static_cast<Axis>(axis)) : state_.position[kE];
  }
  if (const auto f = line.number_of('F')) {
    if (*f > 0) {
      state_.feedrate_mm_min = linear_units(*f);
    } else {
      warn(line_number, Warning::Kind::kMalformed, "feedrate F must be positive: F ignored");
    }
  }
  bool moved = false;
  double e_delta = 0.0;
  for (int axis = 0; axis < 4; ++axis) {
    const Word* word = line.find(kAxisLetters[axis]);
    if (word == nullptr) continue;
    if (!word->has_number) {
      warn(line_number, Warning::Kind::kMalformed,
           std::string(1, kAxisLetters[axis]) + " without a value: that axis is not moved");
      continue;
    }
    const double value = linear_units(word->value);
    const bool relative = axis == kE ? state_.e_relative(profile_.e_mode_rule) : !state_.absolute_xyz;
    if (relative) {
      if (axis == kE) e_delta = value;
      state_.position[axis] += value;
    } else {
      if (axis == kE) e_delta = value - state_.position[kE];
      state_.position[axis] = value;
      if (axis < 3 && state_.offset_known[axis]) state_.position_known[axis] = true;
    }
    moved = true;
  }
  if (!moved) return;
  move_.kind = Move::Kind::kLinear;
  for (int axis = 0; axis < 4; ++axis) {
    move_.to[axis] = axis < 3 ? state_.machine(static_cast<Axis>(axis)) : state_.position[kE];
  }
  move_.e_filament_mm = e_to_filament(e_delta);
  move_.feedrate_mm_min = state_.feedrate_mm_min;
  account_e(move_.e_filament_mm);
  check_bounds(line_number);
}

void Machine::arc_move(const Line& line, std::size_t line_number, bool clockwise) {
  int a = kX, b = kY, h = kZ;
  char offset_a = 'I', offset_b = 'J';
  if (state_.plane == 18) {
    a = kZ, b = kX, h = kY;
    offset_a = 'K', offset_b = 'I';
  } else if (state_.plane == 19) {
    a = kY, b = kZ, h = kX;
    offset_a = 'J', offset_b = 'K';
  }
  const auto r_word = line.number_of('R');
  const auto ia = line.number_of(offset_a);
  const auto ib = line.number_of(offset_b);
  if (r_word && (ia || ib)) {
    warn(line_number, Warning::Kind::kMalformed, "arc with both R and I/J/K: not executed");
    return;
  }
  if (!r_word && !ia && !ib) {
    warn(line_number, Warning::Kind::kMalformed, "arc without R or I/J/K: not executed");
    return;
  }
  if (!state_.position_known[a] || !state_.position_known[b]) {
    warn(line_number, Warning::Kind::kSuspicious, "arc from an unknown position: axes stay unknown");
  }
  const MachineState before = state_;
  linear_move(line, line_number, false);  // updates the end point, E, F and bounds like a G1
  if (move_.kind != Move::Kind::kLinear) {
    if (!r_word) {
      // Full circle in place: G2 I.. J.. without end point.
      move_.to = move_.from;
      move_.feedrate_mm_min = state_.feedrate_mm_min;
    } else {
      return;
    }
  }
  move_.kind = Move::Kind::kArc;
  move_.plane_axes = {a, b, h};
  const double start_a = before.position[a] + before.offset[a];
  const double start_b = before.position[b] + before.offset[b];
  const double end_a = move_.to[a];
  const double end_b = move_.to[b];
  double centre_a = 0, centre_b = 0;
  if (r_word) {
    const double r = linear_units(*r_word);
    const double dx = end_a - start_a, dy = end_b - start_b;
    const double chord = std::hypot(dx, dy);
    if (chord == 0 || std::abs(r) * 2 < chord - 1e-6) {
      warn(line_number, Warning::Kind::kMalformed, "arc radius R too small for its end point: treated as a line");
      move_.kind = Move::Kind::kLinear;
      return;
    }
    const double half = chord / 2;
    const double offset = std::sqrt(std::max(0.0, r * r - half * half));
    // Centre to the left of the chord for CCW small arcs; R < 0 asks for the arc larger than 180 degrees.
    double sign = clockwise ? -1.0 : 1.0;
    if (r < 0) sign = -sign;
    centre_a = start_a + dx / 2 - sign * offset * dy / chord;
    centre_b = start_b + dy / 2 + sign * offset * dx / chord;
  } else {
    centre_a = start_a + linear_units(ia.value_or(0.0));
    centre_b = start_b + linear_units(ib.value_or(0.0));
  }
  const double radius = std::hypot(start_a - centre_a, start_b - centre_b);
  const double end_radius = std::hypot(end_a - centre_a, end_b - centre_b);
  if (std::abs(radius - end_radius) > 0.05 + 0.001 * radius) {
    warn(line_number, Warning::Kind::kSuspicious,
         "arc end point is not on the circle (radius " + format_fixed(radius, 3) + " vs " +
             format_fixed(end_radius, 3) + ")");
  }
  const double start_angle = std::atan2(start_b - centre_b, start_a - centre_a);
  const double end_angle = std::atan2(end_b - centre_b, end_a - centre_a);
  double sweep = end_angle - start_angle;
  constexpr double kTwoPi = 2 * std::numbers::pi;
  if (clockwise) {
    if (sweep >= -1e-12) sweep -= kTwoPi;
  } else {
    if (sweep <= 1e-12) sweep += kTwoPi;
  }
  // Same start and end point: a full circle (the loops above already give +-2 pi).
  move_.centre = {centre_a, centre_b};
  move_.radius_mm = radius;
  move_.sweep_rad = sweep;
  // A refused arc counts as out of bounds; it is not expanded (a chord to its end point stands in for it).
  if (!check_arc(line_number)) move_.kind = Move::Kind::kLinear;
}

void Machine::home(const Line* line, std::size_t line_number) {
  (void)line_number;
  bool any = false;
  for (int axis = 0; axis < 3 && line != nullptr; ++axis) any = any || line->has(kAxisLetters[axis]);
  move_.kind = Move::Kind::kHome;
  for (int axis = 0; axis < 3; ++axis) move_.from[axis] = state_.machine(static_cast<Axis>(axis));
  move_.from[kE] = move_.to[kE] = state_.position[kE];
  for (int axis = 0; axis < 3; ++axis) {
    if (any && !line->has(kAxisLetters[axis])) continue;
    state_.homed[axis] = true;
    state_.offset[axis] = 0.0;
    state_.offset_known[axis] = true;
    state_.position[axis] = profile_.home_position_mm[axis];
    state_.position_known[axis] = true;
  }
  for (int axis = 0; axis < 3; ++axis) move_.to[axis] = state_.machine(static_cast<Axis>(axis));
}

void Machine::set_position(const Line& line, std::size_t line_number) {
  bool any = false;
  for (int axis = 0; axis < 4; ++axis) {
    const Word* word = line.find(kAxisLetters[axis]);
    if (word == nullptr) continue;
    if (!word->has_number) {
      warn(line_number, Warning::Kind::kMalformed,
           std::string("G92 ") + kAxisLetters[axis] + " without a value: not applied");
      continue;
    }
    any = true;
    const double value = linear_units(word->value);
    if (axis == kE) {
      state_.position[kE] = value;
      state_.position_known[kE] = true;
      continue;
    }
    if (state_.position_known[axis] && state_.offset_known[axis]) {
      state_.offset[axis] = state_.machine(static_cast<Axis>(axis)) - value;
    } else {
      state_.offset_known[axis] = false;  // the logical position is set, where the head is stays unknown
    }
    state_.position[axis] = value;
  }
  if (!any && line.word_count == 0) {
    if (profile_.bare_g92_zeroes_all_axes) {
      for (int axis = 0; axis < 3; ++axis) {
        if (state_.position_known[axis]) state_.offset[axis] = state_.machine(static_cast<Axis>(axis));
        state_.position[axis] = 0.0;
      }
      state_.position[kE] = 0.0;
    } else {
      warn(line_number, Warning::Kind::kSuspicious, "G92 without axes has no effect on this firmware");
    }
  }
}

void Machine::execute_m(const Line& line, std::size_t line_number) {
  auto tool_index = [&]() {
    const auto t = line.number_of('T');
    const int index = t ? static_cast<int>(*t) : state_.tool;
    return std::clamp(index, 0, 3);
  };
  switch (line.number) {
    case 17:
      break;
    case 18:
    case 84: {
      // Disabling steppers loses the position of those axes (they can be pushed by hand).
      if (line.has('S') && line.word_count == 1) break;  // M18 S<seconds>: idle timeout only
      bool any = false;
      for (int axis = 0; axis < 3; ++axis) any = any || line.has(kAxisLetters[axis]);
      for (int axis = 0; axis < 3; ++axis) {
        if (any && !line.has(kAxisLetters[axis])) continue;
        state_.homed[axis] = false;
        lose_position(axis, line_number);
      }
      break;
    }
    case 82:
    case 83:
      state_.e_relative_flag = line.number == 83;
      state_.e_override = profile_.e_mode_rule == ExtruderModeRule::kMarlin;
      break;
    case 104:
    case 109:
      if (const auto s = line.number_of('S'))
        state_.hotend_target_c[tool_index()] = *s;
      else if (const auto r = line.number_of('R'))
        state_.hotend_target_c[tool_index()] = *r;
      break;
    case 140:
    case 190:
      if (const auto s = line.number_of('S'))
        state_.bed_target_c = *s;
      else if (const auto r = line.number_of('R'))
        state_.bed_target_c = *r;
      break;
    case 141:
    case 191:
      if (const auto s = line.number_of('S')) state_.chamber_target_c = *s;
      break;
    case 106: {
      const int fan = std::clamp(static_cast<int>(line.number_of('P').value_or(0.0)), 0, 3);
      state_.fan_speed[fan] = std::clamp(line.number_of('S').value_or(255.0), 0.0, 255.0);
      break;
    }
    case 107: {
      const int fan = std::clamp(static_cast<int>(line.number_of('P').value_or(0.0)), 0, 3);
      state_.fan_speed[fan] = 0.0;
      break;
    }
    case 200:
      if (const auto d = line.number_of('D')) state_.volumetric_diameter_mm = *d > 0 ? *d : 0.0;
      if (const auto s = line.number_of('S'); s && *s == 0) state_.volumetric_diameter_mm = 0.0;
      break;
    case 201:
      for (int axis = 0; axis < 4; ++axis) {
        if (const auto v = line.number_of(kAxisLetters[axis]); v && *v > 0) {
          state_.limits.max_acceleration_mm_s2[axis] = linear_units(*v);
        }
      }
      break;
    case 203:
      for (int axis = 0; axis < 4; ++axis) {
        if (const auto v = line.number_of(kAxisLetters[axis]); v && *v > 0) {
          state_.limits.max_feedrate_mm_s[axis] = linear_units(*v);
        }
      }
      break;
    case 204:
      if (const auto s = line.number_of('S'); s && *s > 0) {
        state_.limits.print_acceleration_mm_s2 = *s;
        state_.limits.travel_acceleration_mm_s2 = *s;
      }
      if (const auto p = line.number_of('P'); p && *p > 0) state_.limits.print_acceleration_mm_s2 = *p;
      if (const auto r = line.number_of('R'); r && *r > 0) state_.limits.retract_acceleration_mm_s2 = *r;
      if (const auto t = line.number_of('T'); t && *t > 0) state_.limits.travel_acceleration_mm_s2 = *t;
      break;
    case 205:
      if (const auto j = line.number_of('J'); j && *j >= 0) state_.limits.junction_deviation_mm = *j;
      break;
    case 207:
      if (const auto s = line.number_of('S')) state_.firmware_retraction.length_mm = linear_units(*s);
      if (const auto f = line.number_of('F'); f && *f > 0) state_.firmware_retraction.feedrate_mm_min = *f;
      if (const auto z = line.number_of('Z')) state_.firmware_retraction.z_lift_mm = linear_units(*z);
      break;
    case 208:
      if (const auto s = line.number_of('S')) state_.firmware_retraction.extra_restart_mm = linear_units(*s);
      if (const auto f = line.number_of('F'); f && *f > 0) state_.firmware_retraction.restart_feedrate_mm_min = *f;
      break;
    case 220:
      if (const auto s = line.number_of('S'); s && *s > 0) state_.feedrate_percent = *s;
      break;
    case 221:
      if (const auto s = line.number_of('S'); s && *s > 0) state_.flow_percent = *s;
      break;
    default:
      break;
  }
}

const Move& Machine::execute(const Line& line, std::size_t line_number) {
  move_.kind = Move::Kind::kNone;
  move_.rapid = false;
  move_.e_filament_mm = 0.0;
  move_.dwell_s = 0.0;
  if (!line.comment_is_valid_utf8) {
    warn(line_number, Warning::Kind::kMalformed, "comment is not valid UTF-8 (ignored for markers)");
  }
  if (line.kind == LineKind::kInvalid) {
    std::string message =
        std::string(line.problem) + " at column " + std::to_string(line.problem_column) + ": line not executed";
    // A malformed motion line may have moved a real firmware somewhere: forget the axes it names.
    const std::array<bool, 4> named = axes_named_by_malformed_move(line.raw);
    bool lost = false;
    for (int axis = 0; axis < 4; ++axis) {
      if (named[axis]) {
        lose_position(axis, line_number);
        lost = true;
      }
    }
    if (lost) message += "; the axes it names are now unknown";
    warn(line_number, Warning::Kind::kMalformed, std::move(message));
    return move_;
  }
  if (line.kind != LineKind::kCommand) return move_;

  if (line.letter == 'G') {
    if (line.subcode >= 0 && line.number != 92 && line.number != 29) return move_;
    switch (line.number) {
      case 0:
      case 1:
        linear_move(line, line_number, line.number == 0);
        break;
      case 2:
      case 3:
        arc_move(line, line_number, line.number == 2);
        break;
      case 4: {
        move_.kind = Move::Kind::kDwell;
        if (const auto p = line.number_of('P')) move_.dwell_s = *p / 1000.0;
        if (const auto s = line.number_of('S')) move_.dwell_s = *s;
        break;
      }
      case 10:
      case 11: {
        if (line.has('P') || line.has('L')) {
          warn(line_number, Warning::Kind::kUnsupported, "G10 with P/L sets tool offsets: not modelled");
          break;
        }
        used_firmware_retraction_ = true;
        const bool retract = line.number == 10;
        if (retract == state_.firmware_retracted) break;  // firmware ignores a repeated G10/G11
        state_.firmware_retracted = retract;
        move_.kind = retract ? Move::Kind::kFirmwareRetract : Move::Kind::kFirmwareUnretract;
        const FirmwareRetraction& fw = state_.firmware_retraction;
        move_.e_filament_mm = retract ? -fw.length_mm : fw.length_mm + fw.extra_restart_mm;
        move_.feedrate_mm_min = retract ? fw.feedrate_mm_min : fw.restart_feedrate_mm_min;
        for (int axis = 0; axis < 3; ++axis)
          move_.from[axis] = move_.to[axis] = state_.machine(static_cast<Axis>(axis));
        move_.from[kE] = move_.to[kE] = state_.position[kE];
        break;
      }
      case 17:
      case 18:
      case 19:
        state_.plane = line.number;
        break;
      case 20:
        state_.inches = true;
        break;
      case 21:
        state_.inches = false;
        break;
      case 28:
        home(&line, line_number);
        break;
      case 29:
        // Bed probing moves the head and leaves it at the last probe point.
        for (int axis = 0; axis < 3; ++axis) lose_position(axis, line_number);
        break;
      case 90:
      case 91:
        state_.absolute_xyz = line.number == 90;
        if (profile_.e_mode_rule == ExtruderModeRule::kMarlin) {
          state_.e_override = false;  // E follows G90/G91 again
          state_.e_relative_flag = false;
        }
        break;
      case 92:
        if (line.subcode == 1) {
          for (int axis = 0; axis < 3; ++axis) {
            state_.position[axis] = state_.machine(static_cast<Axis>(axis));
            state_.offset[axis] = 0.0;
          }
        } else if (line.subcode < 0) {
          set_position(line, line_number);
        }
        break;
      default:
        break;
    }
    return move_;
  }
  if (line.letter == 'M') {
    execute_m(line, line_number);
    return move_;
  }
  if (line.letter == 'T') {
    state_.tool = line.number;
    return move_;
  }
  if (line.letter == 0) {
    for (const std::string& name : profile_.homing_commands) {
      if (name.size() != line.name.size()) continue;
      bool same = true;
      for (std::size_t i = 0; i < name.size(); ++i) {
        same = same && std::toupper(static_cast<unsigned char>(name[i])) ==
                           std::toupper(static_cast<unsigned char>(line.name[i]));
      }
      if (same) {
        home(nullptr, line_number);
        break;
      }
    }
  }
  return move_;
}

}  // namespace layerscan::gcode
