#include "layerscan/inspect/phantom_calibration.h"

#include <Eigen/Dense>
#include <cmath>
#include <iomanip>
#include <limits>
#include <sstream>

#include "layerscan/common/error.h"

namespace layerscan::inspect {
namespace {

std::string level_name(std::size_t index, const PhantomLevel& level) {
  std::ostringstream text;
  text << "phantom level " << index + 1 << " (known height " << level.known_height_mm << " mm, displacement "
       << level.displacement_px << " px)";
  return text.str();
}

// h = D * dp / (c + dp) with c = d * k.
double model_height(double camera_to_bed_mm, double c_px, double displacement_px) {
  return camera_to_bed_mm * displacement_px / (c_px + displacement_px);
}

// Each level one observation: sigma^2 = sum r^2 / (n - 2), covariance sigma^2 (J^T J)^-1 at the fit.
void estimate_uncertainty(PhantomFit& fit, double c_px) {
  const std::size_t n = fit.levels.size();
  fit.min_known_height_mm = INFINITY;
  fit.max_known_height_mm = -INFINITY;
  Eigen::Matrix2d normal = Eigen::Matrix2d::Zero();
  double squares = 0.0;
  for (const PhantomLevelResidual& level : fit.levels) {
    fit.min_known_height_mm = std::min(fit.min_known_height_mm, level.known_height_mm);
    fit.max_known_height_mm = std::max(fit.max_known_height_mm, level.known_height_mm);
    const double dp = level.displacement_px;
    const Eigen::Vector2d jacobian(dp / (c_px + dp), -fit.geometry.camera_to_bed_mm * dp / ((c_px + dp) * (c_px + dp)));
    normal += jacobian * jacobian.transpose();
    squares += level.residual_mm * level.residual_mm;
  }
  if (n <= 2) return;
  const double variance = squares / static_cast<double>(n - 2);
  fit.level_sigma_mm = std::sqrt(variance);
  const Eigen::Matrix2d covariance = normal.inverse() * variance;
  for (int i = 0; i < 2; ++i) {
    for (int j = 0; j < 2; ++j) fit.covariance[i][j] = covariance(i, j);
  }
}

}  // namespace

std::string PhantomFitOptions::check() const {
  if (!(std::isfinite(pixels_per_mm) && pixels_per_mm > 0.0)) {
    return "pixels_per_mm must be a finite number > 0 (got " + std::to_string(pixels_per_mm) + ")";
  }
  if (max_iterations < 1) return "max_iterations must be >= 1 (got " + std::to_string(max_iterations) + ")";
  return {};
}

PhantomFit fit_phantom(const std::vector<PhantomLevel>& levels, const PhantomFitOptions& options) {
  if (const std::string error = options.check(); !error.empty()) throw ConfigError("phantom fit options: " + error);
  if (levels.size() < 2) {
    throw DataError("phantom fit: need at least 2 levels of known height, got " + std::to_string(levels.size()));
  }
  for (std::size_t i = 0; i < levels.size(); ++i) {
    const PhantomLevel& level = levels[i];
    if (!(std::isfinite(level.known_height_mm) && level.known_height_mm > 0.0)) {
      throw DataError(level_name(i, level) + ": the known height must be > 0");
    }
    if (!(std::isfinite(level.displacement_px) && level.displacement_px > 0.0)) {
      throw DataError(level_name(i, level) +
                      ": the displacement must be > 0 (a raised level moves the line "
                      "towards smaller columns)");
    }
    if (level.sample_count < 1) throw DataError(level_name(i, level) + ": sample_count must be >= 1");
  }

  // Start: weighted linear fit of 1/h = a / dp + b. var(1/h) ~ var(h) / h^4, hence the weights w * h^4.
  const std::size_t n = levels.size();
  Eigen::MatrixXd design(n, 2);
  Eigen::VectorXd target(n);
  for (std::size_t i = 0; i < n; ++i) {
    const double h = levels[i].known_height_mm;
    const double weight = std::sqrt(levels[i].sample_count * h * h * h * h);
    design(i, 0) = weight / levels[i].displacement_px;
    design(i, 1) = weight;
    target(i) = weight / h;
  }
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(design, Eigen::ComputeThinU | Eigen::ComputeThinV);
  const Eigen::VectorXd singular = svd.singularValues();
  if (singular(1) <= 1e-12 * singular(0)) {
    throw DataError("phantom fit: the levels' displacements do not differ, so D and d cannot be separated");
  }
  const Eigen::Vector2d line = svd.solve(target);
  if (!(line(0) > 0.0 && line(1) > 0.0)) {
    std::ostringstream text;
    text << "phantom fit: no positive camera distance and baseline explain the levels (linear fit 1/h = " << line(0)
         << " / dp + " << line(1) << "); check that the known heights match the levels";
    throw DataError(text.str());
  }
  double camera_to_bed = 1.0 / line(1);
  double c = line(0) * camera_to_bed;

  // Refine with Levenberg-Marquardt on the heights, weighted by sample count.
  const auto cost_at = [&](double d_mm, double c_px) {
    double cost = 0.0;
    for (const PhantomLevel& level : levels) {
      const double r = model_height(d_mm, c_px, level.displacement_px) - level.known_height_mm;
      cost += level.sample_count * r * r;
    }
    return cost;
  };
  PhantomFit fit;
  double cost = cost_at(camera_to_bed, c);
  double damping = 1e-6;
  for (fit.iterations = 0; fit.iterations < options.max_iterations; ++fit.iterations) {
    Eigen::Matrix2d normal = Eigen::Matrix2d::Zero();
    Eigen::Vector2d gradient = Eigen::Vector2d::Zero();
    for (const PhantomLevel& level : levels) {
      const double dp = level.displacement_px;
      const double r = model_height(camera_to_bed, c, dp) - level.known_height_mm;
      const Eigen::Vector2d jacobian(dp / (c + dp), -camera_to_bed * dp / ((c + dp) * (c + dp)));
      normal += level.sample_count * jacobian * jacobian.transpose();
      gradient += level.sample_count * jacobian * r;
    }
    if (gradient.norm() <= 1e-15 * (1.0 + cost)) {
      fit.converged = true;
      break;
    }
    bool improved = false;
    for (int attempt = 0; attempt < 30 && !improved; ++attempt) {
      Eigen::Matrix2d damped = normal;
      damped.diagonal() *= 1.0 + damping;
      const Eigen::Vector2d step = damped.ldlt().solve(-gradient);
      const double next_d = camera_to_bed + step(0), next_c = c + step(1);
      const double next_cost = next_d > 0.0 && next_c > 0.0 ? cost_at(next_d, next_c) : INFINITY;
      if (next_cost <= cost) {
        const bool tiny = std::abs(step(0)) <= 1e-13 * camera_to_bed && std::abs(step(1)) <= 1e-13 * c;
        camera_to_bed = next_d;
        c = next_c;
        cost = next_cost;
        damping = std::max(damping * 0.1, 1e-12);
        improved = true;
        if (tiny) fit.converged = true;
      } else {
        damping *= 10.0;
      }
    }
    if (!improved) fit.converged = true;  // no downhill step left: at the minimum to machine precision
    if (fit.converged) break;
  }

  fit.geometry.camera_to_bed_mm = camera_to_bed;
  fit.geometry.pixels_per_mm = options.pixels_per_mm;
  fit.geometry.baseline_mm = c / options.pixels_per_mm;
  fit.residual_checked = n > 2;
  double weighted_squares = 0.0, weights = 0.0;
  for (const PhantomLevel& level : levels) {
    PhantomLevelResidual residual;
    residual.known_height_mm = level.known_height_mm;
    residual.displacement_px = level.displacement_px;
    residual.fitted_height_mm = fit.geometry.height_mm(level.displacement_px);
    residual.residual_mm = residual.fitted_height_mm - level.known_height_mm;
    weighted_squares += level.sample_count * residual.residual_mm * residual.residual_mm;
    weights += level.sample_count;
    fit.levels.push_back(residual);
  }
  fit.rms_residual_mm = std::sqrt(weighted_squares / weights);
  estimate_uncertainty(fit, c);
  return fit;
}

double PhantomFit::height_sigma_mm(double height_mm) const {
  if (!residual_checked) return std::numeric_limits<double>::quiet_NaN();
  const double dp = geometry.displacement_px(height_mm);
  if (!std::isfinite(dp)) return std::numeric_limits<double>::quiet_NaN();
  const double c = geometry.baseline_mm * geometry.pixels_per_mm;
  const double g[2] = {dp / (c + dp), -geometry.camera_to_bed_mm * dp / ((c + dp) * (c + dp))};
  double variance = level_sigma_mm * level_sigma_mm;
  for (int i = 0; i < 2; ++i) {
    for (int j = 0; j < 2; ++j) variance += g[i] * covariance[i][j] * g[j];
  }
  return std::sqrt(variance);
}

std::string PhantomFit::brief_report() const {
  std::ostringstream text;
  text << std::fixed << std::setprecision(3) << "D = " << geometry.camera_to_bed_mm
       << " mm, d = " << geometry.baseline_mm << " mm (k = " << std::setprecision(4) << geometry.pixels_per_mm
       << " px/mm fixed) from " << levels.size() << " levels; ";
  if (residual_checked) {
    text << std::setprecision(3) << "RMS residual " << rms_residual_mm << " mm";
  } else {
    text << "2 levels: exact fit, residual not checked";
  }
  if (!converged) text << " (did not converge)";
  return text.str();
}

}  // namespace layerscan::inspect
