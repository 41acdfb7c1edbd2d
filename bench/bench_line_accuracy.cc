// Sub-pixel accuracy of the laser-line estimators on synthetic stripes of known centre.
//
//   bench_line_accuracy [--json] [--frames N] [--method seed|centroid|gauss] [--with-lobe-mean]
//
// --with-lobe-mean adds "seed-lobes": seed without its model refinement (the study's mean of the two lobe fits).
// For every method x sigma x noise x saturation x JPEG case, renders N 640x480 frames (different noise seeds; the
// centre drifts 0.0123 px per row, so every sub-pixel phase is sampled) and prints the RMS and maximum error of
// the valid rows against the true centres, and the fraction of rows that are valid.
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <iomanip>
#include <iostream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "layerscan/inspect/laser_line.h"
#include "stripe_renderer.h"

namespace {

using layerscan::inspect::LineMethod;

struct Case {
  LineMethod method;
  bool refine;  // seed: model refinement on (the default)
  double sigma_px;
  double noise;
  bool saturated;
  int jpeg_quality;
};

struct Outcome {
  double rms_px = 0.0;
  double max_px = 0.0;
  double bias_px = 0.0;
  double valid_fraction = 0.0;
};

Outcome run(const Case& c, int frames) {
  double sum_sq = 0.0;
  double sum = 0.0;
  double max_error = 0.0;
  long valid = 0;
  long rows = 0;
  for (int frame = 0; frame < frames; ++frame) {
    layerscan::testing::StripeSpec spec;
    spec.sigma_px = c.sigma_px;
    spec.noise_sigma = c.noise;
    spec.noise_seed = 1000 + frame;
    spec.amplitude = c.saturated ? 420.0 : 150.0;
    spec.jpeg_quality = c.jpeg_quality;
    spec.centre_px = 300.17 + 0.31 * frame;
    const auto rendered = layerscan::testing::render_stripe(spec);
    layerscan::inspect::LineExtractionOptions options;
    options.method = c.method;
    options.seed_model_refinement = c.refine;
    const auto line = layerscan::inspect::extract_laser_line(rendered.frame, options);
    for (std::size_t y = 0; y < line.rows.size(); ++y) {
      ++rows;
      if (!line.rows[y].valid || !rendered.centres_px[y]) continue;
      ++valid;
      const double error = line.rows[y].column_px - *rendered.centres_px[y];
      sum += error;
      sum_sq += error * error;
      max_error = std::max(max_error, std::abs(error));
    }
  }
  Outcome out;
  out.valid_fraction = rows ? static_cast<double>(valid) / rows : 0.0;
  out.rms_px = valid ? std::sqrt(sum_sq / valid) : NAN;
  out.bias_px = valid ? sum / valid : NAN;
  out.max_px = max_error;
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  bool json = false;
  bool with_plain_seed = false;
  int frames = 3;
  std::vector<LineMethod> methods = {LineMethod::kSeed, LineMethod::kCentroid, LineMethod::kGauss};
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--json") == 0) {
      json = true;
    } else if (std::strcmp(argv[i], "--with-lobe-mean") == 0) {
      with_plain_seed = true;
    } else if (std::strcmp(argv[i], "--frames") == 0 && i + 1 < argc) {
      frames = std::max(1, std::atoi(argv[++i]));
    } else if (std::strcmp(argv[i], "--method") == 0 && i + 1 < argc) {
      const auto method = layerscan::inspect::parse_line_method(argv[++i]);
      if (!method) {
        std::cerr << "unknown method " << argv[i] << "\n";
        return 1;
      }
      methods = {*method};
    } else {
      std::cerr
          << "usage: bench_line_accuracy [--json] [--frames N] [--method seed|centroid|gauss] [--with-lobe-mean]\n";
      return 1;
    }
  }

  nlohmann::json results = nlohmann::json::array();
  if (!json) {
    std::cout << "method       sigma  noise  saturated  jpeg  rms_px   max_px   bias_px  valid\n";
  }
  struct Variant {
    LineMethod method;
    bool refine;
  };
  std::vector<Variant> variants;
  for (LineMethod method : methods) {
    variants.push_back({method, true});
    if (method == LineMethod::kSeed && with_plain_seed) variants.push_back({method, false});
  }
  for (const Variant& variant : variants) {
    const LineMethod method = variant.method;
    const std::string name = layerscan::inspect::to_string(method) + (variant.refine ? "" : "-lobes");
    for (double sigma : {1.0, 1.5, 2.0, 3.0}) {
      for (double noise : {0.0, 1.0, 2.0, 5.0}) {
        for (bool saturated : {false, true}) {
          for (int jpeg : {0, 90}) {
            const Case c{method, variant.refine, sigma, noise, saturated, jpeg};
            const Outcome o = run(c, frames);
            if (json) {
              results.push_back({{"method", name},
                                 {"sigma_px", sigma},
                                 {"noise", noise},
                                 {"saturated", saturated},
                                 {"jpeg_quality", jpeg},
                                 {"rms_px", o.rms_px},
                                 {"max_px", o.max_px},
                                 {"bias_px", o.bias_px},
                                 {"valid_fraction", o.valid_fraction}});
            } else {
              std::cout << std::left << std::setw(12) << name << std::right << std::fixed << std::setprecision(1)
                        << std::setw(6) << sigma << std::setw(7) << noise << std::setw(11) << (saturated ? "yes" : "no")
                        << std::setw(6) << (jpeg ? std::to_string(jpeg) : "-") << std::setprecision(4) << std::setw(9)
                        << o.rms_px << std::setw(9) << o.max_px << std::setw(10) << o.bias_px << std::setprecision(3)
                        << std::setw(7) << o.valid_fraction << "\n";
            }
          }
        }
      }
    }
  }
  if (json) std::cout << results.dump(2) << "\n";
  return 0;
}
