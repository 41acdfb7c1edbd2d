#include "layerscan/inspect/line_filter.h"

#include <algorithm>

namespace layerscan::inspect {

std::string LineFilterOptions::check() const {
  if (reference_window_rows < 1 || reference_window_rows % 2 == 0 || reference_window_rows > 201) {
    return "filter.reference_window_rows must be an odd number from 1 to 201";
  }
  if (scan_median_rows < 1 || scan_median_rows % 2 == 0 || scan_median_rows > 101) {
    return "filter.scan_median_rows must be an odd number from 1 to 101";
  }
  return {};
}

Profile to_profile(const LaserLine& line) {
  Profile profile(line.rows.size());
  for (std::size_t row = 0; row < line.rows.size(); ++row) {
    if (line.rows[row].valid) profile[row] = line.rows[row].column_px;
  }
  return profile;
}

namespace {

template <typename Combine>
Profile filter_window(const Profile& profile, int window_rows, Combine combine) {
  if (window_rows <= 1) return profile;
  const int half = window_rows / 2;
  const int rows = static_cast<int>(profile.size());
  Profile filtered(profile.size());
  std::vector<double> window;
  window.reserve(static_cast<std::size_t>(window_rows));
  for (int row = 0; row < rows; ++row) {
    if (!profile[static_cast<std::size_t>(row)]) continue;
    window.clear();
    for (int k = std::max(0, row - half); k <= std::min(rows - 1, row + half); ++k) {
      if (profile[static_cast<std::size_t>(k)]) window.push_back(*profile[static_cast<std::size_t>(k)]);
    }
    filtered[static_cast<std::size_t>(row)] =
        static_cast<int>(window.size()) * 2 > window_rows ? combine(window) : *profile[static_cast<std::size_t>(row)];
  }
  return filtered;
}

}  // namespace

Profile smooth_mean(const Profile& profile, int window_rows) {
  return filter_window(profile, window_rows, [](std::vector<double>& values) {
    double sum = 0.0;
    for (const double value : values) sum += value;
    return sum / static_cast<double>(values.size());
  });
}

Profile smooth_median(const Profile& profile, int window_rows) {
  return filter_window(profile, window_rows, [](std::vector<double>& values) {
    const auto middle = values.begin() + static_cast<std::ptrdiff_t>(values.size() / 2);
    std::nth_element(values.begin(), middle, values.end());
    double result = *middle;
    if (values.size() % 2 == 0) result = (result + *std::max_element(values.begin(), middle)) / 2.0;
    return result;
  });
}

}  // namespace layerscan::inspect
