#include "layerscan/sim/virtual_printer.h"

#include "layerscan/sim/deposition.h"
#include "layerscan/sim/virtual_scanner.h"

#include <fcntl.h>
#include <poll.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <nlohmann/json.hpp>

#include "layerscan/common/error.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/printer/marlin_line.h"

namespace layerscan::sim {
namespace {

constexpr double kInfinity = std::numeric_limits<double>::infinity();

gcode::Line parse_command(std::string_view command) {
  gcode::Line line;
  gcode::ParseOptions options;
  options.verify_checksums = false;
  gcode::parse_line(command, line, options);
  return line;
}

std::string format_2(double value) {
  char text[32];
  std::snprintf(text, sizeof text, "%.2f", value);
  return text;
}

// X, Y, Z, E by index 0..3.
constexpr double AxesPosition::*kAxisMembers[4] = {&AxesPosition::x_mm, &AxesPosition::y_mm, &AxesPosition::z_mm,
                                                   &AxesPosition::e_mm};

double axis_value(const AxesPosition& position, int axis) { return position.*kAxisMembers[axis]; }
double& axis_value(AxesPosition& position, int axis) { return position.*kAxisMembers[axis]; }

constexpr char kAxisLetters[4] = {'X', 'Y', 'Z', 'E'};

}  // namespace

// ---------------------------------------------------------------------------------------------------------------
// Faults

void FaultOptions::check() const {
  auto rate = [](const char* name, double value) {
    if (!(value >= 0.0 && value <= 1.0)) {
      throw ConfigError(std::string("faults: ") + name + ": rate " + std::to_string(value) + " is outside [0, 1]");
    }
  };
  rate("corrupt_in", corrupt_received_rate);
  rate("corrupt_out", corrupt_sent_rate);
  rate("drop_ok", drop_ok_rate);
  rate("dup_ok", duplicate_ok_rate);
  rate("resend_without_ok", resend_without_ok_rate);
  rate("busy_storm", busy_storm_rate);
  rate("slow_read", slow_read_rate);
  if (busy_storm_lines < 1 || busy_storm_lines > 10000)
    throw ConfigError("faults: busy_storm_lines: outside [1, 10000]");
  if (!(slow_read_ms >= 0.0 && slow_read_ms <= 60000.0)) throw ConfigError("faults: slow_read_ms: outside [0, 60000]");
  if (reset_at_line && *reset_at_line < 1) throw ConfigError("faults: reset_at: must be a line number >= 1");
  if (halt_at_line && *halt_at_line < 1) throw ConfigError("faults: halt_at: must be a line number >= 1");
}

bool FaultOptions::any() const {
  return corrupt_received_rate > 0 || corrupt_sent_rate > 0 || drop_ok_rate > 0 || duplicate_ok_rate > 0 ||
         resend_without_ok_rate > 0 || busy_storm_rate > 0 || slow_read_rate > 0 || reset_at_line || halt_at_line;
}

FaultOptions parse_fault_spec(std::string_view spec, FaultOptions faults) {
  std::size_t start = 0;
  while (start <= spec.size()) {
    std::size_t end = spec.find(',', start);
    if (end == std::string_view::npos) end = spec.size();
    std::string_view item = spec.substr(start, end - start);
    start = end + 1;
    while (!item.empty() && item.front() == ' ') item.remove_prefix(1);
    while (!item.empty() && item.back() == ' ') item.remove_suffix(1);
    if (item.empty()) {
      if (end == spec.size()) break;
      continue;
    }
    const std::size_t equals = item.find('=');
    if (equals == std::string_view::npos) {
      throw ConfigError("--faults: \"" + std::string(item) + "\": expected key=value");
    }
    const std::string key(item.substr(0, equals));
    const std::string value_text(item.substr(equals + 1));
    double value = 0.0;
    try {
      std::size_t used = 0;
      value = std::stod(value_text, &used);
      if (used != value_text.size()) throw std::invalid_argument(value_text);
    } catch (const std::exception&) {
      throw ConfigError("--faults: " + key + ": \"" + value_text + "\" is not a number");
    }
    auto whole = [&]() -> long long {
      if (value != std::floor(value)) throw ConfigError("--faults: " + key + ": expected a whole number");
      return static_cast<long long>(value);
    };
    if (key == "corrupt") {
      faults.corrupt_received_rate = faults.corrupt_sent_rate = value;
    } else if (key == "corrupt_in") {
      faults.corrupt_received_rate = value;
    } else if (key == "corrupt_out") {
      faults.corrupt_sent_rate = value;
    } else if (key == "drop_ok") {
      faults.drop_ok_rate = value;
    } else if (key == "dup_ok") {
      faults.duplicate_ok_rate = value;
    } else if (key == "resend_without_ok") {
      faults.resend_without_ok_rate = value;
    } else if (key == "busy_storm") {
      faults.busy_storm_rate = value;
    } else if (key == "busy_storm_lines") {
      faults.busy_storm_lines = static_cast<int>(whole());
    } else if (key == "slow_read") {
      faults.slow_read_rate = value;
    } else if (key == "slow_read_ms") {
      faults.slow_read_ms = value;
    } else if (key == "reset_at") {
      faults.reset_at_line = whole();
    } else if (key == "halt_at") {
      faults.halt_at_line = whole();
    } else if (key == "seed") {
      faults.seed = static_cast<std::uint64_t>(whole());
    } else {
      throw ConfigError("--faults: unknown fault \"" + key +
                        "\" (known: corrupt, corrupt_in, corrupt_out, drop_ok, dup_ok, resend_without_ok, busy_storm, "
                        "busy_storm_lines, slow_read, slow_read_ms, reset_at, halt_at, seed)");
    }
  }
  faults.check();
  return faults;
}

// ---------------------------------------------------------------------------------------------------------------
// Motion

AxesPosition position_at(const PlannedMove& move, double t_s) {
  const double t = std::clamp(t_s, move.start_s, std::max(move.start_s, move.end_s)) - move.start_s;
  double length = 0.0;
  for (int axis = 0; axis < 3; ++axis) length += std::pow(axis_value(move.to, axis) - axis_value(move.from, axis), 2);
  length = std::sqrt(length);
  if (length < 1e-9) length = std::abs(move.to.e_mm - move.from.e_mm);
  const double v = move.cruise_speed_mm_s;
  const double a = move.acceleration_mm_s2;
  if (!(length > 1e-9) || !(v > 0.0)) return t > 0.0 || move.end_s <= move.start_s ? move.to : move.from;
  double travelled = 0.0;  // along the path
  if (a <= 0.0) {
    travelled = v * t;
  } else {
    const double v0 = std::min(move.entry_speed_mm_s, v), v1 = std::min(move.exit_speed_mm_s, v);
    const double up_s = (v - v0) / a, down_s = (v - v1) / a;
    const double up_mm = (v * v - v0 * v0) / (2 * a), down_mm = (v * v - v1 * v1) / (2 * a);
    const double cruise_s = std::max(0.0, length - up_mm - down_mm) / v;
    if (t < up_s) {
      travelled = v0 * t + 0.5 * a * t * t;
    } else if (t < up_s + cruise_s) {
      travelled = up_mm + v * (t - up_s);
    } else {
      const double left_s = std::max(0.0, up_s + cruise_s + down_s - t);
      travelled = length - (v1 * left_s + 0.5 * a * left_s * left_s);
    }
  }
  const double fraction = std::clamp(travelled / length, 0.0, 1.0);
  AxesPosition position;
  for (int axis = 0; axis < 4; ++axis) {
    axis_value(position, axis) =
        axis_value(move.from, axis) + (axis_value(move.to, axis) - axis_value(move.from, axis)) * fraction;
  }
  return position;
}

// ---------------------------------------------------------------------------------------------------------------
// Modal state

namespace {

// The machine as gcode::Machine models it: Marlin's rules for the extruder mode and G92, the axes' travel.
gcode::MachineProfile motion_profile(const VirtualFirmware::Options& options) {
  gcode::MachineProfile profile;
  profile.name = "virtual printer";
  profile.bed_max_mm = {options.axis_length_mm[0], options.axis_length_mm[1]};
  profile.max_z_mm = options.axis_length_mm[2];
  profile.travel_min_mm = {0.0, 0.0, 0.0};
  profile.travel_max_mm = options.axis_length_mm;
  profile.e_mode_rule = gcode::ExtruderModeRule::kMarlin;
  profile.bare_g92_zeroes_all_axes = false;
  return profile;
}

}  // namespace

void VirtualFirmware::reset_motion() {
  motion_ = gcode::Machine(motion_profile(options_));
  // Firmware knows where it is from power-on (every axis at 0, not homed) and starts at 50 mm/s.
  gcode::MachineState& state = motion_.mutable_state();
  state.position_known = {true, true, true, true};
  state.feedrate_mm_min = 50.0 * 60.0;
}

void VirtualFirmware::apply_motion(const gcode::Line& line, bool as_line) {
  gcode::Line command = line;
  command.subcode = -1;  // the firmware acts on the command number (G92.1 is a G92 here)
  if (as_line) command.number = 1;
  motion_.execute(command, executed_.size());
}

AxesPosition VirtualFirmware::logical_position() const {
  const std::array<double, 4>& position = motion_.state().position;
  return AxesPosition{position[gcode::kX], position[gcode::kY], position[gcode::kZ], position[gcode::kE]};
}

AxesPosition VirtualFirmware::machine_position() const {
  const gcode::MachineState& state = motion_.state();
  return AxesPosition{state.machine(gcode::kX), state.machine(gcode::kY), state.machine(gcode::kZ),
                      state.position[gcode::kE]};
}

// ---------------------------------------------------------------------------------------------------------------
// Firmware

void VirtualFirmware::Options::check() const {
  auto positive = [](const std::string& name, double value) {
    if (!(value > 0.0) || !std::isfinite(value)) throw ConfigError("virtual printer: " + name + ": must be positive");
  };
  for (int axis = 0; axis < 3; ++axis) positive(std::string("axis length ") + kAxisLetters[axis], axis_length_mm[axis]);
  for (int axis = 0; axis < 4; ++axis) {
    positive(std::string("max feedrate ") + kAxisLetters[axis], max_feedrate_mm_s[axis]);
    positive(std::string("max acceleration ") + kAxisLetters[axis], max_acceleration_mm_s2[axis]);
  }
  positive("print_acceleration_mm_s2", print_acceleration_mm_s2);
  positive("travel_acceleration_mm_s2", travel_acceleration_mm_s2);
  positive("homing_feedrate_mm_s", homing_feedrate_mm_s);
  positive("arc_segment_mm", arc_segment_mm);
  if (!(first_move_delay_s >= 0.0 && first_move_delay_s <= 1.0)) {
    throw ConfigError("virtual printer: first_move_delay_ms: must be in [0, 1000]");
  }
  if (move_history_size < 1) throw ConfigError("virtual printer: move_history_size: must be >= 1");
  if (command_buffer_size < 1 || command_buffer_size > 64)
    throw ConfigError("virtual printer: command_buffer_size: [1, 64]");
  if (planner_buffer_size < 1 || planner_buffer_size > 256)
    throw ConfigError("virtual printer: planner_buffer_size: [1, 256]");
  positive("busy_interval_s", busy_interval_s);
  positive("hotend_heating_c_per_s", hotend_heating_c_per_s);
  positive("bed_heating_c_per_s", bed_heating_c_per_s);
  positive("cooling_time_constant_s", cooling_time_constant_s);
  positive("temperature_window_c", temperature_window_c);
  faults.check();
}

VirtualFirmware::VirtualFirmware(Options options)
    : options_(std::move(options)), random_(options_.faults.seed), motion_(motion_profile(options_)) {
  options_.check();
  hotend_c_ = bed_c_ = options_.ambient_c;
  reset_motion();
}

void VirtualFirmware::boot() {
  emit("start");
  emit("echo:Marlin 2.1.2 (layerscan virtual printer)");
  emit("echo: Last Updated: 2026-01-01 | Author: (layerscan)");
  emit("echo:Free Memory: 4096  PlannerBufferBytes: 1232");
}

std::string VirtualFirmware::corrupt(std::string line) {
  // One byte changes; the position may be the line end, which then merges this line with the next.
  std::uniform_int_distribution<std::size_t> position(0, line.size());
  std::uniform_int_distribution<int> byte(1, 255);
  const std::size_t at = position(random_);
  char replacement = '\n';
  while (replacement == '\n' || replacement == '\r' || (at < line.size() && replacement == line[at])) {
    replacement = static_cast<char>(byte(random_));
  }
  if (at == line.size()) return line + replacement;  // the caller drops the newline
  line[at] = replacement;
  return line;
}

void VirtualFirmware::emit(std::string line) {
  if (chance(options_.faults.corrupt_sent_rate)) {
    ++statistics_.sent_lines_corrupted;
    const std::size_t length = line.size();
    std::string damaged = corrupt(std::move(line));
    output_ += damaged;
    if (damaged.size() == length) output_ += '\n';
    return;
  }
  output_ += line;
  output_ += '\n';
}

void VirtualFirmware::send_ok(std::string extra) {
  if (chance(options_.faults.drop_ok_rate)) {
    ++statistics_.oks_dropped;
    return;
  }
  std::string line = "ok";
  if (!extra.empty()) {
    line += " " + extra;
  } else if (options_.advanced_ok) {
    line += " N" + std::to_string(last_line_number_) + " P" + std::to_string(std::max(0, planner_free())) + " B" +
            std::to_string(options_.command_buffer_size - static_cast<int>(queue_.size()));
  }
  emit(line);
  if (chance(options_.faults.duplicate_ok_rate)) {
    ++statistics_.oks_duplicated;
    emit(line);
  }
}

std::string VirtualFirmware::take_output() { return std::exchange(output_, std::string()); }

std::optional<double> VirtualFirmware::take_read_pause_ms() { return std::exchange(read_pause_ms_, std::nullopt); }

void VirtualFirmware::receive(std::string_view bytes) {
  if (halted_) {
    // kill() loops without reading; count what still arrives so tests can see the host stopped.
    statistics_.lines_received_after_stop += static_cast<std::uint64_t>(std::count(bytes.begin(), bytes.end(), '\n'));
    return;
  }
  if (stopped_by_fault_) {
    statistics_.lines_received_after_stop += static_cast<std::uint64_t>(std::count(bytes.begin(), bytes.end(), 'N'));
  }
  input_.append(bytes.data(), bytes.size());
  // EMERGENCY_PARSER: M112 and M108 act on arrival, ahead of everything queued (the lines stay in the input and
  // are read later like any other: M108 is then a no-op that draws its ok).
  std::size_t line_start = input_.size() - bytes.size();
  while (line_start > 0 && input_[line_start - 1] != '\n') --line_start;
  for (std::size_t end = input_.find('\n', line_start); end != std::string::npos; end = input_.find('\n', line_start)) {
    const printer::ReceivedLine parsed =
        printer::parse_received_line(std::string_view(input_).substr(line_start, end - line_start));
    if (parsed.command == "M112") {
      emergency_commands_.push_back(
          ExecutedCommand{emergency_commands_.size() + 1, parsed.line_number, "M112", now_s_});
      do_halt("M112");
      return;
    }
    if (parsed.command == "M108") {
      // Marlin: wait_for_heatup = false (and wait_for_user), so an M109/M190 wait ends at its next check.
      emergency_commands_.push_back(
          ExecutedCommand{emergency_commands_.size() + 1, parsed.line_number, "M108", now_s_});
      if (wait_ == Wait::kHeatingHotend || wait_ == Wait::kHeatingBed) heating_wait_broken_ = true;
    }
    line_start = end + 1;
  }
}

void VirtualFirmware::line_error(const std::string& message) {
  ++statistics_.resends_requested;
  emit("Error:" + message + ", Last Line: " + std::to_string(last_line_number_));
  // Marlin empties its RX buffer after an error; whatever lines were waiting are lost (and will be resent).
  const std::size_t last_newline = input_.rfind('\n');
  if (last_newline != std::string::npos) input_.erase(0, last_newline + 1);
  emit("Resend: " + std::to_string(last_line_number_ + 1));
  if (chance(options_.faults.resend_without_ok_rate)) {
    ++statistics_.resends_without_ok;
    return;
  }
  send_ok();
}

void VirtualFirmware::accept_line(std::string raw) {
  ++statistics_.lines_received;
  // Marlin drops comments while reading and ignores characters beyond MAX_CMD_SIZE - 1.
  if (const std::size_t comment = raw.find(';'); comment != std::string::npos) raw.erase(comment);
  if (raw.size() > printer::kMarlinMaxCommandBytes - 1) raw.resize(printer::kMarlinMaxCommandBytes - 1);
  const printer::ReceivedLine line = printer::parse_received_line(raw);
  if (line.command.empty() && !line.line_number) return;  // blank lines get no ok
  if (line.line_number) {
    const bool is_m110 = line.command.find("M110") != std::string::npos;
    if (*line.line_number != last_line_number_ + 1 && !is_m110) {
      ++statistics_.line_number_errors;
      line_error("Line Number is not Last Line Number+1");
      return;
    }
    if (!line.has_checksum) {
      ++statistics_.checksum_errors;
      line_error("No Checksum with line number");
      return;
    }
    if (!line.checksum_matches) {
      ++statistics_.checksum_errors;
      line_error("checksum mismatch");
      return;
    }
    last_line_number_ = *line.line_number;
    if (options_.faults.reset_at_line && *line.line_number == *options_.faults.reset_at_line) {
      options_.faults.reset_at_line.reset();
      do_reset();
      return;
    }
    if (options_.faults.halt_at_line && *line.line_number == *options_.faults.halt_at_line) {
      options_.faults.halt_at_line.reset();
      do_halt("fault injected at line " + std::to_string(*line.line_number));
      return;
    }
  } else if (raw.find('*') != std::string::npos) {
    // As Marlin 1.1 does: a checksum without a line number is a line whose N was damaged; never run it.
    ++statistics_.checksum_errors;
    line_error("No Line Number with checksum");
    return;
  }
  if (line.command.empty()) return;
  queue_.push_back(QueuedCommand{line.line_number, line.command});
  if (chance(options_.faults.slow_read_rate)) {
    ++statistics_.slow_reads;
    read_pause_ms_ = options_.faults.slow_read_ms;
  }
}

void VirtualFirmware::read_lines() {
  while (!halted_ && static_cast<int>(queue_.size()) < options_.command_buffer_size) {
    std::size_t end = input_.find_first_of("\n\r");
    if (end == std::string::npos) return;
    std::string raw = input_.substr(0, end);
    input_.erase(0, end + 1);
    if (raw.empty()) continue;
    if (chance(options_.faults.corrupt_received_rate)) {
      ++statistics_.received_lines_corrupted;
      const std::size_t length = raw.size();
      raw = corrupt(std::move(raw));
      if (raw.size() != length) {
        // The line end itself was hit: the next line runs into this one.
        raw.pop_back();
        end = input_.find_first_of("\n\r");
        if (end != std::string::npos) {
          raw += input_.substr(0, end);
          input_.erase(0, end + 1);
        }
      }
    }
    accept_line(std::move(raw));
  }
}

double VirtualFirmware::planner_end_s() const {
  return planner_.empty() ? now_s_ : std::max(now_s_, planner_.back().end_s);
}

int VirtualFirmware::planner_free() const { return options_.planner_buffer_size - static_cast<int>(planner_.size()); }

double VirtualFirmware::next_move_start_s() const {
  const bool idle = planner_end_s() <= now_s_;
  return idle ? now_s_ + options_.first_move_delay_s : planner_end_s();
}

bool VirtualFirmware::profile_move(PlannedMove& move, bool travel) const {
  std::array<double, 4> delta{};
  for (int axis = 0; axis < 4; ++axis) delta[axis] = axis_value(move.to, axis) - axis_value(move.from, axis);
  double length = std::sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2]);
  if (length < 1e-9) length = std::abs(delta[3]);  // an extruder-only move
  if (length < 1e-9) return false;
  double speed = move.feedrate_mm_s * feedrate_percent_ / 100.0;
  double acceleration = travel ? options_.travel_acceleration_mm_s2 : options_.print_acceleration_mm_s2;
  for (int axis = 0; axis < 4; ++axis) {
    const double share = std::abs(delta[axis]) / length;
    if (share < 1e-12) continue;
    speed = std::min(speed, options_.max_feedrate_mm_s[axis] / share);
    acceleration = std::min(acceleration, options_.max_acceleration_mm_s2[axis] / share);
  }
  // From rest to rest until replan_corners() knows the moves around it; a move too short to reach `speed` peaks at
  // sqrt(length * acceleration). Either way it lasts length / v + v / a.
  move.nominal_speed_mm_s = speed;
  move.cruise_speed_mm_s = std::min(speed, std::sqrt(length * acceleration));
  move.acceleration_mm_s2 = acceleration;
  move.entry_speed_mm_s = move.exit_speed_mm_s = 0.0;
  move.end_s = move.start_s + length / move.cruise_speed_mm_s + move.cruise_speed_mm_s / acceleration;
  return true;
}

namespace {

double path_length(const PlannedMove& move) {
  double length = 0.0;
  for (int axis = 0; axis < 3; ++axis) length += std::pow(axis_value(move.to, axis) - axis_value(move.from, axis), 2);
  length = std::sqrt(length);
  return length > 1e-9 ? length : std::abs(move.to.e_mm - move.from.e_mm);
}

// The move's direction over X, Y, Z and E, normalised (Marlin's junction unit vector).
std::array<double, 4> junction_unit(const PlannedMove& move) {
  std::array<double, 4> unit{};
  double norm = 0.0;
  for (int axis = 0; axis < 4; ++axis) {
    unit[axis] = axis_value(move.to, axis) - axis_value(move.from, axis);
    norm += unit[axis] * unit[axis];
  }
  norm = std::sqrt(norm);
  for (double& component : unit) component /= std::max(norm, 1e-12);
  return unit;
}

// Marlin's junction speed between `before` and `after` (planner.cpp, JUNCTION_DEVIATION): the speed at which the
// corner's centripetal acceleration over a circle `deviation_mm` inside it equals the move's acceleration.
double junction_speed(const PlannedMove& before, const PlannedMove& after, double deviation_mm) {
  if (before.homing || after.homing || before.acceleration_mm_s2 <= 0.0 || after.acceleration_mm_s2 <= 0.0) return 0.0;
  const std::array<double, 4> a = junction_unit(before), b = junction_unit(after);
  const double cos_theta = -(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]);
  const double limit = std::min(before.nominal_speed_mm_s, after.nominal_speed_mm_s);
  if (cos_theta > 0.999999) return 0.0;     // a reversal
  if (cos_theta < -0.999999) return limit;  // straight on
  const double sin_half = std::sqrt(0.5 * (1.0 - cos_theta));
  return std::min(limit, std::sqrt(after.acceleration_mm_s2 * deviation_mm * sin_half / (1.0 - sin_half)));
}

// Times `move` from its start_s with its entry and exit speeds (a trapezoid, or a peak where they cannot meet the
// nominal speed).
void time_move(PlannedMove& move) {
  const double length = path_length(move);
  const double a = move.acceleration_mm_s2;
  const double v0 = move.entry_speed_mm_s, v1 = move.exit_speed_mm_s;
  const double peak = std::sqrt(std::max(0.0, (2 * a * length + v0 * v0 + v1 * v1) / 2));
  const double v = std::max({std::min(move.nominal_speed_mm_s, peak), v0, v1, 1e-6});
  const double up_mm = (v * v - v0 * v0) / (2 * a), down_mm = (v * v - v1 * v1) / (2 * a);
  move.cruise_speed_mm_s = v;
  move.end_s = move.start_s + (v - v0) / a + (v - v1) / a + std::max(0.0, length - up_mm - down_mm) / v;
}

}  // namespace

void VirtualFirmware::replan_corners() {
  // The moves not started yet; the one running before them keeps the exit speed it was planned with.
  std::size_t first = 0;
  while (first < planner_.size() && planner_[first].start_s <= now_s_) ++first;
  if (first == planner_.size()) return;
  const std::size_t n = planner_.size();
  std::vector<double> entry(n + 1, 0.0);  // entry[i]: the speed at the start of move i; entry[n]: 0 (the planner's end)
  const bool follows_running = first > 0 && planner_[first - 1].end_s > now_s_;
  entry[first] = follows_running ? planner_[first - 1].exit_speed_mm_s : 0.0;
  for (std::size_t i = first + 1; i < n; ++i) entry[i] = planner_[i].junction_limit_mm_s;
  // Backward: each move must be able to brake to the next one's entry; forward: to accelerate to its exit.
  for (std::size_t i = n; i-- > first + 1;) {
    const PlannedMove& move = planner_[i];
    entry[i] =
        std::min(entry[i], std::sqrt(entry[i + 1] * entry[i + 1] + 2 * move.acceleration_mm_s2 * path_length(move)));
  }
  for (std::size_t i = first; i < n; ++i) {
    const PlannedMove& move = planner_[i];
    if (move.acceleration_mm_s2 <= 0.0) {
      entry[i + 1] = 0.0;  // homing runs at its own constant speed
      continue;
    }
    const double reachable = std::sqrt(entry[i] * entry[i] + 2 * move.acceleration_mm_s2 * path_length(move));
    entry[i + 1] = std::min(entry[i + 1], reachable);
  }
  const std::size_t history_first = history_.size() - n;
  for (std::size_t i = first; i < n; ++i) {
    PlannedMove& move = planner_[i];
    if (move.acceleration_mm_s2 <= 0.0) continue;
    if (i > first) move.start_s = planner_[i - 1].end_s;
    move.entry_speed_mm_s = entry[i];
    move.exit_speed_mm_s = entry[i + 1];
    time_move(move);
    history_[history_first + i] = move;
  }
}

void VirtualFirmware::queue_planned(const PlannedMove& planned) {
  while (!planner_.empty() && planner_.front().end_s <= now_s_) planner_.pop_front();
  PlannedMove move = planned;
  const bool follows = !planner_.empty() && planner_.back().end_s > now_s_;
  if (options_.junction_deviation_mm > 0.0 && follows) {
    move.junction_limit_mm_s = junction_speed(planner_.back(), move, options_.junction_deviation_mm);
  }
  planner_.push_back(move);
  history_.push_back(move);
  while (history_.size() > std::max(options_.move_history_size, planner_.size())) history_.pop_front();
  if (options_.junction_deviation_mm > 0.0 && move.junction_limit_mm_s > 0.0) replan_corners();
  if (observer_ != nullptr) observer_->on_move(planner_.back());
  // Marlin's get_current_block() stops holding the first block back once 3 moves are queued: the held moves start
  // now (the observer saw their planned times; only start and end change).
  const PlannedMove& first = planner_.front();
  if (planner_.size() >= 3 && first.start_s > now_s_) {
    const double early_s = first.start_s - now_s_;
    for (auto moves : {&planner_, &history_}) {
      for (auto it = moves->end() - static_cast<std::ptrdiff_t>(planner_.size()); it != moves->end(); ++it) {
        it->start_s -= early_s;
        it->end_s -= early_s;
      }
    }
  }
}

void VirtualFirmware::stop_planned_moves() {
  // The steppers stop with the processor: the running move ends now (where position_at() puts the head), the
  // ones behind it never run.
  while (!history_.empty() && history_.back().start_s >= now_s_ && history_.back().end_s > now_s_) {
    history_.pop_back();
  }
  if (!history_.empty() && history_.back().end_s > now_s_) history_.back().end_s = now_s_;
  planner_.clear();
}

std::vector<PlannedMove> VirtualFirmware::moves_between(double from_s, double to_s) const {
  std::vector<PlannedMove> moves;
  for (const PlannedMove& move : history_) {
    if (move.end_s >= from_s && move.start_s <= to_s) moves.push_back(move);
  }
  return moves;
}

void VirtualFirmware::plan_move(const AxesPosition& from, const AxesPosition& to, double speed, bool travel,
                                bool homing) {
  PlannedMove move;
  move.from = from;
  move.to = to;
  move.feedrate_mm_s = speed;
  move.start_s = next_move_start_s();
  move.homing = homing;
  move.command_index = executed_.size();
  if (!profile_move(move, travel || homing)) return;
  queue_planned(move);
}

void VirtualFirmware::execute_move(const std::string& command, bool homing) {
  const gcode::Line line = parse_command(command);
  const bool arc = line.letter == 'G' && (line.number == 2 || line.number == 3);
  const AxesPosition from = machine_position();
  const double e_before = motion_.state().position[gcode::kE];
  apply_motion(line, arc);  // an arc's end point, E and F as a G1's; its path is planned below
  const bool travel = std::abs(motion_.state().position[gcode::kE] - e_before) < 1e-12;
  AxesPosition to = machine_position();
  // Software endstops, as Marlin's min/max_software_endstops: the head stays on the machine.
  auto clamp_to_machine = [&](AxesPosition& position) {
    bool clamped = false;
    for (int axis = 0; axis < 3; ++axis) {
      double& value = axis_value(position, axis);
      const double limited = std::clamp(value, 0.0, options_.axis_length_mm[axis]);
      if (limited != value) clamped = true;
      value = limited;
    }
    return clamped;
  };
  if (clamp_to_machine(to)) {
    gcode::MachineState& state = motion_.mutable_state();
    for (int axis = 0; axis < 3; ++axis) {
      state.position[axis] += axis_value(to, axis) - state.machine(static_cast<gcode::Axis>(axis));
    }
  }
  const double speed = homing ? options_.homing_feedrate_mm_s : motion_.state().feedrate_mm_min / 60.0;

  // G2/G3 in the XY plane (Marlin's plan_arc): centre from I/J (relative to the start) or R, chords of at most
  // arc_segment_mm, Z and E interpolated linearly; every chord is its own planner block and observer move.
  if (!homing && arc) {
    const bool clockwise = line.number == 2;
    const double units = motion_.state().inches ? 25.4 : 1.0;
    const double dx = to.x_mm - from.x_mm;
    const double dy = to.y_mm - from.y_mm;
    double centre_x = from.x_mm;
    double centre_y = from.y_mm;
    bool valid = true;
    if (const std::optional<double> r_word = line.number_of('R')) {
      const double r = *r_word * units;
      const double chord = std::hypot(dx, dy);
      valid = chord > 0.0 && std::abs(r) * 2.0 >= chord - 1e-6;
      if (valid) {
        const double offset = std::sqrt(std::max(0.0, r * r - chord * chord / 4.0));
        double sign = clockwise ? -1.0 : 1.0;
        if (r < 0) sign = -sign;  // R < 0: the arc longer than half a circle
        centre_x = from.x_mm + dx / 2.0 - sign * offset * dy / chord;
        centre_y = from.y_mm + dy / 2.0 + sign * offset * dx / chord;
      }
    } else {
      centre_x += line.number_of('I').value_or(0.0) * units;
      centre_y += line.number_of('J').value_or(0.0) * units;
      valid = line.has('I') || line.has('J');
    }
    const double radius = std::hypot(from.x_mm - centre_x, from.y_mm - centre_y);
    if (valid && radius > 1e-6) {
      const double start_angle = std::atan2(from.y_mm - centre_y, from.x_mm - centre_x);
      double sweep = std::atan2(to.y_mm - centre_y, to.x_mm - centre_x) - start_angle;
      constexpr double kTwoPi = 2.0 * 3.14159265358979323846;
      if (clockwise && sweep >= -1e-9) sweep -= kTwoPi;  // equal start and end: a full circle
      if (!clockwise && sweep <= 1e-9) sweep += kTwoPi;
      const double length = std::abs(sweep) * radius;
      const int segments = std::clamp(static_cast<int>(std::ceil(length / options_.arc_segment_mm)), 1, 100000);
      AxesPosition previous = from;
      for (int i = 1; i <= segments; ++i) {
        AxesPosition point = to;
        if (i < segments) {
          const double t = static_cast<double>(i) / segments;
          point.x_mm = centre_x + radius * std::cos(start_angle + sweep * t);
          point.y_mm = centre_y + radius * std::sin(start_angle + sweep * t);
          point.z_mm = from.z_mm + (to.z_mm - from.z_mm) * t;
          point.e_mm = from.e_mm + (to.e_mm - from.e_mm) * t;
          clamp_to_machine(point);
        }
        plan_move(previous, point, speed, travel, false);
        previous = point;
      }
      return;
    }
    // An arc Marlin cannot construct runs as a line to its end point.
  }
  plan_move(from, to, speed, travel, homing);
}

std::string VirtualFirmware::temperature_report() const {
  return "T:" + format_2(hotend_c_) + " /" + format_2(hotend_target_c_) + " B:" + format_2(bed_c_) + " /" +
         format_2(bed_target_c_) + " @:" + (hotend_target_c_ > hotend_c_ ? "127" : "0") +
         " B@:" + (bed_target_c_ > bed_c_ ? "127" : "0");
}

std::string VirtualFirmware::position_report() const {
  const AxesPosition position = logical_position();
  const AxesPosition machine = machine_position();
  return "X:" + format_2(position.x_mm) + " Y:" + format_2(position.y_mm) + " Z:" + format_2(position.z_mm) +
         " E:" + format_2(position.e_mm) + " Count X:" + std::to_string(std::lround(machine.x_mm * 80.0)) +
         " Y:" + std::to_string(std::lround(machine.y_mm * 80.0)) +
         " Z:" + std::to_string(std::lround(machine.z_mm * 400.0));
}

void VirtualFirmware::update_thermal(double now_s) {
  const double dt = now_s - thermal_updated_s_;
  if (dt <= 0.0) return;
  thermal_updated_s_ = now_s;
  auto step = [&](double& current, double target, double heating_rate) {
    if (target > current) {
      current = std::min(target, current + heating_rate * dt);
    } else {
      const double floor = std::max(target, options_.ambient_c);
      if (current > floor) current = floor + (current - floor) * std::exp(-dt / options_.cooling_time_constant_s);
    }
  };
  step(hotend_c_, hotend_target_c_, options_.hotend_heating_c_per_s);
  step(bed_c_, bed_target_c_, options_.bed_heating_c_per_s);
}

// Logs the front command as executed (the record, the JSON log line, the observer): once, when it first starts.
void VirtualFirmware::log_started_command(const QueuedCommand& queued) {
  ExecutedCommand executed;
  executed.index = executed_.size() + 1;
  executed.line_number = queued.line_number;
  executed.command = queued.command;
  executed.time_s = now_s_;
  executed_.push_back(executed);
  if (executed_log_ != nullptr) {
    nlohmann::json entry{{"index", executed.index}, {"command", executed.command}, {"time_s", executed.time_s}};
    entry["line"] = executed.line_number ? nlohmann::json(*executed.line_number) : nlohmann::json(nullptr);
    *executed_log_ << entry.dump() << '\n' << std::flush;
  }
  if (observer_ != nullptr) observer_->on_command_executed(executed);
}

// Marlin's answer to a command it does not know; the command is done (true).
bool VirtualFirmware::reject_unknown_command(const std::string& command) {
  ++statistics_.unknown_commands;
  emit("echo:Unknown command: \"" + command + "\"");
  return true;
}

// Leaves the current command blocked on `wait` (until until_s, for the timed waits); always false.
bool VirtualFirmware::block_command(Wait wait, double until_s) {
  wait_ = wait;
  wait_until_s_ = until_s;
  next_busy_s_ = now_s_ + options_.busy_interval_s;
  next_temperature_report_s_ = now_s_ + 1.0;
  return false;
}

// G10/G11 firmware retraction: an E move that leaves the logical E unchanged.
void VirtualFirmware::plan_firmware_retraction(const gcode::Line& line) {
  const double sign = line.number == 10 ? -1.0 : 1.0;
  AxesPosition from = machine_position();
  AxesPosition to = from;
  to.e_mm += sign * options_.firmware_retract_mm;
  PlannedMove move;
  move.from = from;
  move.to = to;
  move.feedrate_mm_s = options_.max_feedrate_mm_s[3];
  move.start_s = next_move_start_s();
  move.command_index = executed_.size();
  if (profile_move(move, true) && planner_free() > 0) queue_planned(move);
}

// G28: home after the queued moves, travelling at the homing feedrate back to the endstops; blocks until home.
bool VirtualFirmware::start_homing(const gcode::Line& line) {
  const AxesPosition from = machine_position();
  AxesPosition to = from;
  const bool all = !line.has('X') && !line.has('Y') && !line.has('Z');
  double distance = 0.0;
  for (int axis = 0; axis < 3; ++axis) {
    if (all || line.has(kAxisLetters[axis])) {
      distance += std::abs(axis_value(from, axis)) + 5.0;  // plus the bump
      axis_value(to, axis) = 0.0;
    }
  }
  PlannedMove move;
  move.from = from;
  move.to = to;
  move.feedrate_mm_s = options_.homing_feedrate_mm_s;
  move.start_s = next_move_start_s();
  move.end_s = move.start_s + distance / options_.homing_feedrate_mm_s;
  // The bumps make the path longer than the straight line: position_at() runs the line in the homing time.
  double length = 0.0;
  for (int axis = 0; axis < 3; ++axis) length += std::pow(axis_value(to, axis) - axis_value(from, axis), 2);
  move.cruise_speed_mm_s = std::sqrt(length) / (move.end_s - move.start_s);
  move.homing = true;
  move.command_index = executed_.size();
  queue_planned(move);
  apply_motion(line);
  return block_command(Wait::kHoming, move.end_s);
}

// G commands: moves, dwell, firmware retraction, homing and probing, units and modes.
bool VirtualFirmware::start_g_command(const gcode::Line& line, const std::string& command, double dwell_before) {
  switch (line.number) {
    case 0:
    case 1:
    case 2:
    case 3:
      execute_move(command, false);
      return true;
    case 4: {
      const double dwell_s = line.number_of('S').value_or(0.0) + line.number_of('P').value_or(0.0) / 1000.0;
      return block_command(Wait::kDwell, dwell_before + std::max(dwell_s, 0.0));
    }
    case 10:
    case 11:
      plan_firmware_retraction(line);
      return true;
    case 28:
      return start_homing(line);
    case 29:
      return block_command(Wait::kDwell, dwell_before + 20.0);  // probing a mesh takes a while
    case 20:
    case 21:
    case 90:
    case 91:
    case 92:
      apply_motion(line);
      return true;
    case 80:
      return true;
    default:
      return reject_unknown_command(command);
  }
}

// M104/M109 (hotend) and M140/M190 (bed): set the target; M109 and M190 then block until it is reached.
bool VirtualFirmware::start_temperature_command(const gcode::Line& line) {
  const bool hotend = line.number == 104 || line.number == 109;
  if (const std::optional<double> target = line.number_of('S') ? line.number_of('S') : line.number_of('R')) {
    (hotend ? hotend_target_c_ : bed_target_c_) = std::max(0.0, *target);
  }
  if (line.number == 104 || line.number == 140) return true;
  // Marlin: M109 S waits only while heating, M109 R waits for heating or cooling.
  wait_for_cooling_ = !line.has('S') && line.has('R');
  return block_command(hotend ? Wait::kHeatingHotend : Wait::kHeatingBed, 0.0);
}

// M105, M114, M115 and M155: the reports a host asks for (M105's report goes with its ok).
void VirtualFirmware::answer_query(const gcode::Line& line) {
  switch (line.number) {
    case 105:
      send_ok(temperature_report());
      break;
    case 114:
      emit(position_report());
      break;
    case 115:
      emit(
          "FIRMWARE_NAME:Marlin 2.1.2 (layerscan virtual printer) SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin "
          "PROTOCOL_VERSION:1.0 MACHINE_TYPE:Ender-3 virtual EXTRUDER_COUNT:1");
      emit("Cap:AUTOREPORT_TEMP:1");
      emit(std::string("Cap:ADVANCED_OK:") + (options_.advanced_ok ? "1" : "0"));
      emit("Cap:EMERGENCY_PARSER:1");
      emit("Cap:HOST_ACTION_COMMANDS:1");
      break;
    case 155:
      autoreport_interval_s_ = std::max(0.0, line.number_of('S').value_or(0.0));
      next_autoreport_s_ = now_s_ + autoreport_interval_s_;
      break;
    default:
      break;
  }
}

// M201 (max accelerations), M203 (max feedrates), M204 (print/travel acceleration), M220 (feedrate percentage).
void VirtualFirmware::apply_motion_setting(const gcode::Line& line) {
  switch (line.number) {
    case 201:
      for (int axis = 0; axis < 4; ++axis) {
        if (const auto value = line.number_of(kAxisLetters[axis]); value && *value > 0) {
          options_.max_acceleration_mm_s2[axis] = *value;
        }
      }
      break;
    case 203:
      for (int axis = 0; axis < 4; ++axis) {
        if (const auto value = line.number_of(kAxisLetters[axis]); value && *value > 0) {
          options_.max_feedrate_mm_s[axis] = *value;
        }
      }
      break;
    case 204:
      if (const auto value = line.number_of('S'); value && *value > 0) {
        options_.print_acceleration_mm_s2 = options_.travel_acceleration_mm_s2 = *value;
      }
      if (const auto value = line.number_of('P'); value && *value > 0) options_.print_acceleration_mm_s2 = *value;
      if (const auto value = line.number_of('T'); value && *value > 0) options_.travel_acceleration_mm_s2 = *value;
      break;
    case 220:
      if (const auto value = line.number_of('S'); value && *value > 0) feedrate_percent_ = *value;
      break;
    default:
      break;
  }
}

// M commands: E mode, temperatures, queries, the host protocol, motion settings, waits; the rest is accepted.
bool VirtualFirmware::start_m_command(const gcode::Line& line, const std::string& command, double dwell_before) {
  switch (line.number) {
    case 82:
    case 83:
      apply_motion(line);
      return true;
    case 104:
    case 109:
    case 140:
    case 190:
      return start_temperature_command(line);
    case 105:
    case 114:
    case 115:
    case 155:
      answer_query(line);
      return true;
    case 110:
      if (const std::optional<double> number = line.number_of('N')) last_line_number_ = static_cast<long long>(*number);
      return true;
    case 112:
      do_halt("M112");
      return true;
    case 201:
    case 203:
    case 204:
    case 220:
      apply_motion_setting(line);
      return true;
    case 400:
      return block_command(Wait::kPlannerEmpty, 0.0);
    case 600:
      return block_command(Wait::kDwell, dwell_before + 10.0);  // a filament change the user confirms
    // Accepted and not modelled: fans, steppers off, messages, progress, tuning, EEPROM, leveling state.
    case 17:
    case 18:
    case 84:
    case 106:
    case 107:
    case 117:
    case 118:
    case 73:
    case 75:
    case 76:
    case 77:
    case 205:
    case 206:
    case 207:
    case 208:
    case 209:
    case 211:
    case 221:
    case 300:
    case 420:
    case 500:
    case 501:
    case 502:
    case 503:
    case 851:
    case 900:
    case 907:
    case 92:
    case 80:
    case 81:
    case 108:
    case 119:
    case 149:
    case 302:
    case 413:
    case 31:
    case 999:
    case 862:
      return true;
    default:
      return reject_unknown_command(command);
  }
}

// Starts the front command: logs it, and either completes it (true) or leaves it blocked (false).
bool VirtualFirmware::start_command(const QueuedCommand& queued) {
  const gcode::Line line = parse_command(queued.command);
  const bool is_motion =
      line.kind == gcode::LineKind::kCommand && line.letter == 'G' && line.number >= 0 && line.number <= 3;
  if (is_motion && planner_free() <= 0) {
    wait_ = Wait::kPlannerSlot;  // Marlin blocks in the planner until a block frees up
    next_busy_s_ = now_s_ + options_.busy_interval_s;
    return false;
  }
  if (!current_started_) {
    current_started_ = true;
    log_started_command(queued);
  }
  if (line.kind != gcode::LineKind::kCommand || line.letter == 0) return reject_unknown_command(queued.command);
  const double dwell_before = planner_end_s();
  if (line.letter == 'G') return start_g_command(line, queued.command, dwell_before);
  if (line.letter == 'M') return start_m_command(line, queued.command, dwell_before);
  if (line.letter == 'T' && line.number == 0) return true;
  return reject_unknown_command(queued.command);
}

bool VirtualFirmware::continue_blocked() {
  bool done = false;
  switch (wait_) {
    case Wait::kNone:
      return true;
    case Wait::kPlannerSlot:
      done = planner_free() > 0;
      break;
    case Wait::kPlannerEmpty:
      done = planner_.empty();
      break;
    case Wait::kDwell:
    case Wait::kHoming:
      done = now_s_ >= wait_until_s_ && (wait_ == Wait::kHoming || planner_.empty());
      break;
    case Wait::kHeatingHotend:
    case Wait::kHeatingBed: {
      const bool hotend = wait_ == Wait::kHeatingHotend;
      const double current = hotend ? hotend_c_ : bed_c_;
      const double target = hotend ? hotend_target_c_ : bed_target_c_;
      const bool reached = wait_for_cooling_ ? std::abs(current - target) <= options_.temperature_window_c
                                             : current >= target - options_.temperature_window_c;
      done = (planner_.empty() && reached) || heating_wait_broken_;
      if (heating_wait_broken_ && !(planner_.empty() && reached)) ++statistics_.heating_waits_broken;
      heating_wait_broken_ = false;
      break;
    }
  }
  // Heating waits report temperatures every second; everything else keeps the host alive with busy. Before the
  // wait ends: one that lasted beyond the interval printed its keepalive, however coarse the simulation's steps
  // (at a high speed-up one step can span the whole wait).
  if (wait_ == Wait::kHeatingHotend || wait_ == Wait::kHeatingBed) {
    if (now_s_ >= next_temperature_report_s_) {
      emit(temperature_report() + " W:?");
      next_temperature_report_s_ = now_s_ + 1.0;
    }
  } else if (now_s_ >= next_busy_s_) {
    emit("echo:busy: processing");
    next_busy_s_ = now_s_ + options_.busy_interval_s;
  }
  if (done) {
    const bool was_homing = wait_ == Wait::kHoming;
    wait_ = Wait::kNone;
    if (was_homing) homed_ = true;
    return true;
  }
  return false;
}

void VirtualFirmware::finish_command() {
  const QueuedCommand finished = queue_.front();
  queue_.pop_front();
  current_started_ = false;
  if (chance(options_.faults.busy_storm_rate)) {
    ++statistics_.busy_storms;
    for (int i = 0; i < options_.faults.busy_storm_lines; ++i) emit("echo:busy: processing");
  }
  const gcode::Line line = parse_command(finished.command);
  if (line.is('M', 105) || line.is('M', 112)) return;  // M105 answered with its report; M112 never answers
  send_ok();
}

void VirtualFirmware::process_queue() {
  for (int guard = 0; guard < 100000 && !halted_; ++guard) {
    while (!planner_.empty() && planner_.front().end_s <= now_s_) planner_.pop_front();
    if (wait_ != Wait::kNone) {
      const bool waited_for_slot = wait_ == Wait::kPlannerSlot;
      if (!continue_blocked()) return;
      if (!waited_for_slot) {
        finish_command();
        continue;
      }
      // A planner slot came free: the move at the front can start now.
    } else {
      read_lines();  // Marlin reads the serial port only between commands
    }
    if (halted_ || queue_.empty()) return;
    if (!start_command(queue_.front())) {
      if (wait_ == Wait::kPlannerSlot) continue_blocked();
      return;
    }
    if (halted_) return;
    finish_command();
  }
}

void VirtualFirmware::advance(double now_s) {
  if (halted_) return;
  now_s_ = std::max(now_s_, now_s);
  update_thermal(now_s_);
  process_queue();
  if (!halted_ && autoreport_interval_s_ > 0.0 && now_s_ >= next_autoreport_s_) {
    emit(temperature_report());
    next_autoreport_s_ = now_s_ + autoreport_interval_s_;
  }
}

double VirtualFirmware::next_event_s() const {
  if (halted_) return kInfinity;
  double next = kInfinity;
  if (autoreport_interval_s_ > 0.0) next = std::min(next, next_autoreport_s_);
  switch (wait_) {
    case Wait::kNone:
      if (!queue_.empty() || input_.find('\n') != std::string::npos) next = now_s_;
      break;
    case Wait::kPlannerSlot:
    case Wait::kPlannerEmpty:
      next = std::min({next, next_busy_s_, planner_.empty() ? now_s_ : planner_.front().end_s});
      break;
    case Wait::kDwell:
    case Wait::kHoming:
      next = std::min({next, next_busy_s_, wait_until_s_, planner_.empty() ? now_s_ : planner_.front().end_s});
      break;
    case Wait::kHeatingHotend:
    case Wait::kHeatingBed:
      next = std::min(next, now_s_ + 0.1);
      break;
  }
  return next;
}

void VirtualFirmware::do_reset() {
  ++statistics_.resets;
  stopped_by_fault_ = true;
  input_.clear();
  queue_.clear();
  stop_planned_moves();
  wait_ = Wait::kNone;
  heating_wait_broken_ = false;
  current_started_ = false;
  last_line_number_ = 0;
  reset_motion();
  homed_ = false;
  feedrate_percent_ = 100.0;
  hotend_target_c_ = bed_target_c_ = 0.0;
  autoreport_interval_s_ = 0.0;
  if (observer_ != nullptr) observer_->on_reset();
  boot();
}

void VirtualFirmware::do_halt(const std::string& reason) {
  if (halted_) return;
  ++statistics_.halts;
  stopped_by_fault_ = true;
  halted_ = true;
  input_.clear();
  queue_.clear();
  stop_planned_moves();
  wait_ = Wait::kNone;
  hotend_target_c_ = bed_target_c_ = 0.0;
  emit("Error:Printer halted. kill() called!");
  (void)reason;
}

// ---------------------------------------------------------------------------------------------------------------
// Profile

VirtualFirmware::Options virtual_firmware_options_from_config(const ConfigNode& root) {
  VirtualFirmware::Options options;
  // The machine section is shared with the G-code model (configs/ender3-virtual.json); read what motion needs.
  const ConfigNode machine = root["machine"];
  if (machine.is_object()) {
    if (const auto size = machine.numbers_if("bed_size_mm")) {
      if (size->size() != 2) machine.fail("bed_size_mm", "expected [x, y]");
      options.axis_length_mm[0] = (*size)[0];
      options.axis_length_mm[1] = (*size)[1];
    }
    options.axis_length_mm[2] = machine.number_in_or("max_z_mm", 1.0, 2000.0, options.axis_length_mm[2]);
    const char* const axes[4] = {"x", "y", "z", "e"};
    const ConfigNode feedrates = machine["max_feedrate_mm_s"];
    const ConfigNode accelerations = machine["max_acceleration_mm_s2"];
    for (int axis = 0; axis < 4; ++axis) {
      options.max_feedrate_mm_s[axis] =
          feedrates.number_in_or(axes[axis], 0.01, 10000.0, options.max_feedrate_mm_s[axis]);
      options.max_acceleration_mm_s2[axis] =
          accelerations.number_in_or(axes[axis], 0.1, 1000000.0, options.max_acceleration_mm_s2[axis]);
    }
    options.print_acceleration_mm_s2 =
        machine.number_in_or("print_acceleration_mm_s2", 1.0, 100000.0, options.print_acceleration_mm_s2);
    options.travel_acceleration_mm_s2 =
        machine.number_in_or("travel_acceleration_mm_s2", 1.0, 100000.0, options.travel_acceleration_mm_s2);
    options.firmware_retract_mm =
        machine["firmware"]["firmware_retraction"].number_in_or("length_mm", 0.0, 50.0, options.firmware_retract_mm);
    options.arc_segment_mm = machine.number_in_or("arc_segment_mm", 0.01, 10.0, options.arc_segment_mm);
    options.junction_deviation_mm =
        machine.number_in_or("junction_deviation_mm", 0.0, 10.0, options.junction_deviation_mm);
  }
  const ConfigNode section = root["virtual_printer"];
  if (section.is_object()) {
    options.command_buffer_size =
        static_cast<int>(section.integer_in_or("command_buffer_size", 1, 64, options.command_buffer_size));
    options.planner_buffer_size =
        static_cast<int>(section.integer_in_or("planner_buffer_size", 1, 256, options.planner_buffer_size));
    options.advanced_ok = section.boolean_or("advanced_ok", options.advanced_ok);
    options.busy_interval_s = section.number_in_or("busy_interval_s", 0.01, 60.0, options.busy_interval_s);
    options.first_move_delay_s =
        section.number_in_or("first_move_delay_ms", 0.0, 1000.0, options.first_move_delay_s * 1000.0) / 1000.0;
    options.homing_feedrate_mm_s =
        section.number_in_or("homing_feedrate_mm_s", 0.1, 1000.0, options.homing_feedrate_mm_s);
    options.ambient_c = section.number_in_or("ambient_c", -20.0, 60.0, options.ambient_c);
    options.hotend_heating_c_per_s =
        section.number_in_or("hotend_heating_c_per_s", 0.01, 100.0, options.hotend_heating_c_per_s);
    options.bed_heating_c_per_s = section.number_in_or("bed_heating_c_per_s", 0.01, 100.0, options.bed_heating_c_per_s);
    const ConfigNode faults = section["faults"];
    if (faults.is_object()) {
      FaultOptions& f = options.faults;
      f.corrupt_received_rate = faults.number_in_or("corrupt_in", 0.0, 1.0, f.corrupt_received_rate);
      f.corrupt_sent_rate = faults.number_in_or("corrupt_out", 0.0, 1.0, f.corrupt_sent_rate);
      f.drop_ok_rate = faults.number_in_or("drop_ok", 0.0, 1.0, f.drop_ok_rate);
      f.duplicate_ok_rate = faults.number_in_or("dup_ok", 0.0, 1.0, f.duplicate_ok_rate);
      f.resend_without_ok_rate = faults.number_in_or("resend_without_ok", 0.0, 1.0, f.resend_without_ok_rate);
      f.busy_storm_rate = faults.number_in_or("busy_storm", 0.0, 1.0, f.busy_storm_rate);
      f.slow_read_rate = faults.number_in_or("slow_read", 0.0, 1.0, f.slow_read_rate);
      f.slow_read_ms = faults.number_in_or("slow_read_ms", 0.0, 60000.0, f.slow_read_ms);
      f.busy_storm_lines = static_cast<int>(faults.integer_in_or("busy_storm_lines", 1, 10000, f.busy_storm_lines));
      f.seed = static_cast<std::uint64_t>(
          faults.integer_in_or("seed", 0, std::numeric_limits<long long>::max(), static_cast<long long>(f.seed)));
    }
  }
  try {
    options.check();
  } catch (const ConfigError& error) {
    throw ConfigError(root.file() + ": " + error.what());
  }
  return options;
}

// ---------------------------------------------------------------------------------------------------------------
// Runner

VirtualPrinterRunner::VirtualPrinterRunner(Options options, FirmwareObserver* observer)
    : options_(std::move(options)), firmware_(options_.firmware) {
  if (!(options_.speedup > 0.0) || !std::isfinite(options_.speedup)) {
    throw ConfigError("virtual printer: speedup must be a positive number");
  }
  speedup_ = options_.speedup;
  if (!options_.executed_log_path.empty()) {
    executed_log_.open(options_.executed_log_path, std::ios::out | std::ios::trunc);
    if (!executed_log_) throw FileError(options_.executed_log_path.string() + ": cannot write the executed log");
    firmware_.set_executed_log(&executed_log_);
  }
  firmware_.set_observer(observer);
  if (!options_.symlink_path.empty()) pty_.create_symlink(options_.symlink_path);
  thread_ = std::thread([this] { run(); });
}

VirtualPrinterRunner::~VirtualPrinterRunner() { stop(); }

void VirtualPrinterRunner::stop() {
  stop_ = true;
  if (thread_.joinable()) thread_.join();
}

std::vector<ExecutedCommand> VirtualPrinterRunner::executed() const {
  std::lock_guard lock(mutex_);
  return firmware_.executed();
}

VirtualFirmware::Statistics VirtualPrinterRunner::statistics() const {
  std::lock_guard lock(mutex_);
  return firmware_.statistics();
}

std::size_t VirtualPrinterRunner::executed_count() const {
  std::lock_guard lock(mutex_);
  return firmware_.executed().size();
}

bool VirtualPrinterRunner::in_motion() const {
  std::lock_guard lock(mutex_);
  return firmware_.in_motion();
}

std::vector<ExecutedCommand> VirtualPrinterRunner::emergency_commands() const {
  std::lock_guard lock(mutex_);
  return firmware_.emergency_commands();
}

AxesPosition VirtualPrinterRunner::logical_position() const {
  std::lock_guard lock(mutex_);
  return firmware_.logical_position();
}

bool VirtualPrinterRunner::halted() const {
  std::lock_guard lock(mutex_);
  return firmware_.halted();
}

std::string VirtualFirmware::describe_state() const {
  static const char* const kWaits[] = {"none",           "planner slot", "planner empty", "dwell",
                                       "heating hotend", "heating bed",  "homing"};
  std::string text = "waiting for ";
  text += kWaits[static_cast<int>(wait_)];
  text += ", " + std::to_string(queue_.size()) + " queued";
  if (!queue_.empty()) text += " (front: " + queue_.front().command + ")";
  text += ", planner " + std::to_string(planner_.size());
  if (!planner_.empty()) text += " (front ends at " + std::to_string(planner_.front().end_s) + " s)";
  text += ", now " + std::to_string(now_s_) + " s, next event " + std::to_string(next_event_s()) + " s, last line " +
          std::to_string(last_line_number_) + ", " + std::to_string(input_.size()) + " bytes unread" +
          (halted_ ? ", halted" : "");
  return text;
}

std::string VirtualPrinterRunner::describe_state() const {
  std::lock_guard lock(mutex_);
  return firmware_.describe_state();
}

std::chrono::steady_clock::time_point VirtualPrinterRunner::host_time_of(double sim_s) const {
  std::lock_guard lock(clock_mutex_);
  return anchor_host_ + std::chrono::duration_cast<std::chrono::steady_clock::duration>(
                            std::chrono::duration<double>((sim_s - anchor_sim_) / speedup_));
}

double VirtualPrinterRunner::sim_time_of(std::chrono::steady_clock::time_point host_time) const {
  std::lock_guard lock(clock_mutex_);
  return anchor_sim_ + std::chrono::duration<double>(host_time - anchor_host_).count() * speedup_;
}

double VirtualPrinterRunner::speedup() const {
  std::lock_guard lock(clock_mutex_);
  return speedup_;
}

void VirtualPrinterRunner::set_speedup(double speedup) {
  if (!(speedup > 0.0) || !std::isfinite(speedup)) throw ConfigError("virtual printer: speedup must be positive");
  const auto now = std::chrono::steady_clock::now();
  std::lock_guard lock(clock_mutex_);
  anchor_sim_ += std::chrono::duration<double>(now - anchor_host_).count() * speedup_;
  anchor_host_ = now;
  speedup_ = speedup;
}

std::vector<PlannedMove> VirtualPrinterRunner::moves_between(double from_s, double to_s) const {
  std::lock_guard lock(mutex_);
  return firmware_.moves_between(from_s, to_s);
}

std::string VirtualPrinterRunner::failure() const {
  std::lock_guard lock(mutex_);
  return failure_;
}

void VirtualPrinterRunner::run() {
  // The master is non-blocking: with no host reading, output is dropped (as on a real serial line) instead of
  // blocking the firmware.
  const int fd = pty_.master_fd();
  ::fcntl(fd, F_SETFL, ::fcntl(fd, F_GETFL) | O_NONBLOCK);
  auto simulated_now = [&] { return sim_time_of(std::chrono::steady_clock::now()); };
  std::string pending_output;
  {
    std::lock_guard lock(mutex_);
    firmware_.boot();
    pending_output = firmware_.take_output();
  }
  char buffer[4096];
  try {
    while (!stop_) {
      double wait_ms = 20.0;
      {
        std::lock_guard lock(mutex_);
        const double next = firmware_.next_event_s();
        if (std::isfinite(next)) wait_ms = std::clamp((next - simulated_now()) / speedup() * 1000.0, 0.0, 20.0);
      }
      pollfd descriptor{fd, static_cast<short>(POLLIN | (pending_output.empty() ? 0 : POLLOUT)), 0};
      // ppoll, not poll: poll's whole milliseconds would make the firmware's next event (a move's end, the ok
      // of an M400 after it) up to 1 ms of wall time late, i.e. speed-up ms of simulated time, and a sweep's frames
      // are placed on the motion by that ok.
      const long long wait_ns = static_cast<long long>(wait_ms * 1e6);
      const timespec timeout{static_cast<time_t>(wait_ns / 1000000000LL), static_cast<long>(wait_ns % 1000000000LL)};
      const int ready = ::ppoll(&descriptor, 1, &timeout, nullptr);
      std::string received;
      if (ready > 0 && (descriptor.revents & POLLIN)) {
        const ssize_t count = ::read(fd, buffer, sizeof buffer);
        if (count > 0) received.assign(buffer, static_cast<std::size_t>(count));
      }
      std::optional<double> pause_ms;
      {
        std::lock_guard lock(mutex_);
        if (!received.empty()) firmware_.receive(received);
        firmware_.advance(simulated_now());
        pending_output += firmware_.take_output();
        pause_ms = firmware_.take_read_pause_ms();
      }
      while (!pending_output.empty()) {
        const ssize_t count = ::write(fd, pending_output.data(), pending_output.size());
        if (count <= 0) break;
        pending_output.erase(0, static_cast<std::size_t>(count));
      }
      if (pending_output.size() > (1u << 20)) pending_output.clear();  // nobody is listening
      if (pause_ms) std::this_thread::sleep_for(std::chrono::duration<double, std::milli>(*pause_ms));
    }
  } catch (const std::exception& error) {
    std::lock_guard lock(mutex_);
    failure_ = error.what();
  }
}

cv::Mat render_frame(VirtualScanner& scanner, const DepositionModel& deposition, const VirtualPrinterRunner& runner,
                     CaptureLog* log) {
  const AxesPosition head = deposition.head_position();
  const bool moving = runner.in_motion();
  const std::size_t after_command = runner.executed_count();
  cv::Mat frame = scanner.render_at(head);
  if (log != nullptr) log->record(head, moving, after_command);
  return frame;
}

}  // namespace layerscan::sim
