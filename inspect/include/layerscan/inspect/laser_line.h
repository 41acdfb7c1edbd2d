// Sub-pixel laser-line extraction: one position per image row, for a (nearly) vertical laser stripe.
//
// The stripe runs along the image rows; each row is a 1-D profile in which the stripe is a bright peak.
// Three estimators are offered, all returning per row a position, a validity flag and quality numbers:
//   seed     - the study's method: Sobel-X gradient; Gaussian fits to the positive lobe (outer edge) and the
//              negated negative lobe (inner edge); the line is the mean of the two edges.
//   centroid - thresholded centre of gravity in a window around the peak (industrial scanners, Horus).
//   gauss    - least-squares Gaussian fit to the intensity profile around the peak.
// A row with no acceptable measurement is invalid; nothing is ever copied in from another row or frame.
#pragma once

#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

namespace layerscan::inspect {

enum class LineMethod { kSeed, kCentroid, kGauss };

// How a colour frame becomes the single-channel intensity the estimators see.
enum class LaserChannel {
  kLuminosity,    // 0.299 R + 0.587 G + 0.114 B, as the study
  kRed,           // red channel only
  kRedMinusOther  // R - (G + B) / 2, clamped at 0: suppresses white/grey light
};

std::string to_string(LineMethod method);
std::string to_string(LaserChannel channel);
// Parse "seed" / "centroid" / "gauss" (and channel names "luminosity" / "red" / "red-minus-other");
// nullopt when the name is unknown.
std::optional<LineMethod> parse_line_method(const std::string& name);
std::optional<LaserChannel> parse_laser_channel(const std::string& name);

struct LineExtractionOptions {
  LineMethod method = LineMethod::kSeed;
  LaserChannel channel = LaserChannel::kLuminosity;
  // seed: a row is rejected when its strongest gradient is below this (Sobel-X units on 8-bit intensity).
  double min_gradient = 30.0;
  // seed: a row is rejected when the outer and inner edges are further apart than this.
  double max_edge_separation_px = 30.0;
  // seed: refine the mean of the two lobe fits with a Gauss-Newton fit of the exact Sobel response of a
  // pixel-integrated Gaussian. Off, the estimate is the study's lobe mean alone: about 3x faster, but biased by
  // the sub-pixel phase for narrow stripes (up to 0.07 px RMS / 0.34 px max at sigma 1; see bench_line_accuracy).
  bool seed_model_refinement = true;
  // All methods: a row is rejected when its peak is less than this above the local background level, or less
  // than min_peak_to_noise times the frame's noise (estimated from neighbouring-pixel differences), so that noise
  // maxima in rows without laser are not taken for a stripe.
  double min_peak_contrast = 20.0;
  double min_peak_to_noise = 6.0;
  // centroid: samples below background + fraction * (peak - background) are ignored.
  double centroid_threshold_fraction = 0.5;
  // Half-width of the window (px) the centroid and gauss estimators work in around the peak.
  int window_half_width_px = 10;
  // Restrict the search to columns [column_min_px, column_max_px) (a region of interest); -1 means the image edge.
  int column_min_px = -1;
  int column_max_px = -1;
  // All methods: a second peak, outside the chosen stripe, at least this fraction of the chosen one's height
  // above background makes the row `ambiguous` (it stays valid; the strongest consistent peak is measured).
  double ambiguity_ratio = 0.5;
  // Intensity at or above which a sample counts as clipped by the sensor (8-bit: 255).
  int saturation_level = 255;

  // Empty when valid, otherwise a message naming the offending field.
  std::string check() const;
};

// The measurement of one image row.
struct RowMeasurement {
  bool valid = false;
  double column_px = 0.0;           // sub-pixel centre (pixel i spans [i-0.5, i+0.5]); meaningful only when valid
  double amplitude = 0.0;           // peak gradient (seed) or peak intensity above background (centroid, gauss)
  double width_px = 0.0;            // stripe width estimate (gauss sigma; centroid support; seed edge separation)
  double edge_separation_px = 0.0;  // seed: inner minus outer edge; others: 0
  bool saturated = false;           // the stripe's core reached the sensor's maximum
  bool ambiguous = false;           // a second peak of comparable strength was seen (reflection, double line)
};

struct LaserLine {
  std::vector<RowMeasurement> rows;  // one per image row, top to bottom
  int image_width_px = 0;
  LineMethod method = LineMethod::kSeed;

  int valid_count() const;
  double valid_fraction() const;
  // Positions as optional values, one per row (null where invalid); convenient for output.
  std::vector<std::optional<double>> columns() const;
};

// Single-channel 8-bit (CV_8UC1) intensity image from a BGR (CV_8UC3) or grey frame, per `channel`.
// If `laser_off` is given (same size and type), it is converted the same way and subtracted (saturating at 0).
cv::Mat laser_intensity(const cv::Mat& frame, LaserChannel channel, const cv::Mat* laser_off = nullptr);

// Extracts the line from a BGR or grey frame. Throws DataError if options are invalid or the image is empty.
LaserLine extract_laser_line(const cv::Mat& frame, const LineExtractionOptions& options,
                             const cv::Mat* laser_off = nullptr);

// Same, on an already computed intensity image (CV_8UC1), e.g. from laser_intensity().
LaserLine extract_laser_line_from_intensity(const cv::Mat& intensity, const LineExtractionOptions& options);

// Draws the trace onto a copy of `frame` (valid rows as dots; saturated rows and ambiguous rows marked in
// other colours), like the study's edge-trace figures.
cv::Mat draw_line_overlay(const cv::Mat& frame, const LaserLine& line);

}  // namespace layerscan::inspect
