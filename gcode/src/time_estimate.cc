#include "layerscan/gcode/time_estimate.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <vector>

#include "layerscan/gcode/scan_plan.h"
#include "layerscan/gcode/sweep.h"

namespace layerscan::gcode {
namespace {

struct Block {
  double length_mm = 0.0;
  double nominal_mm_s = 0.0;
  double acceleration_mm_s2 = 1.0;
  double max_entry_mm_s = 0.0;  // junction limit with the previous block
  double fixed_s = 0.0;         // dwell / snapshot (length 0)
  std::array<double, 3> unit{};
  bool xyz = false;
  bool scan = false;
  int scan_block = -1;  // index of the @layerscan block it belongs to
};

double trapezoid_time(double entry, double exit, double nominal, double acceleration, double length) {
  if (length <= 0) return 0.0;
  nominal = std::max(nominal, std::max(entry, exit));
  const double accelerate = (nominal * nominal - entry * entry) / (2 * acceleration);
  const double decelerate = (nominal * nominal - exit * exit) / (2 * acceleration);
  if (accelerate + decelerate <= length) {
    return (nominal - entry) / acceleration + (nominal - exit) / acceleration +
           (length - accelerate - decelerate) / nominal;
  }
  const double peak = std::sqrt(std::max(0.0, (2 * acceleration * length + entry * entry + exit * exit) / 2));
  return std::max(0.0, (peak - entry) / acceleration) + std::max(0.0, (peak - exit) / acceleration);
}

class Planner {
 public:
  // The @layerscan block the following motion belongs to (-1: none).
  void set_scan_block(int index) { scan_block_ = index; }
  std::size_t size() const { return blocks_.size(); }

  void add_motion(const std::array<double, 4>& from, const std::array<double, 4>& to, double e_mm,
                  const MachineState& state, bool scan) {
    const double dx = to[kX] - from[kX], dy = to[kY] - from[kY], dz = to[kZ] - from[kZ];
    const double xyz = std::sqrt(dx * dx + dy * dy + dz * dz);
    const MotionLimits& limits = state.limits;
    Block block;
    block.scan = scan;
    block.scan_block = scan_block_;
    const double requested = state.feedrate_mm_min / 60.0 * state.feedrate_percent / 100.0;
    if (xyz > 1e-9) {
      block.xyz = true;
      block.length_mm = xyz;
      block.unit = {dx / xyz, dy / xyz, dz / xyz};
      double speed = requested;
      double acceleration = e_mm > 0 ? limits.print_acceleration_mm_s2 : limits.travel_acceleration_mm_s2;
      const double components[4] = {std::abs(dx), std::abs(dy), std::abs(dz), std::abs(e_mm)};
      for (int axis = 0; axis < 4; ++axis) {
        if (components[axis] <= 0) continue;
        const double share = components[axis] / xyz;
        speed = std::min(speed, limits.max_feedrate_mm_s[axis] / share);
        acceleration = std::min(acceleration, limits.max_acceleration_mm_s2[axis] / share);
      }
      block.nominal_mm_s = std::max(speed, 0.1);
      block.acceleration_mm_s2 = std::max(acceleration, 1.0);
    } else if (std::abs(e_mm) > 1e-9) {
      block.length_mm = std::abs(e_mm);
      block.nominal_mm_s = std::max(0.1, std::min(requested, limits.max_feedrate_mm_s[kE]));
      block.acceleration_mm_s2 =
          std::max(1.0, std::min(limits.retract_acceleration_mm_s2, limits.max_acceleration_mm_s2[kE]));
    } else {
      return;
    }
    if (block.xyz && !blocks_.empty() && blocks_.back().xyz) {
      const Block& previous = blocks_.back();
      const double cos_theta =
          -(previous.unit[0] * block.unit[0] + previous.unit[1] * block.unit[1] + previous.unit[2] * block.unit[2]);
      double junction = std::min(previous.nominal_mm_s, block.nominal_mm_s);
      if (cos_theta > 0.999999) {
        junction = 0.0;  // reversal
      } else if (cos_theta > -0.999999) {
        const double sin_half = std::sqrt(0.5 * (1.0 - cos_theta));
        const double limit = std::sqrt(block.acceleration_mm_s2 * limits.junction_deviation_mm * sin_half /
                                       std::max(1e-9, 1.0 - sin_half));
        junction = std::min(junction, limit);
      }
      block.max_entry_mm_s = junction;
    }
    blocks_.push_back(block);
  }

  void add_fixed(double seconds, bool scan) {
    Block block;
    block.fixed_s = seconds;
    block.scan = scan;
    block.scan_block = scan_block_;
    blocks_.push_back(block);
  }

  // `mark_blocks[k]`: the number of blocks planned when mark k was reached.
  void finish(TimeEstimate& estimate, const std::vector<std::size_t>& mark_blocks) {
    const std::size_t n = blocks_.size();
    std::vector<double> speed(n + 1, 0.0);  // speed[i]: at the start of block i
    for (std::size_t i = 0; i < n; ++i) speed[i] = blocks_[i].max_entry_mm_s;
    speed[n] = 0.0;
    for (std::size_t i = n; i-- > 0;) {
      const Block& b = blocks_[i];
      speed[i] = std::min(speed[i], std::sqrt(speed[i + 1] * speed[i + 1] + 2 * b.acceleration_mm_s2 * b.length_mm));
    }
    speed[0] = 0.0;
    for (std::size_t i = 0; i < n; ++i) {
      const Block& b = blocks_[i];
      speed[i + 1] = std::min(speed[i + 1], std::sqrt(speed[i] * speed[i] + 2 * b.acceleration_mm_s2 * b.length_mm));
    }
    std::size_t mark = 0;
    for (std::size_t i = 0; i < n; ++i) {
      for (; mark < mark_blocks.size() && mark_blocks[mark] <= i; ++mark)
        estimate.elapsed_at_mark_s[mark] = estimate.total_s;
      const Block& b = blocks_[i];
      const double t =
          b.fixed_s + trapezoid_time(speed[i], speed[i + 1], b.nominal_mm_s, b.acceleration_mm_s2, b.length_mm);
      estimate.total_s += t;
      if (b.scan) estimate.scan_s += t;
      if (b.scan_block >= 0) estimate.scan_block_s[static_cast<std::size_t>(b.scan_block)] += t;
    }
    for (; mark < mark_blocks.size(); ++mark) estimate.elapsed_at_mark_s[mark] = estimate.total_s;
    estimate.move_count = n;
  }

 private:
  std::vector<Block> blocks_;
  int scan_block_ = -1;
};

}  // namespace

TimeEstimate estimate_print_time(std::string_view text, const MachineProfile& profile, double snapshot_time_s,
                                 const std::vector<std::size_t>& mark_lines) {
  TimeEstimate estimate;
  estimate.elapsed_at_mark_s.assign(mark_lines.size(), 0.0);
  std::vector<std::size_t> mark_blocks;  // planner blocks before each mark line
  mark_blocks.reserve(mark_lines.size());
  Machine machine(profile);
  Planner planner;
  Line line;
  LineSplitter splitter(text);
  std::string_view view;
  std::size_t number = 0;
  bool in_scan = false;
  while (splitter.next(view, number)) {
    while (mark_blocks.size() < mark_lines.size() && mark_lines[mark_blocks.size()] <= number) {
      mark_blocks.push_back(planner.size());
    }
    parse_line(view, line);
    if (line.kind == LineKind::kHostCommand && line.name == kMarkerCommand) {
      if (line.arguments.rfind("begin", 0) == 0) {
        in_scan = true;
        planner.set_scan_block(static_cast<int>(estimate.scan_block_s.size()));
        estimate.scan_block_s.push_back(0.0);
      }
      if (line.arguments.rfind("end", 0) == 0) {
        in_scan = false;
        planner.set_scan_block(-1);
      }
      if (line.arguments.rfind("snapshot", 0) == 0) {
        planner.add_fixed(snapshot_time_s, in_scan);
        ++estimate.snapshot_count;
      }
      if (line.arguments.rfind("sweep", 0) == 0) planner.add_fixed(kPassSyncS, in_scan);  // sweep, sweep_end
      continue;
    }
    const Move& move = machine.execute(line, number);
    switch (move.kind) {
      case Move::Kind::kLinear:
        planner.add_motion(move.from, move.to, move.e_filament_mm, machine.state(), in_scan);
        break;
      case Move::Kind::kArc: {
        std::array<double, 4> previous = move.from;
        const double length = std::max(1e-9, move.xyz_length_mm());
        for_each_move_point(move, profile.arc_segment_mm, [&](const std::array<double, 4>& point) {
          const double chord = std::hypot(point[kX] - previous[kX], point[kY] - previous[kY]);
          planner.add_motion(previous, point, move.e_filament_mm * chord / length, machine.state(), in_scan);
          previous = point;
        });
        break;
      }
      case Move::Kind::kFirmwareRetract:
      case Move::Kind::kFirmwareUnretract: {
        MachineState state = machine.state();
        state.feedrate_mm_min = move.feedrate_mm_min;
        planner.add_motion(move.from, move.to, move.e_filament_mm, state, in_scan);
        break;
      }
      case Move::Kind::kDwell:
        planner.add_fixed(move.dwell_s, in_scan);
        break;
      default:
        break;
    }
  }
  while (mark_blocks.size() < mark_lines.size()) mark_blocks.push_back(planner.size());
  planner.finish(estimate, mark_blocks);
  estimate.print_s = estimate.total_s - estimate.scan_s;
  return estimate;
}

std::string format_duration(double seconds) {
  const long long total = static_cast<long long>(std::llround(std::max(0.0, seconds)));
  char buffer[64];
  std::snprintf(buffer, sizeof buffer, "%lldh %02lldm %02llds", total / 3600, (total / 60) % 60, total % 60);
  return buffer;
}

}  // namespace layerscan::gcode
