#include "layerscan/inspect/levels.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "layerscan/common/error.h"

namespace layerscan::inspect {

std::string LevelOptions::check() const {
  if (!(bin_mm > 0)) return "levels: bin_mm must be > 0";
  if (!(smoothing_mm >= 0)) return "levels: smoothing_mm must be >= 0";
  if (!(half_width_mm > 0)) return "levels: half_width_mm must be > 0";
  if (!(min_separation_mm > 0)) return "levels: min_separation_mm must be > 0";
  if (!(min_area_mm2 >= 0)) return "levels: min_area_mm2 must be >= 0";
  if (!(min_area_fraction >= 0 && min_area_fraction <= 1)) return "levels: min_area_fraction must be in [0, 1]";
  return {};
}

RobustStats robust_stats(std::vector<double> values) {
  RobustStats stats;
  stats.count = static_cast<int>(values.size());
  if (values.empty()) {
    stats.median = stats.spread = std::numeric_limits<double>::quiet_NaN();
    return stats;
  }
  const auto median = [](std::vector<double>& v) {
    const auto middle = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
    std::nth_element(v.begin(), middle, v.end());
    double result = *middle;
    if (v.size() % 2 == 0) result = (result + *std::max_element(v.begin(), middle)) / 2.0;
    return result;
  };
  stats.median = median(values);
  for (auto& value : values) value = std::abs(value - stats.median);
  stats.spread = 1.4826 * median(values);
  return stats;
}

std::vector<HeightLevel> find_levels(const std::vector<HeightSample>& samples, const LevelOptions& options) {
  if (const auto problem = options.check(); !problem.empty()) throw DataError(problem);
  std::vector<HeightLevel> levels;
  if (samples.empty()) return levels;

  double low = std::numeric_limits<double>::infinity();
  double high = -low;
  double total_area = 0.0;
  for (const auto& sample : samples) {
    low = std::min(low, sample.height_mm);
    high = std::max(high, sample.height_mm);
    total_area += sample.area_mm2;
  }
  const int bins = static_cast<int>(std::ceil((high - low) / options.bin_mm)) + 1;
  std::vector<double> histogram(static_cast<std::size_t>(bins), 0.0);
  for (const auto& sample : samples) {
    histogram[static_cast<std::size_t>(std::floor((sample.height_mm - low) / options.bin_mm))] += sample.area_mm2;
  }

  // Area-weighted histogram smoothed with a Gaussian.
  std::vector<double> smooth(histogram.size(), 0.0);
  const double sigma_bins = std::max(options.smoothing_mm / options.bin_mm, 1e-6);
  const int radius = static_cast<int>(std::ceil(3 * sigma_bins));
  for (int i = 0; i < bins; ++i) {
    for (int k = -radius; k <= radius; ++k) {
      const int j = i + k;
      if (j < 0 || j >= bins) continue;
      smooth[static_cast<std::size_t>(i)] +=
          histogram[static_cast<std::size_t>(j)] * std::exp(-0.5 * (k * k) / (sigma_bins * sigma_bins));
    }
  }

  // Candidate modes, strongest first; each claims its neighbourhood.
  std::vector<int> modes;
  for (int i = 0; i < bins; ++i) {
    const double value = smooth[static_cast<std::size_t>(i)];
    const bool left = i == 0 || value >= smooth[static_cast<std::size_t>(i - 1)];
    const bool right = i == bins - 1 || value > smooth[static_cast<std::size_t>(i + 1)];
    if (left && right && value > 0) modes.push_back(i);
  }
  std::sort(modes.begin(), modes.end(),
            [&](int a, int b) { return smooth[static_cast<std::size_t>(a)] > smooth[static_cast<std::size_t>(b)]; });
  std::vector<double> accepted_centres;
  const double min_area = std::max(options.min_area_mm2, options.min_area_fraction * total_area);
  for (const int mode : modes) {
    const double centre = low + (mode + 0.5) * options.bin_mm;
    const bool too_close = std::any_of(accepted_centres.begin(), accepted_centres.end(), [&](double other) {
      return std::abs(other - centre) < options.min_separation_mm;
    });
    if (too_close) continue;
    std::vector<double> members;
    double area = 0.0;
    for (const auto& sample : samples) {
      if (std::abs(sample.height_mm - centre) <= options.half_width_mm) {
        members.push_back(sample.height_mm);
        area += sample.area_mm2;
      }
    }
    if (area < min_area) continue;
    accepted_centres.push_back(centre);
    // Re-centre on the members' median and collect again, so the level does not depend on the bin grid.
    const double median = robust_stats(members).median;
    members.clear();
    area = 0.0;
    for (const auto& sample : samples) {
      if (std::abs(sample.height_mm - median) <= options.half_width_mm) {
        members.push_back(sample.height_mm);
        area += sample.area_mm2;
      }
    }
    const RobustStats stats = robust_stats(members);
    levels.push_back({stats.median, stats.spread, stats.count, area});
  }
  std::sort(levels.begin(), levels.end(),
            [](const HeightLevel& a, const HeightLevel& b) { return a.height_mm < b.height_mm; });
  return levels;
}

}  // namespace layerscan::inspect
