// A sweep's frames, placed on its pass (gcode/sweep.h), and the check that says whether the placement can be
// trusted. The pass is one move from rest to rest, isolated by M400 on both sides, so its motion is a known
// trapezoid of duration T; what is not known is when it started. The firmware waits an unknown, fixed delay
// before it starts a move into an empty planner (Marlin: BLOCK_DELAY_FOR_1ST_MOVE), and the host's command takes
// its time on the wire. The end is known better: the M400 behind the pass is acknowledged when the motion has
// ended. So the motion is anchored at its end, start = settled - T, and the delay (start - sent) is what the
// check watches: never negative, never above a bound, and once a few passes have measured it, within a tolerance
// of their lower quartile. A pass that fails the check is not placed at all; its block is re-run stepped.
//
//   SweepTimer timer(settings.sweep, time_scale);
//   PassPlacement placed = timer.place(pass.motion(), {sent_at, settled_at}, exposures, camera.exposure_s());
//   if (!placed.ok) ... re-run stepped, placed.problem says why
//   for (const PlacedFrame& frame : placed.frames) ... frame.distance_mm along the pass
#pragma once

#include <chrono>
#include <cstddef>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/gcode/sweep.h"

namespace layerscan::daemon {

struct PassTiming {
  std::chrono::steady_clock::time_point sent_at;     // the pass's move first went out
  std::chrono::steady_clock::time_point settled_at;  // the M400 behind it was acknowledged
};

struct PlacedFrame {
  std::size_t frame = 0;     // index into the exposures given
  double time_s = 0.0;       // mid-exposure, from the start of the motion (printer seconds)
  double distance_mm = 0.0;  // along the pass from its start
};

struct PassPlacement {
  bool ok = false;
  std::string problem;   // why the timing cannot be trusted (not ok)
  double delay_s = 0.0;  // command to motion start, printer seconds
  double duration_s = 0.0;
  std::vector<PlacedFrame> frames;  // those exposed while the head moved, in order
  double median_spacing_mm = 0.0;   // between successive placed frames
  double blur_mm = 0.0;             // peak speed x exposure
};

class SweepTimer {
 public:
  // `time_scale`: printer seconds per host second (1 on a real printer; the virtual printer's speed-up).
  SweepTimer(gcode::SweepSettings settings, double time_scale);

  // `exposed_at`: each streamed frame's start of exposure, host clock; `exposure_s`: its length (printer s).
  PassPlacement place(const gcode::PassMotion& motion, const PassTiming& timing,
                      const std::vector<std::chrono::steady_clock::time_point>& exposed_at, double exposure_s);

  // The delay of the passes measured so far, accepted or not: their lower quartile (the host's latency only ever
  // makes an acknowledgement late, and a few late passes at the start must not make every later one look early);
  // nullopt before kCalibrationPasses of them.
  std::optional<double> calibrated_delay_s() const;
  static constexpr std::size_t kCalibrationPasses = 2;

 private:
  double printer_seconds(std::chrono::steady_clock::duration host) const;

  gcode::SweepSettings settings_;
  double time_scale_ = 1.0;
  std::vector<double> delays_s_;  // of the passes measured (within the bounds)
};

}  // namespace layerscan::daemon
