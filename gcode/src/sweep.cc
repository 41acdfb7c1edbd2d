#include "layerscan/gcode/sweep.h"

#include <algorithm>
#include <cmath>
#include <sstream>

namespace layerscan::gcode {

double PassMotion::peak_speed_mm_s() const {
  if (length_mm <= 0 || speed_mm_s <= 0 || acceleration_mm_s2 <= 0) return 0.0;
  return std::min(speed_mm_s, std::sqrt(acceleration_mm_s2 * length_mm));
}

double PassMotion::ramp_mm() const {
  if (acceleration_mm_s2 <= 0) return 0.0;
  return speed_mm_s * speed_mm_s / (2.0 * acceleration_mm_s2);
}

double PassMotion::duration_s() const {
  const double peak = peak_speed_mm_s();
  if (peak <= 0) return 0.0;
  const double ramps_mm = peak * peak / acceleration_mm_s2;  // up and down
  return 2.0 * peak / acceleration_mm_s2 + (length_mm - ramps_mm) / peak;
}

double PassMotion::distance_at(double t_s) const {
  const double peak = peak_speed_mm_s();
  if (peak <= 0 || t_s <= 0) return 0.0;
  const double total = duration_s();
  if (t_s >= total) return length_mm;
  const double ramp_s = peak / acceleration_mm_s2;
  if (t_s < ramp_s) return 0.5 * acceleration_mm_s2 * t_s * t_s;
  const double left_s = total - t_s;
  if (left_s < ramp_s) return length_mm - 0.5 * acceleration_mm_s2 * left_s * left_s;
  return 0.5 * peak * ramp_s + peak * (t_s - ramp_s);
}

std::string SweepSettings::check() const {
  std::ostringstream problems;
  if (!(frame_rate_hz > 0)) problems << "sweep.frame_rate_hz must be positive; ";
  if (!(exposure_ms >= 0)) problems << "sweep.exposure_ms must not be negative; ";
  if (!(spacing_mm >= 0)) problems << "sweep.spacing_mm must not be negative (0: step_mm); ";
  if (!(max_blur_fraction > 0 && max_blur_fraction <= 1)) problems << "sweep.max_blur_fraction in (0, 1]; ";
  if (!(clearance_mm > 0)) problems << "sweep.clearance_mm must be positive; ";
  if (!(lead_mm >= 0)) problems << "sweep.lead_mm must not be negative; ";
  if (!(max_motion_delay_s > 0)) problems << "sweep.max_motion_delay_s must be positive; ";
  if (!(delay_tolerance_s > 0)) problems << "sweep.delay_tolerance_s must be positive; ";
  return problems.str();
}

SweepSpeed choose_sweep_speed(const SweepSettings& settings, double step_mm, double max_speed_mm_s) {
  const double wanted_spacing = settings.spacing_mm > 0 ? settings.spacing_mm : step_mm;
  double speed = wanted_spacing * settings.frame_rate_hz;  // one profile per frame at the spacing asked for
  // Blur: speed x exposure <= fraction x spacing, and spacing = speed / rate, so the exposure must be at most
  // fraction / rate whatever the speed; beyond that, a slower pass only shrinks the spacing with the blur.
  const double exposure_s = settings.exposure_ms / 1000.0;
  if (exposure_s > 0) speed = std::min(speed, settings.max_blur_fraction * wanted_spacing / exposure_s);
  speed = std::min(speed, max_speed_mm_s);
  SweepSpeed chosen;
  chosen.speed_mm_s = speed;
  chosen.spacing_mm = speed / settings.frame_rate_hz;
  chosen.blur_mm = speed * exposure_s;
  return chosen;
}

}  // namespace layerscan::gcode
