#include "layerscan/daemon/sweep_timing.h"

#include <algorithm>
#include <catch2/catch.hpp>
#include <chrono>
#include <cmath>
#include <string>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/sim/virtual_rig.h"
#include "layerscan/sim/virtual_stream_camera.h"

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

TEST_CASE("sweep timing: passes acknowledged late at the start do not fail every later one", "[daemon][sweep]") {
  const PassMotion motion{60.0, 30.0, 500.0};
  SweepTimer timer(SweepSettings{}, 1.0);  // 5 ms of tolerance
  // The host was busy: the first two passes' M400 answers were read 22 ms late.
  for (int k = 0; k < 2; ++k) {
    const Run late = run(motion, 0.122, 0.0, 30.0, 0.0, 0.003);
    timer.place(motion, late.timing, late.exposures, 0.003);
  }
  // The firmware's own 100 ms: refused while the late passes are most of what was measured, then the rule.
  int accepted = 0;
  for (int k = 0; k < 6; ++k) {
    const Run pass = run(motion, 0.100, 0.0, 30.0, 0.0, 0.003);
    accepted += timer.place(motion, pass.timing, pass.exposures, 0.003).ok ? 1 : 0;
  }
  CHECK(accepted >= 4);
  REQUIRE(timer.calibrated_delay_s());
  CHECK(*timer.calibrated_delay_s() == Approx(0.100).margin(1e-6));
  // And a late one now fails.
  const Run late = run(motion, 0.122, 0.0, 30.0, 0.0, 0.003);
  CHECK_FALSE(timer.place(motion, late.timing, late.exposures, 0.003).ok);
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

// The whole chain on the virtual printer: Marlin's first-move delay (unknown to the timer), timestamp jitter, the
// client's own clock. Each frame the timer places is compared with where the virtual camera truly had the head.
TEST_CASE("sweep timing: on the virtual printer, frames land where the head was", "[daemon][sweep][rig]") {
  const auto profile = layerscan::load_config(std::string(LAYERSCAN_SOURCE_DIR) + "/configs/ender3-virtual.json");
  for (double delay_ms : {20.0, 120.0}) {
    INFO("first-move delay " << delay_ms << " ms");
    layerscan::sim::VirtualRigOptions options;
    // In real time, as on a printer: a late wake-up of the host's thread (a few milliseconds on a loaded 2-core
    // machine running the suite) is that much printer time, not ten times it as at the profile's stream_speedup.
    options.speedup = 1.0;
    options.first_move_delay_ms = delay_ms;
    layerscan::sim::VirtualStreamOptions stream = layerscan::sim::VirtualStreamOptions::from_config(profile);
    stream.speedup = 0.0;
    stream.timestamp_jitter_ms = 2.0;
    options.stream = stream;
    layerscan::sim::VirtualRig rig(profile, options);
    layerscan::printer::MarlinClient client(rig.port(), layerscan::printer::MarlinClient::Options{});
    client.connect();
    client.wait_for(client.enqueue("G28"));
    SweepTimer timer(SweepSettings{}, rig.speedup());
    const PassMotion motion{60.0, 30.0, 500.0};
    for (int pass = 0; pass < 3; ++pass) {
      INFO("pass " << pass);
      const double from = pass % 2 == 0 ? 20.0 : 80.0;
      const double to = pass % 2 == 0 ? 80.0 : 20.0;
      client.stream({"G1 X" + std::to_string(from) + " Y100 Z5 F6000"});
      rig.camera().start_stream();
      const layerscan::printer::StreamResult synced = client.stream({"G1 X" + std::to_string(to) + " F1800"});
      REQUIRE(synced.first_sent_at);
      REQUIRE(synced.settled_at);
      const std::vector<layerscan::printer::Snapshot> frames = rig.camera().stop_stream();
      const std::vector<layerscan::sim::StreamedFrame> truth = rig.stream_camera().last_stream();
      std::vector<Clock::time_point> exposures;
      for (const auto& frame : frames) exposures.push_back(frame.exposed_at);
      const PassPlacement placed =
          timer.place(motion, {*synced.first_sent_at, *synced.settled_at}, exposures, rig.camera().exposure_s());
      INFO(placed.problem);
      REQUIRE(placed.ok);
      CHECK(placed.delay_s == Approx(delay_ms / 1000.0).margin(0.01));
      double worst_mm = 0.0;
      for (const PlacedFrame& at : placed.frames) {
        const auto actual = std::find_if(truth.begin(), truth.end(), [&](const layerscan::sim::StreamedFrame& frame) {
          return frame.sequence == frames[at.frame].sequence;
        });
        REQUIRE(actual != truth.end());
        const double placed_x = from + (to > from ? 1.0 : -1.0) * at.distance_mm;
        worst_mm = std::max(worst_mm, std::abs(placed_x - actual->head.x_mm));
      }
      // 30 mm/s x (2 ms of timestamp jitter + up to 4 ms of the host's own latency on a loaded machine).
      INFO("worst frame " << worst_mm << " mm off");
      CHECK(worst_mm <= 0.2);
      CHECK(placed.frames.size() >= 55);
    }
  }
}
