// Filters along the image rows of a laser line (a profile). Speckle makes the real stripe's centre wander by
// about 0.3 px from row to row; the bare bed of a reference is smooth, and a printed surface is smooth at the
// scale of a few rows. Filters only combine rows that were measured: an unmeasured row stays unmeasured.
#pragma once

#include <optional>
#include <string>
#include <vector>

#include "layerscan/inspect/laser_line.h"

namespace layerscan::inspect {

using Profile = std::vector<std::optional<double>>;  // one value per image row, nullopt where unmeasured

struct LineFilterOptions {
  // Reference (bare bed) line: mean over this many rows centred on each measured row (odd; 1 = off).
  int reference_window_rows = 25;
  // Scan displacement: median over this many rows centred on each measured row (odd; 1 = off). A median keeps
  // the edges of steps sharp.
  int scan_median_rows = 9;

  std::string check() const;
};

Profile to_profile(const LaserLine& line);

// Mean of the measured values within the window around each measured row; rows whose window holds fewer than
// half its size of measured values are left as measured (not smoothed).
Profile smooth_mean(const Profile& profile, int window_rows);

// Median of the measured values within the window around each measured row, with the same rule.
Profile smooth_median(const Profile& profile, int window_rows);

}  // namespace layerscan::inspect
