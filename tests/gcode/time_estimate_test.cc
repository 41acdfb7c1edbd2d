#include "layerscan/gcode/time_estimate.h"

#include <catch2/catch.hpp>
#include <cmath>

using namespace layerscan::gcode;

TEST_CASE("time estimate: one move follows the trapezoid", "[gcode][time]") {
  MachineProfile profile;
  profile.limits.max_feedrate_mm_s = {500, 500, 5, 25};
  profile.limits.max_acceleration_mm_s2 = {1000, 1000, 100, 5000};
  profile.limits.travel_acceleration_mm_s2 = 1000;
  // 100 mm at 50 mm/s, a = 1000: accelerate 1.25 mm in 0.05 s, cruise 97.5 mm, decelerate 0.05 s.
  const TimeEstimate long_move = estimate_print_time("G28\nG1 X100 F3000\n", profile, 0.0);
  CHECK(long_move.total_s == Approx(0.05 + 97.5 / 50 + 0.05).epsilon(1e-9));
  // 1 mm never reaches 50 mm/s: triangle with peak sqrt(a d) = 31.6 mm/s, t = 2 sqrt(d / a).
  const TimeEstimate short_move = estimate_print_time("G28\nG1 X1 F3000\n", profile, 0.0);
  CHECK(short_move.total_s == Approx(2 * std::sqrt(1.0 / 1000)).epsilon(1e-9));
  // The Z limit (5 mm/s) caps a Z move whatever F says.
  const TimeEstimate z_move = estimate_print_time("G28\nG1 Z10 F6000\n", profile, 0.0);
  CHECK(z_move.total_s > 2.0);
  // M220 S200 halves a cruise-dominated move.
  const TimeEstimate fast = estimate_print_time("G28\nM220 S200\nG1 X100 F1500\n", profile, 0.0);
  CHECK(fast.total_s == Approx(long_move.total_s).epsilon(1e-9));
}

TEST_CASE("time estimate: corners slow down, straight lines do not", "[gcode][time]") {
  const MachineProfile profile;
  const TimeEstimate straight = estimate_print_time("G28\nG1 X50 F6000\nG1 X100\n", profile, 0.0);
  const TimeEstimate one = estimate_print_time("G28\nG1 X100 F6000\n", profile, 0.0);
  CHECK(straight.total_s == Approx(one.total_s).epsilon(1e-9));
  const TimeEstimate corner = estimate_print_time("G28\nG1 X50 F6000\nG1 Y50\n", profile, 0.0);
  const TimeEstimate reversal = estimate_print_time("G28\nG1 X50 F6000\nG1 X0\n", profile, 0.0);
  CHECK(corner.total_s > one.total_s);
  CHECK(reversal.total_s > corner.total_s);
}

TEST_CASE("time estimate: scan blocks and snapshots count as scan time", "[gcode][time]") {
  const MachineProfile profile;
  const TimeEstimate estimate = estimate_print_time(
      "G28\nG1 X10 F3000\n@layerscan begin layer=0\nG1 X20\nM400\n@layerscan snapshot layer=0 step=0\nG4 P500\n"
      "@layerscan end layer=0\nG1 X30\n",
      profile, 0.25);
  CHECK(estimate.snapshot_count == 1);
  CHECK(estimate.scan_s > 0.75);
  CHECK(estimate.print_s > 0.0);
  CHECK(estimate.total_s == Approx(estimate.scan_s + estimate.print_s));
  CHECK(format_duration(3723) == "1h 02m 03s");
}
