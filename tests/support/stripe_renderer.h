// Synthetic laser-stripe frames with known sub-pixel centres, the ground truth for the line extractors.
//
// Each row holds one (nearly) vertical stripe: a Gaussian of standard deviation `sigma_px` whose intensity is
// integrated over each pixel's footprint (pixel i covers [i - 0.5, i + 0.5], so column i's centre is i.0).
// The centre drifts across the rows (linear plus sinusoidal) so every sub-pixel phase is exercised. Values
// above 255 clip (saturation), noise is added before rounding and clipping, and the frame can be round-tripped
// through JPEG at a given quality.
#pragma once

#include <cstdint>
#include <opencv2/core.hpp>
#include <optional>
#include <vector>

namespace layerscan::testing {

enum class StripeColour {
  Grey,   // CV_8UC1 frame
  White,  // CV_8UC3, all three channels equal
  Red     // CV_8UC3, the stripe only in the red channel (a red line laser); background in all channels
};

struct StripeSpec {
  int width_px = 640;
  int height_px = 480;
  StripeColour colour = StripeColour::Grey;

  // Centre of row r: centre_px + drift_px_per_row * r + sine_amplitude_px * sin(2 pi r / sine_period_rows).
  double centre_px = 300.17;
  double drift_px_per_row = 0.0123;
  double sine_amplitude_px = 0.0;
  double sine_period_rows = 97.0;

  double sigma_px = 1.5;
  double amplitude = 180.0;  // peak of the continuous Gaussian above background; > 255 - background saturates
  double background = 20.0;
  double noise_sigma = 0.0;  // additive Gaussian noise, grey levels
  std::uint64_t noise_seed = 1;

  // A second, weaker peak (a reflection) at centre + offset with amplitude * ratio; ratio 0 disables it.
  double second_peak_offset_px = 0.0;
  double second_peak_ratio = 0.0;

  // Rows [laser_row_begin, laser_row_end) carry the stripe; the others are background only (-1 = image edge).
  int laser_row_begin = -1;
  int laser_row_end = -1;

  // A white (all channels equal) distractor stripe at this column, e.g. ambient light on a bright part; < 0 = none.
  double white_distractor_column_px = -1.0;
  double white_distractor_amplitude = 120.0;

  int jpeg_quality = 0;  // 1..100: JPEG round-trip at this quality; 0 = none
};

struct RenderedStripe {
  cv::Mat frame;                                  // CV_8UC1 or CV_8UC3 (BGR)
  std::vector<std::optional<double>> centres_px;  // per row; nullopt where the row carries no stripe
  std::vector<bool> saturated;                    // per row: the stripe's core was clipped at 255
};

RenderedStripe render_stripe(const StripeSpec& spec);

// Centre of `spec`'s stripe in `row` (whether or not that row carries the stripe).
double stripe_centre_px(const StripeSpec& spec, int row);

// Mean over a pixel's footprint [x - 0.5, x + 0.5] of a unit-peak Gaussian centred at `centre` (exact, via erf).
double pixel_integrated_gaussian(double x, double centre, double sigma);

}  // namespace layerscan::testing
