#include "layerscan/daemon/sweep_timing.h"

#include <algorithm>
#include <cmath>

#include "layerscan/common/check.h"
#include "layerscan/common/text.h"

namespace layerscan::daemon {
namespace {

// The value a `share` of `values` lie below (0.5: the median).
double quantile(std::vector<double> values, double share) {
  if (values.empty()) return 0.0;
  const auto at = values.begin() + static_cast<std::ptrdiff_t>(share * static_cast<double>(values.size() - 1) + 0.5);
  std::nth_element(values.begin(), at, values.end());
  return *at;
}

double median(std::vector<double> values) { return quantile(std::move(values), 0.5); }

std::string milliseconds(double seconds) { return format_number(seconds * 1000.0, 1) + " ms"; }

}  // namespace

SweepTimer::SweepTimer(gcode::SweepSettings settings, double time_scale)
    : settings_(std::move(settings)), time_scale_(time_scale) {
  LAYERSCAN_CHECK(time_scale_ > 0, "SweepTimer: the time scale must be positive");
}

double SweepTimer::printer_seconds(std::chrono::steady_clock::duration host) const {
  return std::chrono::duration<double>(host).count() * time_scale_;
}

std::optional<double> SweepTimer::calibrated_delay_s() const {
  if (delays_s_.size() < kCalibrationPasses) return std::nullopt;
  return quantile(delays_s_, 0.25);
}

PassPlacement SweepTimer::place(const gcode::PassMotion& motion, const PassTiming& timing,
                                const std::vector<std::chrono::steady_clock::time_point>& exposed_at,
                                double exposure_s) {
  PassPlacement placed;
  placed.duration_s = motion.duration_s();
  placed.blur_mm = motion.peak_speed_mm_s() * exposure_s;
  // The motion ended when the M400 was acknowledged; it took duration_s; it was commanded at sent_at.
  const double commanded_to_settled_s = printer_seconds(timing.settled_at - timing.sent_at);
  placed.delay_s = commanded_to_settled_s - placed.duration_s;
  const double tolerance = settings_.delay_tolerance_s;
  if (placed.delay_s < -tolerance) {
    placed.problem = "the pass ended " + milliseconds(-placed.delay_s) +
                     " sooner than its motion can take: the firmware does not run the planned speed or acceleration";
    return placed;
  }
  if (placed.delay_s > settings_.max_motion_delay_s) {
    placed.problem =
        "the pass took " + milliseconds(placed.delay_s) + " longer than its motion: the head stopped or started late";
    return placed;
  }
  const std::optional<double> calibrated = calibrated_delay_s();
  delays_s_.push_back(placed.delay_s);
  if (calibrated && std::abs(placed.delay_s - *calibrated) > tolerance) {
    placed.problem = "the motion started " + milliseconds(placed.delay_s) + " after the command, the earlier passes " +
                     milliseconds(*calibrated) + ": the timing is not what it was";
    return placed;
  }
  const double start_s = -placed.duration_s;  // the motion's start, relative to settled_at, printer seconds
  for (std::size_t i = 0; i < exposed_at.size(); ++i) {
    const double t = printer_seconds(exposed_at[i] - timing.settled_at) - start_s + exposure_s / 2.0;
    if (t < 0 || t > placed.duration_s) continue;  // the head stood still: nothing a stepped scan lacks
    placed.frames.push_back({i, t, motion.distance_at(t)});
  }
  const double expected = placed.duration_s * settings_.frame_rate_hz;
  if (placed.frames.size() < 2 || static_cast<double>(placed.frames.size()) < 0.5 * expected) {
    placed.problem = std::to_string(placed.frames.size()) + " frames during the pass, " +
                     std::to_string(static_cast<long>(std::lround(expected))) + " expected at " +
                     format_trimmed(settings_.frame_rate_hz, 1) + " fps: the camera dropped or delayed its frames";
    placed.frames.clear();
    return placed;
  }
  std::vector<double> spacings;
  for (std::size_t i = 1; i < placed.frames.size(); ++i) {
    spacings.push_back(placed.frames[i].distance_mm - placed.frames[i - 1].distance_mm);
  }
  placed.median_spacing_mm = median(spacings);
  placed.ok = true;
  return placed;
}

}  // namespace layerscan::daemon
