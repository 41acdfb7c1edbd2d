// Flat levels in a set of height samples (the plateaus of a stepped object, and the bed): modes of the height
// histogram with enough area. Only measured samples count, so a level that was not seen is absent.
#pragma once

#include <string>
#include <vector>

namespace layerscan::inspect {

struct HeightSample {
  double height_mm;
  double area_mm2;  // bed area this sample stands for
};

struct LevelOptions {
  double bin_mm = 0.02;             // histogram resolution
  double smoothing_mm = 0.06;       // Gaussian smoothing of the histogram
  double half_width_mm = 0.35;      // samples within this of a mode belong to its level
  double min_separation_mm = 1.0;   // modes closer than this merge into the larger one
  double min_area_mm2 = 8.0;        // a level must cover at least this much
  double min_area_fraction = 0.01;  // ... and this share of the measured area

  std::string check() const;
};

struct HeightLevel {
  double height_mm = 0.0;  // median of the level's samples
  double spread_mm = 0.0;  // 1.4826 * median absolute deviation
  int samples = 0;
  double area_mm2 = 0.0;
};

// Levels sorted by height.
std::vector<HeightLevel> find_levels(const std::vector<HeightSample>& samples, const LevelOptions& options = {});

// Median and robust spread (1.4826 * MAD) of values; {NaN, NaN} for none.
struct RobustStats {
  double median = 0.0;
  double spread = 0.0;
  int count = 0;
};
RobustStats robust_stats(std::vector<double> values);

}  // namespace layerscan::inspect
