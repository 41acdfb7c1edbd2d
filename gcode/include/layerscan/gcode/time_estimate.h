// Kinematic print-time estimate: trapezoidal velocity profiles with look-ahead (junction deviation corners,
// backward/forward passes like Grbl/Marlin's planner), per-axis feedrate and acceleration limits from the
// profile (and M201/M203/M204/M205 in the file), M220. Time inside `@layerscan` blocks is the scan time, with
// `snapshot_time_s` per snapshot. Heating waits (M109/M190) and homing are not counted (unknowable here).
#pragma once

#include <cstddef>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/gcode/machine_state.h"

namespace layerscan::gcode {

struct TimeEstimate {
  double total_s = 0.0;
  double scan_s = 0.0;   // inside @layerscan blocks
  double print_s = 0.0;  // total - scan
  std::size_t move_count = 0;
  std::size_t snapshot_count = 0;
  std::vector<double> scan_block_s;       // each `@layerscan begin` .. `end` block, in file order
  std::vector<double> elapsed_at_mark_s;  // from the start to each of the mark lines asked for
  // Scan time relative to the print time, in percent.
  double overhead_percent() const { return print_s > 0 ? 100.0 * scan_s / print_s : 0.0; }
};

// `mark_lines` (1-based, ascending; e.g. each layer's first line): the elapsed time when each is reached, so a
// layer's print time is the difference of two marks. A mark past the end gets the total.
TimeEstimate estimate_print_time(std::string_view text, const MachineProfile& profile, double snapshot_time_s,
                                 const std::vector<std::size_t>& mark_lines = {});

// "1h 02m 03s"
std::string format_duration(double seconds);

}  // namespace layerscan::gcode
