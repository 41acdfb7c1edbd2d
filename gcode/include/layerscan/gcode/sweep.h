// Continuous sweeps: the head crosses the part in one straight move at constant speed while the camera streams,
// and each frame is placed on that move by its exposure time. The move is isolated by M400 before and after it
// (scan_plan.h), so the firmware runs it from rest to rest: a trapezoid (a triangle when too short to reach the
// speed), which is what PassMotion describes and what the host places the frames on.
//
//   PassMotion motion{length_mm, speed_mm_s, acceleration_mm_s2};
//   motion.duration_s()          // rest to rest
//   motion.distance_at(t_s)      // from the start of the move, t in [0, duration]
//
// Why the speed is what it is (choose_sweep_speed): one profile per frame, so the spacing along the pass is
// speed / frame rate, at most the spacing asked for (step_mm: 1 mm at 30 fps is 30 mm/s); and the line must not
// smear over more than a tenth of that spacing during one exposure (speed x exposure <= spacing / 10: 33 mm/s
// for 3 ms). The slower of the two, within the machine's feedrate; a long exposure makes the pass slower and
// its profiles denser, never blurrier.
#pragma once

#include <string>

namespace layerscan::gcode {

// What the host spends at each end of a pass, synchronising (M400, then M114 to check the position): two round
// trips over the serial link, for the time estimate (the snapshot's equivalent is ScanPlanOptions::snapshot_time_s).
constexpr double kPassSyncS = 0.05;

struct PassMotion {
  double length_mm = 0.0;
  double speed_mm_s = 0.0;          // the cruise speed asked for (reached only if the move is long enough)
  double acceleration_mm_s2 = 0.0;  // the firmware's for a travel move

  double duration_s() const;
  // Distance covered after t seconds of motion (clamped to [0, length]).
  double distance_at(double t_s) const;
  // The speed actually reached (lower than speed_mm_s for a triangle).
  double peak_speed_mm_s() const;
  // The distance the head needs to reach the cruise speed from rest.
  double ramp_mm() const;
};

struct SweepSettings {
  double frame_rate_hz = 30.0;     // the camera's stream rate
  double exposure_ms = 3.0;        // one frame's exposure (laser lines are bright: short exposures suffice)
  double spacing_mm = 0.0;         // between profiles along the pass; 0: the stepped scan's step_mm
  double max_blur_fraction = 0.1;  // motion during one exposure, at most this fraction of the spacing
  double lead_mm = 1.0;            // beyond the ramp at each end of a pass
  // The nozzle's height above the highest material during a sweep (the stepped scan's is clearance_mm): a pass
  // moves like a travel move, and slicers travel over the part with at most a z-hop; 2 mm keeps the lift to
  // 0.4 s each way at an Ender's 5 mm/s.
  double clearance_mm = 2.0;
  double max_motion_delay_s = 0.5;  // a pass whose motion starts later than this after the command failed
  // How far the host-to-motion delay of a pass may stray from the delay measured on the earlier passes before
  // the pass's timing counts as failed (and its block is re-run stepped). A pass accepted at the bound places its
  // frames speed x this off (0.15 mm at 30 mm/s): well under the least layer shift reported (0.3 mm), which a
  // 20 ms bound let a late acknowledgement fake (the box on the virtual printer, a pass 18 ms late: 0.33 mm).
  double delay_tolerance_s = 0.005;

  std::string check() const;  // "" or the problems
};

struct SweepSpeed {
  double speed_mm_s = 0.0;
  double spacing_mm = 0.0;  // speed / frame rate
  double blur_mm = 0.0;     // speed x exposure
};

// `step_mm`: the spacing when settings.spacing_mm is 0; `max_speed_mm_s`: the machine's (and the profile's travel)
// limit along the pass.
SweepSpeed choose_sweep_speed(const SweepSettings& settings, double step_mm, double max_speed_mm_s);

}  // namespace layerscan::gcode
