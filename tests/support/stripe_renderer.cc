#include "stripe_renderer.h"

#include <algorithm>
#include <cmath>
#include <numbers>
#include <opencv2/imgcodecs.hpp>
#include <random>
#include <stdexcept>

namespace layerscan::testing {

double pixel_integrated_gaussian(double x, double centre, double sigma) {
  // Unit peak: integral of exp(-(t-c)^2 / 2s^2) over [x-0.5, x+0.5] = s sqrt(pi/2) [erf(b) - erf(a)].
  const double scale = 1.0 / (sigma * std::numbers::sqrt2);
  const double a = (x - 0.5 - centre) * scale;
  const double b = (x + 0.5 - centre) * scale;
  return sigma * std::sqrt(std::numbers::pi / 2.0) * (std::erf(b) - std::erf(a));
}

double stripe_centre_px(const StripeSpec& spec, int row) {
  return spec.centre_px + spec.drift_px_per_row * row +
         spec.sine_amplitude_px * std::sin(2.0 * std::numbers::pi * row / spec.sine_period_rows);
}

namespace {

unsigned char to_pixel(double value) { return static_cast<unsigned char>(std::clamp(std::lround(value), 0L, 255L)); }

}  // namespace

RenderedStripe render_stripe(const StripeSpec& spec) {
  if (spec.width_px <= 0 || spec.height_px <= 0 || spec.sigma_px <= 0.0) {
    throw std::invalid_argument("render_stripe: size and sigma must be positive");
  }
  const int row_begin = spec.laser_row_begin < 0 ? 0 : spec.laser_row_begin;
  const int row_end = spec.laser_row_end < 0 ? spec.height_px : spec.laser_row_end;
  const bool colour = spec.colour != StripeColour::Grey;

  RenderedStripe out;
  out.frame = cv::Mat(spec.height_px, spec.width_px, colour ? CV_8UC3 : CV_8UC1);
  out.centres_px.resize(spec.height_px);
  out.saturated.assign(spec.height_px, false);

  std::mt19937_64 generator(spec.noise_seed);
  std::normal_distribution<double> noise(0.0, spec.noise_sigma > 0.0 ? spec.noise_sigma : 1.0);
  auto next_noise = [&] { return spec.noise_sigma > 0.0 ? noise(generator) : 0.0; };

  for (int row = 0; row < spec.height_px; ++row) {
    const bool lit = row >= row_begin && row < row_end;
    const double centre = stripe_centre_px(spec, row);
    if (lit) {
      out.centres_px[row] = centre;
      out.saturated[row] =
          spec.background + spec.amplitude * pixel_integrated_gaussian(std::round(centre), centre, spec.sigma_px) >
          255.0;
    }
    for (int column = 0; column < spec.width_px; ++column) {
      double laser = 0.0;
      if (lit) {
        laser = spec.amplitude * pixel_integrated_gaussian(column, centre, spec.sigma_px);
        if (spec.second_peak_ratio > 0.0) {
          laser += spec.amplitude * spec.second_peak_ratio *
                   pixel_integrated_gaussian(column, centre + spec.second_peak_offset_px, spec.sigma_px);
        }
      }
      double white = 0.0;
      if (spec.white_distractor_column_px >= 0.0) {
        white = spec.white_distractor_amplitude *
                pixel_integrated_gaussian(column, spec.white_distractor_column_px, 2.0 * spec.sigma_px);
      }
      if (!colour) {
        out.frame.at<unsigned char>(row, column) = to_pixel(spec.background + laser + white + next_noise());
        continue;
      }
      cv::Vec3b& pixel = out.frame.at<cv::Vec3b>(row, column);
      const double base = spec.background + white;
      const double laser_in_blue_green = spec.colour == StripeColour::White ? laser : 0.0;
      pixel[0] = to_pixel(base + laser_in_blue_green + next_noise());
      pixel[1] = to_pixel(base + laser_in_blue_green + next_noise());
      pixel[2] = to_pixel(base + laser + next_noise());
    }
  }

  if (spec.jpeg_quality > 0) {
    std::vector<unsigned char> encoded;
    cv::imencode(".jpg", out.frame, encoded, {cv::IMWRITE_JPEG_QUALITY, std::min(spec.jpeg_quality, 100)});
    out.frame = cv::imdecode(encoded, colour ? cv::IMREAD_COLOR : cv::IMREAD_GRAYSCALE);
  }
  return out;
}

}  // namespace layerscan::testing
