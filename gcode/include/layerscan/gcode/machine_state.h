// The modal state of an FDM printer as a host must track it (firmware will not report it), and a Machine that
// executes parsed lines against it: G90/G91, M82/M83 (with the firmware's rule for how G90/G91 affect E),
// G92 offsets, G20/G21, G28 homing, feedrate, G2/G3 arcs, G10/G11 with M207/M208, tools, fans, temperatures,
// M220/M221 and the acceleration limits M201/M203/M204 that the time estimate uses.
//
// Coordinates: `position` is logical (what G-code numbers mean), `machine = logical + offset` is where the
// head is on the bed. A position may be unknown (before homing, after a malformed move, after G29).
#pragma once

#include <array>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "layerscan/gcode/parser.h"

namespace layerscan {
class ConfigNode;
}

namespace layerscan::gcode {

enum Axis : int { kX = 0, kY = 1, kZ = 2, kE = 3 };

// How G90/G91 interact with the extruder's mode; firmwares differ.
enum class ExtruderModeRule : std::uint8_t {
  kMarlin,       // G90/G91 set E too and cancel an earlier M82/M83; a later M82/M83 overrides
  kKlipper,      // E is relative if G91 or M83 is in force
  kIndependent,  // only M82/M83 choose the E mode (RepRapFirmware)
};

struct FirmwareRetraction {
  double length_mm = 3.0;                  // M207 S
  double feedrate_mm_min = 2700.0;         // M207 F
  double z_lift_mm = 0.0;                  // M207 Z
  double extra_restart_mm = 0.0;           // M208 S
  double restart_feedrate_mm_min = 480.0;  // M208 F
  bool operator==(const FirmwareRetraction&) const = default;
};

// Limits the planner honours (the profile's values, changed by M201/M203/M204 in the file).
struct MotionLimits {
  std::array<double, 4> max_feedrate_mm_s{500, 500, 5, 25};
  std::array<double, 4> max_acceleration_mm_s2{500, 500, 100, 5000};
  double print_acceleration_mm_s2 = 500;
  double retract_acceleration_mm_s2 = 500;
  double travel_acceleration_mm_s2 = 500;
  double junction_deviation_mm = 0.05;
  bool operator==(const MotionLimits&) const = default;
};

// A machine as configured in the profile's "machine" section.
struct MachineProfile {
  std::string name = "ender3-virtual";
  std::array<double, 2> bed_min_mm{0, 0};
  std::array<double, 2> bed_max_mm{220, 220};
  double max_z_mm = 250;
  std::array<double, 3> home_position_mm{0, 0, 0};
  // Where the head may go at all (may exceed the bed, e.g. for a purge bucket); defaults to the bed.
  std::array<double, 3> travel_min_mm{0, 0, 0};
  std::array<double, 3> travel_max_mm{220, 220, 250};
  MotionLimits limits;
  double filament_diameter_mm = 1.75;
  ExtruderModeRule e_mode_rule = ExtruderModeRule::kMarlin;
  bool bare_g92_zeroes_all_axes = false;   // Klipper: `G92` alone sets X Y Z E to 0; Marlin: no effect
  FirmwareRetraction firmware_retraction;  // in force before any M207/M208
  // Retraction the scan block uses when the file does not use firmware retraction.
  double retract_length_mm = 5.0;
  double retract_feedrate_mm_s = 45.0;
  double unretract_feedrate_mm_s = 45.0;
  double arc_segment_mm = 1.0;  // arcs are expanded into chords this long at most
  // Larger arc radii are refused: ArcWelder's largest is 9999 mm; beyond that an arc is an error in the file,
  // and its circle, not its end points, decides where the head goes.
  double max_arc_radius_mm = 10000.0;
  // An arc needing more chords of arc_segment_mm than this is refused (one line must not become unbounded work).
  std::size_t max_arc_segments = 20000;
  // Extended commands (start macros) that home all axes, e.g. "PRINT_START" on a Klipper printer.
  std::vector<std::string> homing_commands;

  // Empty when valid, else what is wrong.
  std::string check() const;
  // Reads the "machine" section of a profile; errors name file and field.
  static MachineProfile from_config(const ConfigNode& machine);
};

struct MachineState {
  std::array<double, 4> position{0, 0, 0, 0};  // logical X Y Z E, mm
  std::array<double, 3> offset{0, 0, 0};       // machine = logical + offset (G92 on X/Y/Z)
  std::array<bool, 4> position_known{false, false, false, true};
  std::array<bool, 3> offset_known{true, true, true};
  std::array<bool, 3> homed{false, false, false};
  bool absolute_xyz = true;
  bool e_relative_flag = false;  // the last M82/M83 (Klipper/independent), or the override value (Marlin)
  bool e_override = false;       // Marlin: an M82/M83 came after the last G90/G91
  bool inches = false;
  int plane = 17;
  double feedrate_mm_min = 1500.0;
  int tool = 0;
  double retracted_mm = 0.0;  // filament pulled back by E moves and not yet pushed back
  bool firmware_retracted = false;
  FirmwareRetraction firmware_retraction;
  double feedrate_percent = 100.0;      // M220
  double flow_percent = 100.0;          // M221
  double volumetric_diameter_mm = 0.0;  // M200 D; 0 = E is filament length
  std::array<double, 4> hotend_target_c{0, 0, 0, 0};
  double bed_target_c = 0.0;
  double chamber_target_c = 0.0;
  std::array<double, 4> fan_speed{0, 0, 0, 0};  // 0..255 per fan (M106 P)
  MotionLimits limits;

  bool e_relative(ExtruderModeRule rule) const;
  // Where the head is on the bed (only meaningful for known axes).
  double machine(Axis axis) const { return position[axis] + offset[axis]; }
  bool xyz_known() const { return position_known[kX] && position_known[kY] && position_known[kZ]; }
  bool all_homed() const { return homed[0] && homed[1] && homed[2]; }
  bool operator==(const MachineState&) const = default;
};

// Human-readable list of the fields in which two states differ beyond `tolerance` ("" when equal).
std::string describe_differences(const MachineState& a, const MachineState& b, double tolerance = 1e-9);

// What one line made the machine do.
struct Move {
  enum class Kind : std::uint8_t { kNone, kLinear, kArc, kHome, kDwell, kFirmwareRetract, kFirmwareUnretract };
  Kind kind = Kind::kNone;
  bool rapid = false;            // G0
  std::array<double, 4> from{};  // machine X Y Z, logical E
  std::array<double, 4> to{};
  double e_filament_mm = 0.0;    // E change in filament length (volumetric E converted); <0 retracts
  double feedrate_mm_min = 0.0;  // as commanded (M220 not applied)
  double dwell_s = 0.0;
  // Arcs (kind == kArc): centre in machine coordinates of the plane's two axes, signed sweep angle.
  std::array<int, 3> plane_axes{kX, kY, kZ};  // first, second, helical axis
  std::array<double, 2> centre{};
  double radius_mm = 0.0;
  double sweep_rad = 0.0;  // > 0 counter-clockwise (G3), < 0 clockwise (G2)
  bool has_xyz_motion() const;
  double xyz_length_mm() const;
};

// Number of chords of at most `max_segment_mm` an arc move is expanded into (1 for other moves); at most
// kMaxArcSegments, a backstop: Machine refuses arcs beyond MachineProfile::max_arc_segments before that.
inline constexpr std::size_t kMaxArcSegments = 100000;
std::size_t arc_segment_count(const Move& move, double max_segment_mm);

// Calls `point(p)` for the chord end points of an arc move (not its start), `max_segment_mm` apart at most;
// E and the helical axis are interpolated linearly. For a linear move calls it once with `to`.
template <typename PointFunction>
void for_each_move_point(const Move& move, double max_segment_mm, PointFunction&& point);

struct Warning {
  enum class Kind : std::uint8_t { kMalformed, kOutOfBounds, kUnsupported, kSuspicious };
  std::size_t line = 0;
  Kind kind = Kind::kMalformed;
  std::string message;
};

class Machine {
 public:
  explicit Machine(MachineProfile profile);

  // Executes one parsed line (`line_number` 1-based, for warnings); invalid lines are reported, not executed.
  const Move& execute(const Line& line, std::size_t line_number);

  const MachineState& state() const { return state_; }
  MachineState& mutable_state() { return state_; }
  const MachineProfile& profile() const { return profile_; }
  const std::vector<Warning>& warnings() const { return warnings_; }
  std::size_t warning_count() const { return warning_count_; }
  std::size_t out_of_bounds_count() const { return out_of_bounds_count_; }
  std::size_t first_out_of_bounds_line() const { return first_out_of_bounds_line_; }
  // Line of the last event that made an axis position unknown (0 = never): for messages.
  std::size_t position_lost_line() const { return position_lost_line_; }
  bool used_firmware_retraction() const { return used_firmware_retraction_; }

 private:
  void warn(std::size_t line, Warning::Kind kind, std::string message);
  void linear_move(const Line& line, std::size_t line_number, bool rapid);
  void arc_move(const Line& line, std::size_t line_number, bool clockwise);
  void home(const Line* line, std::size_t line_number);
  void set_position(const Line& line, std::size_t line_number);
  void account_e(double e_filament_mm);
  void check_bounds(std::size_t line_number);
  bool check_arc(std::size_t line_number);
  void out_of_bounds(std::size_t line_number, std::string message);
  void lose_position(int axis, std::size_t line_number);
  double linear_units(double value) const { return state_.inches ? value * 25.4 : value; }
  double e_to_filament(double e_mm) const;
  void execute_m(const Line& line, std::size_t line_number);

  MachineProfile profile_;
  MachineState state_;
  Move move_;
  std::vector<Warning> warnings_;
  std::size_t warning_count_ = 0;
  std::size_t out_of_bounds_count_ = 0;
  std::size_t first_out_of_bounds_line_ = 0;
  std::size_t position_lost_line_ = 0;
  bool used_firmware_retraction_ = false;
};

// --- implementation of the template ---

template <typename PointFunction>
void for_each_move_point(const Move& move, double max_segment_mm, PointFunction&& point) {
  if (move.kind != Move::Kind::kArc) {
    point(move.to);
    return;
  }
  const int segments = static_cast<int>(arc_segment_count(move, max_segment_mm));
  const int a = move.plane_axes[0];
  const int b = move.plane_axes[1];
  const int h = move.plane_axes[2];
  const double start_angle = std::atan2(move.from[b] - move.centre[1], move.from[a] - move.centre[0]);
  for (int i = 1; i <= segments; ++i) {
    if (i == segments) {
      point(move.to);
      break;
    }
    const double t = static_cast<double>(i) / segments;
    const double angle = start_angle + move.sweep_rad * t;
    std::array<double, 4> p = move.to;
    p[a] = move.centre[0] + move.radius_mm * std::cos(angle);
    p[b] = move.centre[1] + move.radius_mm * std::sin(angle);
    p[h] = move.from[h] + (move.to[h] - move.from[h]) * t;
    p[kE] = move.from[kE] + (move.to[kE] - move.from[kE]) * t;
    point(p);
  }
}

}  // namespace layerscan::gcode
