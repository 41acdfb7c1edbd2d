#include "layerscan/inspect/bed_registration.h"

#include <algorithm>
#include <cmath>

namespace layerscan::inspect {

std::string to_string(BedRegistration::Source source) {
  switch (source) {
    case BedRegistration::Source::kMeasured:
      return "measured";
    case BedRegistration::Source::kInterpolated:
      return "interpolated";
    case BedRegistration::Source::kDisabled:
      return "disabled";
    case BedRegistration::Source::kUnavailable:
      return "unavailable";
  }
  return "unknown";
}

namespace {

double median_of(std::vector<double> values) {
  const auto middle = values.begin() + static_cast<std::ptrdiff_t>(values.size() / 2);
  std::nth_element(values.begin(), middle, values.end());
  double result = *middle;
  if (values.size() % 2 == 0) {
    result = (result + *std::max_element(values.begin(), middle)) / 2.0;
  }
  return result;
}

struct RowSample {
  int row;
  double displacement_px;
};

// Least-squares line d = a + b * (row - centre) over the samples.
void fit_line(const std::vector<RowSample>& samples, int centre_row, double& offset, double& tilt) {
  double sum_x = 0, sum_y = 0, sum_xx = 0, sum_xy = 0;
  for (const auto& sample : samples) {
    const double x = sample.row - centre_row;
    sum_x += x;
    sum_y += sample.displacement_px;
    sum_xx += x * x;
    sum_xy += x * sample.displacement_px;
  }
  const double n = static_cast<double>(samples.size());
  const double determinant = n * sum_xx - sum_x * sum_x;
  if (std::abs(determinant) < 1e-9) {
    offset = sum_y / n;
    tilt = 0.0;
    return;
  }
  tilt = (n * sum_xy - sum_x * sum_y) / determinant;
  offset = (sum_y - tilt * sum_x) / n;
}

}  // namespace

BedRegistration register_frame_on_bed(const std::vector<std::optional<double>>& displacement_px,
                                      const DriftOptions& options) {
  BedRegistration result;
  if (!options.enabled) return result;
  result.source = BedRegistration::Source::kUnavailable;

  std::vector<RowSample> samples;
  for (std::size_t row = 0; row < displacement_px.size(); ++row) {
    if (displacement_px[row]) samples.push_back({static_cast<int>(row), *displacement_px[row]});
  }
  if (samples.empty()) return result;
  const int centre_row = static_cast<int>(displacement_px.size() / 2);
  const std::size_t min_support =
      std::max<std::size_t>(15, static_cast<std::size_t>(std::ceil(options.min_bed_fraction * samples.size())));
  if (samples.size() < min_support) return result;

  // Lowest window of width 2*band (in sorted displacement) that holds enough rows: the bed.
  std::vector<double> sorted;
  sorted.reserve(samples.size());
  for (const auto& sample : samples) sorted.push_back(sample.displacement_px);
  std::sort(sorted.begin(), sorted.end());
  const double window = 2.0 * options.bed_band_px;
  std::optional<double> start;
  for (std::size_t i = 0, j = 0; i < sorted.size(); ++i) {
    while (j < sorted.size() && sorted[j] <= sorted[i] + window) ++j;
    if (j - i >= min_support) {
      start = sorted[i];
      break;
    }
  }
  if (!start) return result;

  std::vector<double> cluster(sorted.begin(), sorted.end());
  cluster.erase(
      std::remove_if(cluster.begin(), cluster.end(), [&](double d) { return d < *start || d > *start + window; }),
      cluster.end());
  double offset = median_of(cluster);
  double tilt = 0.0;

  // Refine: rows within the band of the current model, re-fit; a few rounds converge.
  std::vector<RowSample> bed;
  for (int round = 0; round < 4; ++round) {
    bed.clear();
    for (const auto& sample : samples) {
      const double model = offset + tilt * (sample.row - centre_row);
      if (std::abs(sample.displacement_px - model) <= options.bed_band_px) bed.push_back(sample);
    }
    if (bed.size() < min_support) return result;
    if (options.fit_tilt) {
      fit_line(bed, centre_row, offset, tilt);
    } else {
      std::vector<double> values;
      values.reserve(bed.size());
      for (const auto& sample : bed) values.push_back(sample.displacement_px);
      offset = median_of(values);
    }
  }
  std::vector<double> deviations;
  deviations.reserve(bed.size());
  for (const auto& sample : bed) {
    deviations.push_back(std::abs(sample.displacement_px - (offset + tilt * (sample.row - centre_row))));
  }
  result.source = BedRegistration::Source::kMeasured;
  result.offset_px = offset;
  result.tilt_px_per_row = tilt;
  result.bed_rows = static_cast<int>(bed.size());
  result.residual_px = 1.4826 * median_of(deviations);
  return result;
}

std::vector<BedRegistration> register_scan_on_bed(
    const std::vector<std::vector<std::optional<double>>>& displacement_px_per_frame, const DriftOptions& options,
    double max_jump_px) {
  std::vector<BedRegistration> frames;
  frames.reserve(displacement_px_per_frame.size());
  for (const auto& displacement : displacement_px_per_frame) {
    frames.push_back(register_frame_on_bed(displacement, options));
  }
  if (!options.enabled) return frames;

  // Reject estimates that jump away from the running median of their measured neighbours.
  const int count = static_cast<int>(frames.size());
  constexpr int kNeighbourhood = 4;
  std::vector<bool> trusted(frames.size(), false);
  for (int i = 0; i < count; ++i) {
    if (frames[static_cast<std::size_t>(i)].source != BedRegistration::Source::kMeasured) continue;
    std::vector<double> neighbours;
    for (int j = std::max(0, i - kNeighbourhood); j <= std::min(count - 1, i + kNeighbourhood); ++j) {
      if (frames[static_cast<std::size_t>(j)].source == BedRegistration::Source::kMeasured) {
        neighbours.push_back(frames[static_cast<std::size_t>(j)].offset_px);
      }
    }
    trusted[static_cast<std::size_t>(i)] =
        std::abs(frames[static_cast<std::size_t>(i)].offset_px - median_of(neighbours)) <= max_jump_px;
  }

  // Fill untrusted frames by linear interpolation between the nearest trusted frames (held at the ends).
  std::vector<int> trusted_indices;
  for (int i = 0; i < count; ++i) {
    if (trusted[static_cast<std::size_t>(i)]) trusted_indices.push_back(i);
  }
  if (trusted_indices.empty()) {
    for (auto& frame : frames) frame = BedRegistration{BedRegistration::Source::kUnavailable};
    return frames;
  }
  for (int i = 0; i < count; ++i) {
    if (trusted[static_cast<std::size_t>(i)]) continue;
    const auto after = std::lower_bound(trusted_indices.begin(), trusted_indices.end(), i);
    BedRegistration filled;
    filled.source = BedRegistration::Source::kInterpolated;
    if (after == trusted_indices.begin()) {
      filled.offset_px = frames[static_cast<std::size_t>(*after)].offset_px;
      filled.tilt_px_per_row = frames[static_cast<std::size_t>(*after)].tilt_px_per_row;
    } else if (after == trusted_indices.end()) {
      filled.offset_px = frames[static_cast<std::size_t>(trusted_indices.back())].offset_px;
      filled.tilt_px_per_row = frames[static_cast<std::size_t>(trusted_indices.back())].tilt_px_per_row;
    } else {
      const int hi = *after;
      const int lo = *(after - 1);
      const double t = static_cast<double>(i - lo) / (hi - lo);
      const auto& a = frames[static_cast<std::size_t>(lo)];
      const auto& b = frames[static_cast<std::size_t>(hi)];
      filled.offset_px = a.offset_px + t * (b.offset_px - a.offset_px);
      filled.tilt_px_per_row = a.tilt_px_per_row + t * (b.tilt_px_per_row - a.tilt_px_per_row);
    }
    frames[static_cast<std::size_t>(i)] = filled;
  }
  return frames;
}

}  // namespace layerscan::inspect
