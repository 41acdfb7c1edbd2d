#include "layerscan/daemon/sweep_timing.h"

#include <catch2/catch.hpp>
#include <chrono>
#include <vector>

using namespace layerscan::daemon;
using layerscan::gcode::PassMotion;
using layerscan::gcode::SweepSettings;
using Clock = std::chrono::steady_clock;

namespace {

Clock::duration seconds(double s) {
  return std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s));
}

// A pass as a printer runs it: commanded at t0, moving `delay` later for motion.duration_s(), the M400 behind it
// acknowledged `ack` after the motion ended; frames at `rate` from `phase` after the command (host seconds =
// printer seconds / scale).
struct Run {
  PassTiming timing;
  std::vector<Clock::time_point> exposures;
  std::vector<double> true_distance_mm;  // where the head was mid-exposure
};

Run run(const PassMotion& motion, double delay, double ack, double rate, double phase, double exposure,
        double scale = 1.0) {
  Run out;
  const Clock::time_point t0 = Clock::time_point{} + std::chrono::hours(1);
  out.timing.sent_at = t0;
  out.timing.settled_at = t0 + seconds((delay + motion.duration_s() + ack) / scale);
  for (double t = phase; t < delay + motion.duration_s() + ack; t += 1.0 / rate) {
    out.exposures.push_back(t0 + seconds(t / scale));
    out.true_distance_mm.push_back(motion.distance_at(t + exposure / 2 - delay));
  }
  return out;
}

}  // namespace

TEST_CASE("sweep timing: frames are placed on the motion anchored at its end, whatever the start delay",
          "[daemon][sweep]") {
  const PassMotion motion{60.0, 30.0, 500.0};
  for (double scale : {1.0, 20.0}) {
    for (double delay : {0.02, 0.12}) {
      INFO("delay " << delay << " s, time scale " << scale);
      SweepTimer timer(SweepSettings{}, scale);
      const Run pass = run(motion, delay, 0.0, 30.0, 0.013, 0.003, scale);
      const PassPlacement placed = timer.place(motion, pass.timing, pass.exposures, 0.003);
      REQUIRE(placed.ok);
      CHECK(placed.delay_s == Approx(delay).margin(1e-6));
      CHECK(placed.frames.size() == Approx(motion.duration_s() * 30.0).margin(1.5));
      for (const PlacedFrame& frame : placed.frames) {
        CHECK(frame.distance_mm == Approx(pass.true_distance_mm[frame.frame]).margin(1e-3));
      }
      CHECK(placed.median_spacing_mm == Approx(1.0).margin(1e-3));
      CHECK(placed.blur_mm == Approx(0.09));
    }
  }
}

TEST_CASE("sweep timing: a pass whose motion does not match its delay fails the check", "[daemon][sweep]") {
  const PassMotion motion{60.0, 30.0, 500.0};
  SweepTimer timer(SweepSettings{}, 1.0);
  for (int k = 0; k < 3; ++k) {
    const Run pass = run(motion, 0.05, 0.0, 30.0, 0.0, 0.003);
    REQUIRE(timer.place(motion, pass.timing, pass.exposures, 0.003).ok);
  }
  REQUIRE(timer.calibrated_delay_s());
  CHECK(*timer.calibrated_delay_s() == Approx(0.05).margin(1e-6));
  // The head stopped for 80 ms during the pass: the end anchor is off by that much.
  const Run stalled = run(motion, 0.13, 0.0, 30.0, 0.0, 0.003);
  const PassPlacement late = timer.place(motion, stalled.timing, stalled.exposures, 0.003);
  CHECK_FALSE(late.ok);
  CHECK(late.frames.empty());
  CHECK_THAT(late.problem, Catch::Contains("earlier passes"));
  // Faster than the planned motion allows: the firmware's acceleration or speed is not the profile's.
  const Run fast = run(PassMotion{60.0, 45.0, 500.0}, 0.0, 0.0, 30.0, 0.0, 0.003);
  CHECK_THAT(timer.place(motion, fast.timing, fast.exposures, 0.003).problem, Catch::Contains("sooner"));
  // A camera that delivered a third of its frames.
  Run sparse = run(motion, 0.05, 0.0, 30.0, 0.0, 0.003);
  std::vector<Clock::time_point> every_third;
  for (std::size_t i = 0; i < sparse.exposures.size(); i += 3) every_third.push_back(sparse.exposures[i]);
  CHECK_THAT(timer.place(motion, sparse.timing, every_third, 0.003).problem, Catch::Contains("dropped"));
}

TEST_CASE("sweep timing: with no calibration yet only the bounds apply", "[daemon][sweep]") {
  const PassMotion motion{40.0, 30.0, 500.0};
  SweepSettings settings;
  settings.max_motion_delay_s = 0.2;
  SweepTimer timer(settings, 1.0);
  const Run slow = run(motion, 0.3, 0.0, 30.0, 0.0, 0.003);
  CHECK_THAT(timer.place(motion, slow.timing, slow.exposures, 0.003).problem, Catch::Contains("longer"));
  CHECK_FALSE(timer.calibrated_delay_s());
}
