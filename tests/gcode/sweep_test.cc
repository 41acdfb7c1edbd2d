#include "layerscan/gcode/sweep.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <string>

#include "homed_state.h"
#include "layerscan/common/atomic_file.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/gcode/scan_plan.h"
#include "layerscan/gcode/time_estimate.h"
#include "shared_corpus.h"

using namespace layerscan::gcode;
using layerscan::ScanLayer;
using layerscan::gcode::testing::homed_at;

TEST_CASE("sweep: a pass runs a trapezoid from rest to rest, a triangle when short", "[gcode][sweep]") {
  const PassMotion pass{60.0, 30.0, 500.0};
  // Ramps of 0.9 mm each way in 0.06 s, 58.2 mm at 30 mm/s.
  CHECK(pass.ramp_mm() == Approx(0.9));
  CHECK(pass.peak_speed_mm_s() == Approx(30.0));
  CHECK(pass.duration_s() == Approx(2 * 0.06 + 58.2 / 30.0));
  CHECK(pass.distance_at(0.0) == 0.0);
  CHECK(pass.distance_at(0.06) == Approx(0.9));
  CHECK(pass.distance_at(1.0) == Approx(0.9 + 30.0 * (1.0 - 0.06)));
  CHECK(pass.distance_at(pass.duration_s()) == Approx(60.0));
  CHECK(pass.distance_at(pass.duration_s() + 1.0) == 60.0);
  // Symmetric: what is left at t before the end is what was covered t after the start.
  for (double t : {0.01, 0.05, 0.3, 1.0})
    CHECK(60.0 - pass.distance_at(pass.duration_s() - t) == Approx(pass.distance_at(t)));
  // Constant speed between the ramps.
  CHECK((pass.distance_at(1.1) - pass.distance_at(1.0)) / 0.1 == Approx(30.0));

  const PassMotion short_pass{1.0, 30.0, 500.0};  // needs 1.8 mm to reach 30 mm/s
  CHECK(short_pass.peak_speed_mm_s() == Approx(std::sqrt(500.0)));
  CHECK(short_pass.duration_s() == Approx(2.0 * std::sqrt(1.0 / 500.0)));
  CHECK(short_pass.distance_at(short_pass.duration_s() / 2) == Approx(0.5));
}

TEST_CASE("sweep: the speed gives one profile per frame at the spacing, without blurring it", "[gcode][sweep]") {
  SweepSettings settings;  // 30 fps, 3 ms
  SweepSpeed chosen = choose_sweep_speed(settings, 1.0, 150.0);
  CHECK(chosen.speed_mm_s == Approx(30.0));
  CHECK(chosen.spacing_mm == Approx(1.0));
  CHECK(chosen.blur_mm == Approx(0.09));
  settings.frame_rate_hz = 60.0;  // 60 fps: 0.5 mm at 30 mm/s would be the same speed; the spacing asked is 1 mm
  chosen = choose_sweep_speed(settings, 1.0, 150.0);
  CHECK(chosen.speed_mm_s == Approx(33.333).epsilon(1e-3));  // the blur limit: 0.1 mm in 3 ms
  CHECK(chosen.blur_mm <= 0.1 + 1e-9);
  settings.exposure_ms = 8.0;  // a long exposure slows the pass and makes the profiles denser, never blurrier
  chosen = choose_sweep_speed(settings, 1.0, 150.0);
  CHECK(chosen.blur_mm == Approx(0.1));
  CHECK(chosen.spacing_mm < 1.0);
  CHECK(choose_sweep_speed(SweepSettings{}, 1.0, 20.0).speed_mm_s == 20.0);  // the machine's limit
  SweepSettings wrong;
  wrong.frame_rate_hz = 0;
  CHECK_THAT(wrong.check(), Catch::Contains("frame_rate_hz"));
}

TEST_CASE("sweep: a block is one pass per strip, at constant speed over the region plus margin", "[gcode][sweep]") {
  const MachineProfile profile;
  ScanPlanOptions options;
  options.method = ScanMethod::kSweep;
  ScanRequest request;
  request.layer = ScanLayer::layer(4);
  request.layer_z_mm = 2.0;
  request.top_z_mm = 2.0;
  request.region.add(100, 90);
  request.region.add(120, 150);  // 60 mm across: two passes of 40 mm at most
  const ScanBlock block = plan_scan_block(homed_at(50, 50, 2.0), request, profile, options, false);
  REQUIRE(block.valid);
  CHECK(block.method == ScanMethod::kSweep);
  CHECK(block.steps.empty());
  REQUIRE(block.passes.size() == 2);
  CHECK(block.scan_z_mm == Approx(2.0 + options.sweep.clearance_mm));
  for (const ScanPass& pass : block.passes) {
    INFO("pass " << pass.index);
    // The laser (nozzle + 40 mm) covers 95..125 at constant speed: the ramps lie outside.
    const double low = std::min(pass.from_mm[0], pass.to_mm[0]) + options.laser_offset_mm[0];
    const double high = std::max(pass.from_mm[0], pass.to_mm[0]) + options.laser_offset_mm[0];
    CHECK(pass.laser_low_mm == Approx(95.0));
    CHECK(pass.laser_high_mm == Approx(125.0));
    CHECK(low <= 95.0 - pass.motion().ramp_mm());
    CHECK(high >= 125.0 + pass.motion().ramp_mm());
    CHECK(pass.from_mm[1] == pass.to_mm[1]);  // along X only
    CHECK(pass.speed_mm_s == Approx(30.0));
  }
  CHECK(block.passes[0].from_mm[0] < block.passes[0].to_mm[0]);  // alternating directions
  CHECK(block.passes[1].from_mm[0] > block.passes[1].to_mm[0]);
  CHECK(block.passes[0].from_mm[1] == Approx(105.0));  // strips centred on their halves of 90..150
  CHECK(block.passes[1].from_mm[1] == Approx(135.0));
  // The markers: the host streams between "sweep" and "sweep_end"; nothing to snapshot.
  std::size_t sweeps = 0, ends = 0;
  for (const std::string& line : block.lines) {
    CHECK(line.rfind("@layerscan snapshot", 0) == std::string::npos);
    sweeps += line.rfind("@layerscan sweep ", 0) == 0 ? 1 : 0;
    ends += line.rfind("@layerscan sweep_end ", 0) == 0 ? 1 : 0;
  }
  CHECK(sweeps == 2);
  CHECK(ends == 2);
  CHECK_THAT(block.lines.front(), Catch::Contains("passes=2 method=sweep"));
}

TEST_CASE("sweep: the reference runs its passes there and back, for the timing check", "[gcode][sweep]") {
  const MachineProfile profile;
  ScanPlanOptions options;
  options.method = ScanMethod::kSweep;
  ScanRequest request;
  request.layer = ScanLayer::reference();
  request.region.add(100, 90);
  request.region.add(120, 150);  // two strips
  const ScanBlock block = plan_scan_block(homed_at(50, 50, 0.0), request, profile, options, false);
  REQUIRE(block.valid);
  REQUIRE(block.passes.size() == 4);
  for (std::size_t k = 0; k < 2; ++k) {
    const ScanPass& out = block.passes[k];
    const ScanPass& back = block.passes[3 - k];
    CHECK(back.index == static_cast<int>(3 - k));
    CHECK(back.from_mm == out.to_mm);
    CHECK(back.to_mm == out.from_mm);
  }
  CHECK(block.passes[2].from_mm == block.passes[1].to_mm);  // back from where the last strip ended
  CHECK_THAT(block.lines.front(), Catch::Contains("passes=4 method=sweep"));
  request.layer = ScanLayer::layer(0);  // a layer: once over
  CHECK(plan_scan_block(homed_at(50, 50, 0.2), request, profile, options, false).passes.size() == 2);
}

TEST_CASE("sweep: every shared file injects neutrally and costs a fraction of the stepped scan",
          "[gcode][sweep][corpus]") {
  const auto files = testing::corpus_files();
  if (files.empty()) {
    WARN("shared G-code corpus not found at " << testing::corpus_directory() << ": skipped");
    return;
  }
  const MachineProfile profile;
  InjectionOptions stepped;
  InjectionOptions sweep;
  sweep.plan.method = ScanMethod::kSweep;
  for (const auto& path : files) {
    INFO(path.filename().string());
    const std::string text = layerscan::read_file(path);
    const InjectionResult swept = inject_scans(text, profile, sweep);
    const NeutralityReport report = verify_injection(text, swept.output, profile, sweep.plan);
    for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
    CHECK(report.neutral);
    CHECK(report.snapshot_count == 0);
    CHECK(report.pass_count == swept.pass_count);
    CHECK(report.lowest_clearance_mm >= sweep.plan.min_clearance_mm);
    const double sweep_s = estimate_print_time(swept.output, profile, sweep.plan.snapshot_time_s).scan_s;
    const InjectionResult steps = inject_scans(text, profile, stepped);
    const double stepped_s = estimate_print_time(steps.output, profile, stepped.plan.snapshot_time_s).scan_s;
    CHECK(sweep_s < 0.25 * stepped_s);
  }
}
