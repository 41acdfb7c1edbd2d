#include "layerscan/inspect/laser_line.h"

#include <Eigen/Dense>
#include <algorithm>
#include <array>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <utility>
#include <vector>

#include "layerscan/common/error.h"

namespace layerscan::inspect {

std::string to_string(LineMethod method) {
  switch (method) {
    case LineMethod::kSeed:
      return "seed";
    case LineMethod::kCentroid:
      return "centroid";
    case LineMethod::kGauss:
      return "gauss";
  }
  return "unknown";
}

std::string to_string(LaserChannel channel) {
  switch (channel) {
    case LaserChannel::kLuminosity:
      return "luminosity";
    case LaserChannel::kRed:
      return "red";
    case LaserChannel::kRedMinusOther:
      return "red-minus-other";
  }
  return "unknown";
}

std::optional<LineMethod> parse_line_method(const std::string& name) {
  for (LineMethod method : {LineMethod::kSeed, LineMethod::kCentroid, LineMethod::kGauss}) {
    if (name == to_string(method)) return method;
  }
  return std::nullopt;
}

std::optional<LaserChannel> parse_laser_channel(const std::string& name) {
  for (LaserChannel channel : {LaserChannel::kLuminosity, LaserChannel::kRed, LaserChannel::kRedMinusOther}) {
    if (name == to_string(channel)) return channel;
  }
  return std::nullopt;
}

std::string LineExtractionOptions::check() const {
  std::ostringstream error;
  if (!std::isfinite(min_gradient) || min_gradient < 0.0) {
    error << "min_gradient must be a finite number >= 0 (got " << min_gradient << ")";
  } else if (!std::isfinite(max_edge_separation_px) || max_edge_separation_px <= 0.0 ||
             max_edge_separation_px > 200.0) {
    error << "max_edge_separation_px must be in (0, 200] (got " << max_edge_separation_px << ")";
  } else if (!std::isfinite(min_peak_contrast) || min_peak_contrast < 0.0) {
    error << "min_peak_contrast must be a finite number >= 0 (got " << min_peak_contrast << ")";
  } else if (!std::isfinite(min_peak_to_noise) || min_peak_to_noise < 0.0) {
    error << "min_peak_to_noise must be a finite number >= 0 (got " << min_peak_to_noise << ")";
  } else if (!(centroid_threshold_fraction >= 0.0 && centroid_threshold_fraction < 1.0)) {
    error << "centroid_threshold_fraction must be in [0, 1) (got " << centroid_threshold_fraction << ")";
  } else if (window_half_width_px < 2 || window_half_width_px > 100) {
    error << "window_half_width_px must be in [2, 100] (got " << window_half_width_px << ")";
  } else if (column_min_px < -1 || column_max_px < -1) {
    error << "column_min_px/column_max_px must be >= 0, or -1 for the image edge (got " << column_min_px << ", "
          << column_max_px << ")";
  } else if (column_min_px >= 0 && column_max_px >= 0 && column_max_px <= column_min_px) {
    error << "column_max_px (" << column_max_px << ") must be greater than column_min_px (" << column_min_px << ")";
  } else if (!(ambiguity_ratio > 0.0 && ambiguity_ratio <= 1.0)) {
    error << "ambiguity_ratio must be in (0, 1] (got " << ambiguity_ratio << ")";
  } else if (saturation_level < 1 || saturation_level > 255) {
    error << "saturation_level must be in [1, 255] (got " << saturation_level << ")";
  }
  return error.str();
}

int LaserLine::valid_count() const {
  return static_cast<int>(std::count_if(rows.begin(), rows.end(), [](const RowMeasurement& r) { return r.valid; }));
}

double LaserLine::valid_fraction() const {
  return rows.empty() ? 0.0 : static_cast<double>(valid_count()) / static_cast<double>(rows.size());
}

std::vector<std::optional<double>> LaserLine::columns() const {
  std::vector<std::optional<double>> out;
  out.reserve(rows.size());
  for (const RowMeasurement& row : rows) {
    out.push_back(row.valid ? std::optional<double>(row.column_px) : std::nullopt);
  }
  return out;
}

namespace {

std::string describe_type(const cv::Mat& image) {
  return "depth " + std::to_string(image.depth()) + " with " + std::to_string(image.channels()) + " channel(s)";
}

void check_frame(const cv::Mat& frame, const char* what) {
  if (frame.empty()) throw DataError(std::string(what) + ": the image is empty");
  if (frame.type() != CV_8UC1 && frame.type() != CV_8UC3) {
    throw DataError(std::string(what) + ": expected an 8-bit grey or BGR image, got " + describe_type(frame));
  }
}

// R - (G + B) / 2, clamped at 0.
cv::Mat red_minus_other(const cv::Mat& bgr) {
  cv::Mat out(bgr.rows, bgr.cols, CV_8UC1);
  for (int y = 0; y < bgr.rows; ++y) {
    const unsigned char* in = bgr.ptr<unsigned char>(y);
    unsigned char* o = out.ptr<unsigned char>(y);
    for (int x = 0; x < bgr.cols; ++x) {
      const int value = in[3 * x + 2] - ((in[3 * x] + in[3 * x + 1]) >> 1);
      o[x] = static_cast<unsigned char>(value > 0 ? value : 0);
    }
  }
  return out;
}

// Intensity without copying when the frame is grey already (the result may share the frame's data).
cv::Mat intensity_view(const cv::Mat& frame, LaserChannel channel) {
  if (frame.type() == CV_8UC1) return frame;
  cv::Mat out;
  switch (channel) {
    case LaserChannel::kLuminosity:
      cv::cvtColor(frame, out, cv::COLOR_BGR2GRAY);  // 0.299 R + 0.587 G + 0.114 B
      break;
    case LaserChannel::kRed:
      cv::extractChannel(frame, out, 2);
      break;
    case LaserChannel::kRedMinusOther:
      out = red_minus_other(frame);
      break;
  }
  return out;
}

cv::Mat intensity_with_background(const cv::Mat& frame, LaserChannel channel, const cv::Mat* laser_off) {
  check_frame(frame, "laser line");
  cv::Mat intensity = intensity_view(frame, channel);
  if (laser_off != nullptr) {
    check_frame(*laser_off, "laser-off frame");
    if (laser_off->size() != frame.size() || laser_off->type() != frame.type()) {
      throw DataError("laser-off frame: size/type " + std::to_string(laser_off->cols) + "x" +
                      std::to_string(laser_off->rows) + " " + describe_type(*laser_off) +
                      " does not match the laser-on frame " + std::to_string(frame.cols) + "x" +
                      std::to_string(frame.rows) + " " + describe_type(frame));
    }
    cv::Mat off = intensity_view(*laser_off, channel);
    cv::Mat difference;
    cv::subtract(intensity, off, difference);  // saturates at 0
    return difference;
  }
  return intensity;
}

// The brightest part of a row: the samples within `tolerance` of the maximum, around the first maximum.
struct PeakCandidate {
  int left = 0;   // first column of the top region
  int right = 0;  // last column of the top region
  int value = 0;  // maximum intensity
  bool found = false;
};

int row_maximum(const unsigned char* row, int begin, int end) {
  unsigned char best = 0;
  for (int x = begin; x < end; ++x) best = std::max(best, row[x]);  // vectorises
  return best;
}

PeakCandidate peak_around_maximum(const unsigned char* row, int begin, int end, int max_value, int max_extent) {
  PeakCandidate peak;
  if (begin >= end) return peak;
  const auto* first = std::find(row + begin, row + end, static_cast<unsigned char>(max_value));
  const int at = static_cast<int>(first - row);
  if (at >= end) return peak;
  // A small tolerance keeps noisy or clipped plateaus together without walking down the flanks.
  const int tolerance = std::max(1, max_value / 32);
  int left = at;
  int right = at;
  while (left > begin && row[left - 1] + tolerance >= max_value && at - left < max_extent) --left;
  while (right + 1 < end && row[right + 1] + tolerance >= max_value && right - at < max_extent) ++right;
  peak.left = left;
  peak.right = right;
  peak.value = max_value;
  peak.found = true;
  return peak;
}

// Local background next to a peak: the darker of the means of the four samples at each end of [lo, hi].
double local_background(const unsigned char* row, int lo, int hi) {
  const int n = std::min(4, std::max(1, (hi - lo + 1) / 4));
  double left = 0.0;
  double right = 0.0;
  for (int i = 0; i < n; ++i) {
    left += row[lo + i];
    right += row[hi - i];
  }
  return std::min(left, right) / n;
}

// Standard normal CDF Phi and density phi by cubic Hermite interpolation in a table (step 1/16 on [-8, 8]; the
// derivatives are known exactly, so the error is below 1e-7), several times cheaper than exp + erf per sample.
class NormalTable {
 public:
  static const NormalTable& instance() {
    static const NormalTable table;  // immutable after construction (thread-safe static initialisation)
    return table;
  }

  // Sets cdf = Phi(z), pdf = phi(z).
  void evaluate(double z, double& cdf, double& pdf) const {
    if (!(z > -kRange)) {
      cdf = 0.0;
      pdf = 0.0;
      return;
    }
    if (!(z < kRange)) {
      cdf = 1.0;
      pdf = 0.0;
      return;
    }
    const double position = (z + kRange) * kPerUnit;
    const int i = static_cast<int>(position);
    const double t = position - i;
    const double t2 = t * t;
    const double t3 = t2 * t;
    const double h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
    const double h10 = t3 - 2.0 * t2 + t;
    const double h01 = -2.0 * t3 + 3.0 * t2;
    const double h11 = t3 - t2;
    constexpr double h = 1.0 / kPerUnit;
    const Node& a = nodes_[i];
    const Node& b = nodes_[i + 1];
    cdf = h00 * a.cdf + h * h10 * a.pdf + h01 * b.cdf + h * h11 * b.pdf;
    pdf = h00 * a.pdf + h * h10 * a.slope + h01 * b.pdf + h * h11 * b.slope;
  }

 private:
  static constexpr double kRange = 8.0;
  static constexpr int kPerUnit = 16;
  static constexpr int kSize = static_cast<int>(2 * kRange) * kPerUnit + 2;

  NormalTable() {
    for (int i = 0; i < kSize; ++i) {
      const double z = -kRange + static_cast<double>(i) / kPerUnit;
      nodes_[i].cdf = 0.5 * std::erfc(-z * 0.70710678118654752);
      nodes_[i].pdf = 0.39894228040143268 * std::exp(-0.5 * z * z);
      nodes_[i].slope = -z * nodes_[i].pdf;
    }
  }

  // Interleaved, so that one evaluation reads two adjacent nodes rather than six scattered values.
  struct Node {
    double cdf = 0.0;
    double pdf = 0.0;
    double slope = 0.0;  // d phi / dz
  };
  std::array<Node, kSize> nodes_{};
};

// Solves the symmetric 3x3 system m x = b (m row-major); false when singular.
bool solve_symmetric_3x3(const double m[6], const double b[3], double x[3]) {
  // m = [m0 m1 m2; m1 m3 m4; m2 m4 m5]
  const double c00 = m[3] * m[5] - m[4] * m[4];
  const double c01 = m[2] * m[4] - m[1] * m[5];
  const double c02 = m[1] * m[4] - m[2] * m[3];
  const double det = m[0] * c00 + m[1] * c01 + m[2] * c02;
  if (!(std::abs(det) > 1e-300) || !std::isfinite(det)) return false;
  const double c11 = m[0] * m[5] - m[2] * m[2];
  const double c12 = m[1] * m[2] - m[0] * m[4];
  const double c22 = m[0] * m[3] - m[1] * m[1];
  const double inv = 1.0 / det;
  x[0] = (c00 * b[0] + c01 * b[1] + c02 * b[2]) * inv;
  x[1] = (c01 * b[0] + c11 * b[1] + c12 * b[2]) * inv;
  x[2] = (c02 * b[0] + c12 * b[1] + c22 * b[2]) * inv;
  return std::isfinite(x[0]) && std::isfinite(x[1]) && std::isfinite(x[2]);
}

// One gradient lobe (an edge of the stripe): Gaussian fit in closed form, i.e. the weighted least-squares parabola
// through ln(v) over the five samples around the extreme, weights v^2 (Caruana); v = sign * g.
struct LobeFit {
  double centre = 0.0;
  double width = 0.0;
  bool fitted = false;
};

LobeFit fit_lobe(const float* g, int first, int last, int peak, float sign) {
  LobeFit fit;
  fit.centre = peak;
  fit.width = 1.0;
  const double peak_value = sign * g[peak];
  double s[5] = {0, 0, 0, 0, 0};  // sums of w u^k, k = 0..4
  double r[3] = {0, 0, 0};        // sums of w u^k ln v, k = 0..2
  int used = 0;
  for (int u = -2; u <= 2; ++u) {
    const int t = peak + u;
    if (t < first || t > last) continue;
    const double v = sign * g[t];
    if (v <= 0.05 * peak_value) continue;
    const double w = v * v;
    const double lv = std::log(static_cast<float>(v));  // logf: ample precision here, and cheaper
    double uk = 1.0;
    for (int k = 0; k < 5; ++k) {
      s[k] += w * uk;
      if (k < 3) r[k] += w * uk * lv;
      uk *= u;
    }
    ++used;
  }
  if (used < 3) return fit;
  const double normal[6] = {s[0], s[1], s[2], s[2], s[3], s[4]};
  double coefficients[3];
  if (!solve_symmetric_3x3(normal, r, coefficients)) return fit;
  const double b = coefficients[1];
  const double c = coefficients[2];
  if (!(c < 0.0)) return fit;
  const double delta = -b / (2.0 * c);
  if (std::abs(delta) > 1.5) return fit;
  fit.centre = peak + delta;
  fit.width = std::sqrt(-1.0 / (2.0 * c));
  fit.fitted = true;
  return fit;
}

// The lobe mean's error on an unclipped, noise-free, pixel-integrated Gaussian stripe, as a function of sigma and
// of the sub-pixel phase of the lobe mean itself (what a row measures). Built once by running the same lobe fits
// on synthetic profiles; subtracting it starts Gauss-Newton within a few thousandths of a pixel on such stripes.
class LobeBiasTable {
 public:
  static const LobeBiasTable& instance() {
    static const LobeBiasTable table;  // immutable after construction (thread-safe static initialisation)
    return table;
  }

  // Lobe mean minus true centre for a stripe of this sigma whose lobe mean is `lobe_mean`; 0 outside the table.
  double bias(double sigma, double lobe_mean) const {
    const double sigma_position = (sigma - kSigmaMin) / kSigmaStep;
    if (!(sigma_position >= 0.0 && sigma_position <= kSigmas - 1)) return 0.0;
    const int s = std::min(static_cast<int>(sigma_position), kSigmas - 2);
    const double ts = sigma_position - s;
    const double phase_position = (lobe_mean - std::floor(lobe_mean)) * kPhases;
    const int p = std::min(static_cast<int>(phase_position), kPhases - 1);
    const double tp = phase_position - p;
    const int next = (p + 1) % kPhases;  // the phase wraps around
    auto at = [this](int si, int pi) { return bias_[si * kPhases + pi]; };
    const double lower = (1.0 - tp) * at(s, p) + tp * at(s, next);
    const double upper = (1.0 - tp) * at(s + 1, p) + tp * at(s + 1, next);
    return (1.0 - ts) * lower + ts * upper;
  }

 private:
  static constexpr int kSigmas = 48;
  static constexpr int kPhases = 64;
  static constexpr double kSigmaMin = 0.6;
  static constexpr double kSigmaStep = 0.08;  // up to 4.36 px
  static constexpr int kTruePhases = 128;     // true centres per sigma, resampled onto the measured phases
  static constexpr int kWidth = 40;           // room for the lobes of the widest tabulated stripe

  LobeBiasTable() {
    std::array<double, kWidth + 1> boundary_cdf{};  // Phi at the pixel edges x - 0.5
    std::array<float, kWidth> gradient{};
    std::vector<std::pair<double, double>> by_phase(kTruePhases);  // (measured phase, bias)
    for (int si = 0; si < kSigmas; ++si) {
      const double sigma = kSigmaMin + si * kSigmaStep;
      for (int j = 0; j < kTruePhases; ++j) {
        const double centre = kWidth / 2 + static_cast<double>(j) / kTruePhases;
        for (int x = 0; x <= kWidth; ++x) {
          boundary_cdf[x] = 0.5 * std::erfc(-(x - 0.5 - centre) / sigma * 0.70710678118654752);
        }
        // Intensity (pixel integral) I(x) = boundary_cdf[x + 1] - boundary_cdf[x]; gradient I(x + 1) - I(x - 1).
        for (int x = 1; x + 1 < kWidth; ++x) {
          gradient[x] =
              static_cast<float>(boundary_cdf[x + 2] - boundary_cdf[x + 1] - boundary_cdf[x] + boundary_cdf[x - 1]);
        }
        // The lobes as seed() picks them: the strongest rise left of the middle, the strongest fall right of it.
        const int mid = static_cast<int>(std::lround(centre));
        int outer = 1;
        for (int x = 1; x <= mid; ++x) {
          if (gradient[x] > gradient[outer]) outer = x;
        }
        int inner = mid;
        for (int x = mid; x + 1 < kWidth; ++x) {
          if (gradient[x] < gradient[inner]) inner = x;
        }
        const double lobe_mean = 0.5 * (fit_lobe(gradient.data(), 1, kWidth - 2, outer, 1.0f).centre +
                                        fit_lobe(gradient.data(), 1, kWidth - 2, inner, -1.0f).centre);
        by_phase[j] = {lobe_mean - std::floor(lobe_mean), lobe_mean - centre};
      }
      // Linear interpolation in measured phase, wrapping around (sorted, then padded at both ends).
      std::sort(by_phase.begin(), by_phase.end());
      std::vector<std::pair<double, double>> padded;
      padded.reserve(kTruePhases + 2);
      padded.emplace_back(by_phase.back().first - 1.0, by_phase.back().second);
      padded.insert(padded.end(), by_phase.begin(), by_phase.end());
      padded.emplace_back(by_phase.front().first + 1.0, by_phase.front().second);
      for (int p = 0; p < kPhases; ++p) {
        const double phase = static_cast<double>(p) / kPhases;
        const auto above = std::lower_bound(padded.begin() + 1, padded.end(), phase,
                                            [](const auto& sample, double value) { return sample.first < value; });
        const auto below = above - 1;
        const double span = above->first - below->first;
        const double t = span > 0.0 ? (phase - below->first) / span : 0.0;
        bias_[si * kPhases + p] = (1.0 - t) * below->second + t * above->second;
      }
    }
  }

  std::array<double, kSigmas * kPhases> bias_{};
};

// The Sobel-X response of a Gaussian stripe, modelled exactly: intensity = Gaussian (centre c, sigma s)
// integrated over each pixel, then the [-1 0 1] difference (the [1 2 1] vertical part only scales it):
//   G(x) = A [F(x + 1.5) - F(x + 0.5) - F(x - 0.5) + F(x - 1.5)],  F(t) = Phi((t - c) / s).
// Fitted by Gauss-Newton over the unclipped samples of both lobes at once; the background cancels in G.
// fit_gradient_model() takes at most max_iterations steps from (centre, sigma) and reports convergence once the
// centre's step is below converged_step_px.
struct GradientModelFit {
  double centre = 0.0;
  double sigma = 0.0;
  double amplitude = 0.0;
  bool converged = false;
};

GradientModelFit fit_gradient_model(const float* g, const unsigned char* usable, int lo, int hi, double centre,
                                    double sigma, int max_iterations, double converged_step_px) {
  constexpr int kMaxSamples = 96;
  constexpr int kMaxIterations = 8;
  GradientModelFit fit;
  fit.centre = centre;
  fit.sigma = sigma;
  const int n = hi - lo + 1;
  if (n < 5 || n > kMaxSamples) return fit;
  const NormalTable& normal_table = NormalTable::instance();
  // The unclipped samples, gathered once, so that the loops below run without branches.
  std::array<int, kMaxSamples> sample_at;  // offset from lo
  std::array<double, kMaxSamples> sample_value;
  int samples = 0;
  for (int i = 0; i < n; ++i) {
    if (!usable[lo + i]) continue;
    sample_at[samples] = i;
    sample_value[samples] = g[lo + i];
    ++samples;
  }
  // Per half-integer grid point t_j = lo - 1.5 + j: F = Phi(z), and dF/dc, dF/ds (z = (t - c) / s).
  std::array<double, kMaxSamples + 3> cdf;
  std::array<double, kMaxSamples + 3> d_centre;
  std::array<double, kMaxSamples + 3> d_sigma;
  auto evaluate_grid = [&](double c, double s) {
    const double inv_s = 1.0 / s;
    const double z0 = (lo - 1.5 - c) * inv_s;
    for (int j = 0; j < n + 3; ++j) {
      const double z = z0 + j * inv_s;
      double pdf = 0.0;
      normal_table.evaluate(z, cdf[j], pdf);
      d_centre[j] = -pdf * inv_s;
      d_sigma[j] = d_centre[j] * z;
    }
  };
  auto difference = [](const std::array<double, kMaxSamples + 3>& f, int i) {
    return f[i + 3] - f[i + 2] - f[i + 1] + f[i];
  };

  double c = centre;
  double s = sigma;
  evaluate_grid(c, s);
  double numerator = 0.0;
  double denominator = 0.0;
  for (int q = 0; q < samples; ++q) {
    const double d = difference(cdf, sample_at[q]);
    numerator += sample_value[q] * d;
    denominator += d * d;
  }
  if (!(denominator > 0.0) || !(numerator > 0.0)) return fit;
  // Amplitude as k s^2, k being about the lobes' height: the area-like A and s are strongly coupled (the lobe
  // height goes as A / s^2), k and s much less, so Gauss-Newton does not zig-zag between them.
  double k = numerator / denominator / (s * s);  // linear least squares for the amplitude at the start
  double previous_sigma_step = 0.0;
  const int iterations = std::clamp(max_iterations, 1, kMaxIterations);
  for (int iteration = 0; iteration < iterations; ++iteration) {
    double m[6] = {0, 0, 0, 0, 0, 0};
    double b[3] = {0, 0, 0};
    const double a = k * s * s;
    for (int q = 0; q < samples; ++q) {
      const int i = sample_at[q];
      const double d = difference(cdf, i);
      const double jk = s * s * d;
      const double jc = a * difference(d_centre, i);
      const double js = 2.0 * k * s * d + a * difference(d_sigma, i);
      const double r = sample_value[q] - a * d;
      m[0] += jk * jk;
      m[1] += jk * jc;
      m[2] += jk * js;
      m[3] += jc * jc;
      m[4] += jc * js;
      m[5] += js * js;
      b[0] += jk * r;
      b[1] += jc * r;
      b[2] += js * r;
    }
    double step[3];
    if (!solve_symmetric_3x3(m, b, step)) return fit;
    // Real stripes are not quite Gaussian; with such residuals Gauss-Newton overshoots in s (the steps alternate
    // in sign, shrinking by ~0.4). Shortening the step once that shows up makes it converge in a step or two.
    const double scale = step[2] * previous_sigma_step < 0.0 ? 0.7 : 1.0;
    previous_sigma_step = step[2];
    k += scale * step[0];
    c += std::clamp(scale * step[1], -0.5, 0.5);
    s = std::clamp(s + scale * step[2], 0.5 * s, 1.5 * s);
    if (std::abs(step[1]) < converged_step_px) {
      fit.converged = true;
      break;
    }
    if (iteration + 1 < iterations) evaluate_grid(c, s);
  }
  const double a = k * s * s;
  if (!fit.converged || !(a > 0.0) || s < 0.2 || std::abs(c - centre) > 2.0) {
    fit.converged = false;
    return fit;
  }
  fit.centre = c;
  fit.sigma = s;
  fit.amplitude = a;
  return fit;
}

class RowExtractor {
 public:
  RowExtractor(const cv::Mat& intensity, const LineExtractionOptions& options)
      : intensity_(intensity), options_(options) {
    begin_ = options.column_min_px >= 0 ? std::min(options.column_min_px, intensity.cols) : 0;
    end_ = options.column_max_px >= 0 ? std::min(options.column_max_px, intensity.cols) : intensity.cols;
    seed_half_range_ = static_cast<int>(std::ceil(options.max_edge_separation_px / 2.0)) + 3;
    min_contrast_ = std::max(options.min_peak_contrast, options.min_peak_to_noise * noise_sigma());
    gradient_.assign(intensity.cols, 0.0f);
    usable_.assign(intensity.cols, 0);
    column_sum_.assign(intensity.cols + 2, 0);
    column_max_.assign(intensity.cols + 2, 0);
  }

  // The frame's pixel noise: mean |I(x+1) - I(x)| over every fourth row, / 1.128 (= E|d| / sigma for the
  // difference of two independent Gaussian samples). The stripe's own edges add little (2 x height per row).
  double noise_sigma() const {
    long sum = 0;
    long count = 0;
    for (int y = 0; y < intensity_.rows; y += 4) {
      const unsigned char* row = intensity_.ptr<unsigned char>(y);
      int row_sum = 0;
      for (int x = begin_ + 1; x < end_; ++x) row_sum += std::abs(row[x] - row[x - 1]);  // vectorises
      sum += row_sum;
      count += std::max(0, end_ - begin_ - 1);
    }
    return count > 0 ? static_cast<double>(sum) / count / 1.1284 : 0.0;
  }

  RowMeasurement measure(int y) {
    RowMeasurement none;
    if (end_ - begin_ < 5) return none;
    const unsigned char* row = intensity_.ptr<unsigned char>(y);
    const int max_value = row_maximum(row, begin_, end_);
    const int extent = std::max(seed_half_range_, options_.window_half_width_px) * 2;
    const PeakCandidate primary = peak_around_maximum(row, begin_, end_, max_value, extent);
    if (!primary.found) return none;

    // Where the primary stripe has fallen to the background: outside it, look for a second peak.
    const int reach = std::max(seed_half_range_, options_.window_half_width_px);
    const int lo = std::max(begin_, primary.left - reach);
    const int hi = std::min(end_ - 1, primary.right + reach);
    const double background = local_background(row, lo, hi);
    const double height = primary.value - background;
    const double floor = background + 0.2 * height;
    int stripe_lo = primary.left;
    int stripe_hi = primary.right;
    while (stripe_lo > lo && row[stripe_lo - 1] > floor) --stripe_lo;
    while (stripe_hi < hi && row[stripe_hi + 1] > floor) ++stripe_hi;
    const int exclude_lo = std::max(begin_, stripe_lo - 3);
    const int exclude_hi = std::min(end_ - 1, stripe_hi + 3);
    const int left_max = row_maximum(row, begin_, exclude_lo);
    const int right_max = row_maximum(row, exclude_hi + 1, end_);
    const int second_value = std::max(left_max, right_max);
    const bool ambiguous = second_value - background >= options_.ambiguity_ratio * height && height > 0.0;

    RowMeasurement result = measure_candidate(y, row, primary, background);
    if (ambiguous) {
      result.ambiguous = true;
      if (!result.valid) {
        // The strongest peak is not a plausible stripe (too wide, no edges): try the other one.
        const PeakCandidate secondary = left_max >= right_max
                                            ? peak_around_maximum(row, begin_, exclude_lo, left_max, extent)
                                            : peak_around_maximum(row, exclude_hi + 1, end_, right_max, extent);
        if (secondary.found) {
          const int slo = std::max(begin_, secondary.left - reach);
          const int shi = std::min(end_ - 1, secondary.right + reach);
          RowMeasurement other = measure_candidate(y, row, secondary, local_background(row, slo, shi));
          if (other.valid) result = other;
          result.ambiguous = true;
        }
      }
    }
    return result;
  }

 private:
  RowMeasurement measure_candidate(int y, const unsigned char* row, const PeakCandidate& peak, double background) {
    RowMeasurement out;
    out.saturated = peak.value >= options_.saturation_level;
    if (peak.value - background < min_contrast_) {
      out.amplitude = options_.method == LineMethod::kSeed ? 0.0 : peak.value - background;
      return out;
    }
    switch (options_.method) {
      case LineMethod::kSeed:
        seed(y, peak, background, out);
        break;
      case LineMethod::kCentroid:
        centroid(row, peak, background, out);
        break;
      case LineMethod::kGauss:
        gauss(row, peak, background, out);
        break;
    }
    return out;
  }

  // Sobel-X (3x3: [1 2 1]^T x [-1 0 1]) at columns [first, last] of row y, with OpenCV's default reflected border.
  // usable_[x] is cleared where a contributing pixel is at or above `clip_level` (a clipped sample).
  void sobel_x(int y, int first, int last, int clip_level) {
    const int rows = intensity_.rows;
    const int above_y = rows == 1 ? y : (y > 0 ? y - 1 : 1);
    const int below_y = rows == 1 ? y : (y + 1 < rows ? y + 1 : rows - 2);
    const unsigned char* above = intensity_.ptr<unsigned char>(above_y);
    const unsigned char* centre = intensity_.ptr<unsigned char>(y);
    const unsigned char* below = intensity_.ptr<unsigned char>(below_y);
    const int width = intensity_.cols;
    // Vertical [1 2 1] sums and column maxima once per column (index shifted by one for the border column).
    auto sum_column = [&](int x, int source) {
      const int a = above[source];
      const int c = centre[source];
      const int b = below[source];
      column_sum_[x + 1] = a + 2 * c + b;
      column_max_[x + 1] = static_cast<unsigned char>(std::max({a, b, c}));
    };
    // Inside the image without the border test, so that the loop vectorises; the reflected columns apart.
    const int inside_lo = std::max(first - 1, 0);
    const int inside_hi = std::min(last + 1, width - 1);
    for (int x = inside_lo; x <= inside_hi; ++x) sum_column(x, x);
    if (first - 1 < 0) sum_column(first - 1, 1 - first);
    if (last + 1 >= width) sum_column(last + 1, 2 * width - 3 - last);
    for (int x = first; x <= last; ++x) {
      gradient_[x] = static_cast<float>(column_sum_[x + 2] - column_sum_[x]);
      usable_[x] = std::max(column_max_[x + 2], column_max_[x]) < clip_level;
    }
  }

  // Stripe sigma from row y's intensity: weighted least-squares parabola through ln(I - background) (weights
  // (I - background)^2) over the unclipped samples above a tenth of the peak within 3 sigma_guess of `centre`,
  // less the pixel's own 1/12 px^2. 0 when the samples do not allow it.
  double intensity_sigma(int y, double centre, double sigma_guess, double background, int clip) const {
    const unsigned char* row = intensity_.ptr<unsigned char>(y);
    const int middle = static_cast<int>(std::lround(centre));
    const int reach = static_cast<int>(std::ceil(3.0 * sigma_guess)) + 1;
    const int lo = std::max(begin_, middle - reach);
    const int hi = std::min(end_ - 1, middle + reach);
    int peak = 0;
    for (int x = lo; x <= hi; ++x) peak = std::max<int>(peak, row[x]);
    const double floor = background + 0.1 * (peak - background);
    double s[5] = {0, 0, 0, 0, 0};
    double r[3] = {0, 0, 0};
    int used = 0;
    for (int x = lo; x <= hi; ++x) {
      const double v = row[x] - background;
      if (row[x] >= clip || row[x] <= floor || v <= 0.0) continue;
      const double w = v * v;
      const double lv = std::log(static_cast<float>(v));  // float precision is ample for a fit weight-and-log
      const double u = x - middle;
      const double u2 = u * u;
      s[0] += w;
      s[1] += w * u;
      s[2] += w * u2;
      s[3] += w * u2 * u;
      s[4] += w * u2 * u2;
      r[0] += w * lv;
      r[1] += w * u * lv;
      r[2] += w * u2 * lv;
      ++used;
    }
    if (used < 4) return 0.0;
    const double m[6] = {s[0], s[1], s[2], s[2], s[3], s[4]};
    double coefficients[3];
    if (!solve_symmetric_3x3(m, r, coefficients) || !(coefficients[2] < 0.0)) return 0.0;
    const double variance = -1.0 / (2.0 * coefficients[2]) - 1.0 / 12.0;
    return variance > 0.09 ? std::sqrt(variance) : 0.0;
  }

  void seed(int y, const PeakCandidate& peak, double background, RowMeasurement& out) {
    // The gradient only where the stripe is: out to a tenth of its height (at most the configured edge reach),
    // plus room for the fits, instead of a Sobel over the whole image.
    const unsigned char* row = intensity_.ptr<unsigned char>(y);
    const double tenth = background + 0.1 * (peak.value - background);
    const int reach_lo = std::max(begin_, peak.left - seed_half_range_);
    const int reach_hi = std::min(end_ - 1, peak.right + seed_half_range_);
    int extent_lo = peak.left;
    int extent_hi = peak.right;
    while (extent_lo > reach_lo && row[extent_lo - 1] > tenth) --extent_lo;
    while (extent_hi < reach_hi && row[extent_hi + 1] > tenth) ++extent_hi;
    const int mid = (peak.left + peak.right) / 2;
    const int search_lo = std::max(reach_lo, extent_lo - 2);
    const int search_hi = std::min(reach_hi, extent_hi + 2);
    const int margin = 3 + (extent_hi - extent_lo + 1) / 3;
    const int first = std::max(begin_, search_lo - margin);
    const int last = std::min(end_ - 1, search_hi + margin);
    const int clip = clip_level(peak, background);
    sobel_x(y, first, last, clip);
    int outer = search_lo;
    for (int x = search_lo; x <= mid; ++x) {
      if (gradient_[x] > gradient_[outer]) outer = x;
    }
    int inner = mid;
    for (int x = mid; x <= search_hi; ++x) {
      if (gradient_[x] < gradient_[inner]) inner = x;
    }
    const double outer_peak = gradient_[outer];
    const double inner_peak = -gradient_[inner];
    out.amplitude = 0.5 * (outer_peak + inner_peak);
    // Both edges must be there: the weaker lobe decides.
    if (std::min(outer_peak, inner_peak) < options_.min_gradient || inner <= outer) return;

    // The study's edges: a Gaussian through each lobe; the line is their mean.
    const LobeFit outer_fit = fit_lobe(gradient_.data(), first, last, outer, 1.0f);
    const LobeFit inner_fit = fit_lobe(gradient_.data(), first, last, inner, -1.0f);
    const double separation = inner_fit.centre - outer_fit.centre;
    out.edge_separation_px = separation;
    out.width_px = separation;
    if (!(separation > 0.0) || separation > options_.max_edge_separation_px) return;
    double column = 0.5 * (outer_fit.centre + inner_fit.centre);
    out.column_px = column;
    out.valid = true;
    if (!options_.seed_model_refinement) return;

    // Lobes are not Gaussians and are sampled once per pixel, so their mean is biased by the sub-pixel phase
    // (up to ~0.3 px at sigma 1). Refine with the exact Sobel response of a pixel-integrated Gaussian over both
    // lobes, leaving clipped samples out (saturated stripes keep only their flanks).
    // Start for sigma: the lobes of a Gaussian's derivative sit at +-sqrt(s^2 + 5/12) (pixel 1/12, [-1 0 1]
    // difference 4/12); better, when the flanks allow it, a Gaussian through the unclipped intensity samples.
    double sigma0 = std::sqrt(std::max(0.09, 0.25 * separation * separation - 5.0 / 12.0));
    const double from_intensity = intensity_sigma(y, column, sigma0, background, clip);
    if (from_intensity > 0.0) sigma0 = from_intensity;
    // The model's samples: the lobes out to where the response has fallen to a few per cent.
    const double reach = 0.5 * separation + 2.0 * sigma0 + 1.0;
    const int fit_lo = std::max(first, static_cast<int>(std::floor(column - reach)));
    const int fit_hi = std::min(last, static_cast<int>(std::ceil(column + reach)));
    int usable_left = 0;
    int usable_right = 0;
    for (int x = fit_lo; x <= fit_hi; ++x) {
      if (!usable_[x]) continue;
      usable_left += x < column;
      usable_right += x > column;
    }
    if (usable_left >= 2 && usable_right >= 2 && usable_left + usable_right >= 5) {
      // One Gauss-Newton step. Unclipped rows start from the lobe mean less its tabulated bias, within a few
      // thousandths of a pixel of a Gaussian stripe's centre. Clipped rows (most real ones) start from the lobe
      // mean, within ~0.35 px; one step leaves an error quadratic in that, and iterating on (4-5 steps on real
      // stripes, whose non-Gaussian shape makes Gauss-Newton crawl) cost 0.5 ms per frame for changes of a few
      // hundredths of a pixel that did not improve the real-scan spread. A step over half a pixel is rejected.
      const bool clipped = clip <= options_.saturation_level;
      const double start = clipped ? column : column - LobeBiasTable::instance().bias(sigma0, column);
      const GradientModelFit model =
          fit_gradient_model(gradient_.data(), usable_.data(), fit_lo, fit_hi, start, sigma0, 1, 0.5);
      // The lobe mean is off by at most ~0.35 px; a larger move means the fit ran off on noise (few samples).
      if (model.converged && std::abs(model.centre - column) < 0.5) column = model.centre;
    }
    out.column_px = column;
    out.valid = true;
  }

  // Samples at or above this count as clipped. JPEG ringing pulls a clipped plateau a few levels below the
  // sensor maximum, so near-saturated stripes use a margin.
  int clip_level(const PeakCandidate& peak, double background) const {
    const int saturation = options_.saturation_level;
    const int margin = std::max(6, static_cast<int>(0.04 * (saturation - background)));
    return peak.value >= saturation - margin ? saturation - margin : saturation + 1;
  }

  void centroid(const unsigned char* row, const PeakCandidate& peak, double background, RowMeasurement& out) {
    const double height = peak.value - background;
    out.amplitude = height;
    const double threshold = background + options_.centroid_threshold_fraction * height;
    const int mid = (peak.left + peak.right) / 2;
    const int lo = std::max(begin_, mid - options_.window_half_width_px);
    const int hi = std::min(end_ - 1, mid + options_.window_half_width_px);
    // Only the connected run above the threshold around the peak (not a neighbouring reflection).
    int run_lo = peak.left;
    int run_hi = peak.right;
    while (run_lo > lo && row[run_lo - 1] > threshold) --run_lo;
    while (run_hi < hi && row[run_hi + 1] > threshold) ++run_hi;
    double weight_sum = 0.0;
    double moment = 0.0;
    for (int x = run_lo; x <= run_hi; ++x) {
      const double weight = row[x] - threshold;
      if (weight <= 0.0) continue;
      weight_sum += weight;
      moment += weight * x;
    }
    if (weight_sum <= 0.0) return;
    out.column_px = moment / weight_sum;
    out.width_px = run_hi - run_lo + 1;
    out.valid = true;
  }

  void gauss(const unsigned char* row, const PeakCandidate& peak, double background, RowMeasurement& out) {
    const double height = peak.value - background;
    out.amplitude = height;
    const int mid = (peak.left + peak.right) / 2;
    const int lo = std::max(begin_, mid - options_.window_half_width_px);
    const int hi = std::min(end_ - 1, mid + options_.window_half_width_px);
    const int saturation = clip_level(peak, background);
    // Initial guess: half-maximum width; clipped samples are left out of the fit (only the flanks are data).
    int half_lo = peak.left;
    int half_hi = peak.right;
    const double half = background + 0.5 * height;
    while (half_lo > lo && row[half_lo - 1] > half) --half_lo;
    while (half_hi < hi && row[half_hi + 1] > half) ++half_hi;
    double a = out.saturated ? 1.5 * height : height;
    double mu = 0.5 * (peak.left + peak.right);
    double s = std::max(0.5, (half_hi - half_lo + 1) / 2.3548);
    double b = background;
    int used = 0;
    int used_left = 0;
    int used_right = 0;
    for (int x = lo; x <= hi; ++x) {
      if (row[x] >= saturation) continue;
      ++used;
      used_left += x < mu;
      used_right += x > mu;
    }
    if (used < 6 || used_left < 2 || used_right < 2) return;
    double lambda = 1e-3;
    double cost = gauss_cost(row, lo, hi, saturation, a, mu, s, b);
    for (int iteration = 0; iteration < 12; ++iteration) {
      Eigen::Matrix4d normal = Eigen::Matrix4d::Zero();
      Eigen::Vector4d gradient = Eigen::Vector4d::Zero();
      const double inv_s2 = 1.0 / (s * s);
      for (int x = lo; x <= hi; ++x) {
        if (row[x] >= saturation) continue;
        const double d = x - mu;
        const double e = std::exp(-0.5 * d * d * inv_s2);
        const Eigen::Vector4d j(e, a * e * d * inv_s2, a * e * d * d * inv_s2 / s, 1.0);
        normal.noalias() += j * j.transpose();
        gradient.noalias() += j * (row[x] - (b + a * e));
      }
      Eigen::Matrix4d damped = normal;
      damped.diagonal() *= 1.0 + lambda;
      const Eigen::Vector4d step = damped.ldlt().solve(gradient);
      if (!step.allFinite()) break;
      const double na = a + step[0];
      const double nmu = mu + step[1];
      const double ns = s + step[2];
      const double nb = b + step[3];
      const double new_cost = ns > 0.2 ? gauss_cost(row, lo, hi, saturation, na, nmu, ns, nb) : INFINITY;
      if (new_cost < cost) {
        a = na;
        mu = nmu;
        s = ns;
        b = nb;
        cost = new_cost;
        lambda = std::max(1e-7, lambda * 0.3);
        if (std::abs(step[1]) < 1e-5) break;
      } else {
        lambda *= 10.0;
        if (lambda > 1e6) break;
      }
    }
    if (!std::isfinite(mu) || mu < lo || mu > hi || s < 0.3 || s > options_.window_half_width_px || a <= 0.0 ||
        a < min_contrast_) {
      return;
    }
    out.column_px = mu;
    out.width_px = s;
    out.amplitude = a;
    out.valid = true;
  }

  static double gauss_cost(const unsigned char* row, int lo, int hi, int saturation, double a, double mu, double s,
                           double b) {
    double cost = 0.0;
    const double inv_s2 = 1.0 / (s * s);
    for (int x = lo; x <= hi; ++x) {
      if (row[x] >= saturation) continue;
      const double d = x - mu;
      const double r = row[x] - (b + a * std::exp(-0.5 * d * d * inv_s2));
      cost += r * r;
    }
    return cost;
  }

  const cv::Mat& intensity_;
  const LineExtractionOptions& options_;
  int begin_ = 0;
  int end_ = 0;
  int seed_half_range_ = 0;
  double min_contrast_ = 0.0;  // min_peak_contrast, raised to min_peak_to_noise x the frame's noise
  std::vector<float> gradient_;
  std::vector<unsigned char> usable_;
  std::vector<int> column_sum_;
  std::vector<unsigned char> column_max_;
};

}  // namespace

cv::Mat laser_intensity(const cv::Mat& frame, LaserChannel channel, const cv::Mat* laser_off) {
  cv::Mat intensity = intensity_with_background(frame, channel, laser_off);
  return intensity.data == frame.data ? intensity.clone() : intensity;
}

LaserLine extract_laser_line(const cv::Mat& frame, const LineExtractionOptions& options, const cv::Mat* laser_off) {
  if (const std::string error = options.check(); !error.empty()) throw DataError("line extraction options: " + error);
  return extract_laser_line_from_intensity(intensity_with_background(frame, options.channel, laser_off), options);
}

LaserLine extract_laser_line_from_intensity(const cv::Mat& intensity, const LineExtractionOptions& options) {
  if (const std::string error = options.check(); !error.empty()) throw DataError("line extraction options: " + error);
  if (intensity.empty()) throw DataError("laser line: the intensity image is empty");
  if (intensity.type() != CV_8UC1) {
    throw DataError("laser line: the intensity image must be 8-bit single-channel, got " + describe_type(intensity));
  }
  LaserLine line;
  line.method = options.method;
  line.image_width_px = intensity.cols;
  line.rows.resize(intensity.rows);
  RowExtractor extractor(intensity, options);
  for (int y = 0; y < intensity.rows; ++y) line.rows[y] = extractor.measure(y);
  return line;
}

cv::Mat draw_line_overlay(const cv::Mat& frame, const LaserLine& line) {
  check_frame(frame, "line overlay");
  cv::Mat canvas;
  if (frame.channels() == 1) {
    cv::cvtColor(frame, canvas, cv::COLOR_GRAY2BGR);
  } else {
    canvas = frame.clone();
  }
  const int rows = std::min<int>(canvas.rows, static_cast<int>(line.rows.size()));
  for (int y = 0; y < rows; ++y) {
    const RowMeasurement& row = line.rows[y];
    if (!row.valid) continue;
    const int x = static_cast<int>(std::lround(row.column_px));
    if (x < 0 || x >= canvas.cols) continue;
    // Green: good; yellow: saturated; magenta: ambiguous (a second peak was seen).
    cv::Vec3b colour(0, 255, 0);
    if (row.saturated) colour = cv::Vec3b(0, 255, 255);
    if (row.ambiguous) colour = cv::Vec3b(255, 0, 255);
    canvas.at<cv::Vec3b>(y, x) = colour;
  }
  return canvas;
}

}  // namespace layerscan::inspect
