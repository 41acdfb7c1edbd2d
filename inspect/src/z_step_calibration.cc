#include "layerscan/inspect/z_step_calibration.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <iomanip>
#include <limits>
#include <map>
#include <sstream>

#include "layerscan/common/error.h"

namespace layerscan::inspect {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kMinSpan_mm = 2.0;         // the nozzle heights must span at least this much
constexpr double kSlopeSpan_mm = 5.0;       // head positions along the scan axis needed to fit the bed's slope
constexpr double kLevelRounding_mm = 0.01;  // nozzle heights closer than this are one level

double median_of(std::vector<double> values) {
  if (values.empty()) return kNaN;
  const auto middle = values.begin() + static_cast<std::ptrdiff_t>(values.size() / 2);
  std::nth_element(values.begin(), middle, values.end());
  return *middle;
}

// One row of one frame, with what the fit needs of it.
struct Observation {
  Eigen::Vector3d ray;       // (x, y, 1), distortion removed
  Eigen::Vector3d bed_axis;  // bed_from_camera's row for the scan axis: X_lit = camera_axis + t * (bed_axis . ray)
  double camera_axis_mm = 0.0;
  double nozzle_z_mm = 0.0;
  int frame = 0;
  int level = 0;
  bool used = true;
};

// Parameters: p (3), camera_above_nozzle, slope.
struct Parameters {
  Eigen::Vector3d p;
  double above = 0.0;
  double slope = 0.0;
};

double depth_of(const Eigen::Vector3d& p, const Eigen::Vector3d& ray) {
  const double inverse = p.dot(ray);
  return inverse > 0.0 ? 1.0 / inverse : kNaN;
}

double lit_axis_mm(const Observation& o, double depth, double axis_origin) {
  return o.camera_axis_mm + depth * o.bed_axis.dot(o.ray) - axis_origin;
}

// Fitted depth minus the leadscrew's depth.
double residual_of(const Observation& o, const Parameters& at, double axis_origin) {
  const double t = depth_of(at.p, o.ray);
  return t - (o.nozzle_z_mm + at.above - at.slope * lit_axis_mm(o, t, axis_origin));
}

double cost_of(const std::vector<Observation>& observations, const Parameters& at, double axis_origin) {
  double cost = 0.0;
  for (const Observation& o : observations) {
    if (!o.used) continue;
    const double r = residual_of(o, at, axis_origin);
    if (!std::isfinite(r)) return INFINITY;
    cost += r * r;
  }
  return cost;
}

Eigen::VectorXd as_vector(const Parameters& at, int size) {
  Eigen::VectorXd v(size);
  v << at.p, at.above;
  if (size == 5) v(4) = at.slope;
  return v;
}

Parameters from_vector(const Eigen::VectorXd& v) {
  Parameters at;
  at.p = v.head<3>();
  at.above = v(3);
  at.slope = v.size() == 5 ? v(4) : 0.0;
  return at;
}

// J^T J and J^T r at `at` over the used rows.
void normal_equations(const std::vector<Observation>& observations, const Parameters& at, double axis_origin, int size,
                      Eigen::MatrixXd& normal, Eigen::VectorXd& gradient) {
  normal = Eigen::MatrixXd::Zero(size, size);
  gradient = Eigen::VectorXd::Zero(size);
  Eigen::VectorXd jacobian(size);
  for (const Observation& o : observations) {
    if (!o.used) continue;
    const double t = depth_of(at.p, o.ray);
    const double r = t - (o.nozzle_z_mm + at.above - at.slope * lit_axis_mm(o, t, axis_origin));
    jacobian.head<3>() = -t * t * o.ray;
    jacobian(3) = -1.0;
    if (size == 5) jacobian(4) = lit_axis_mm(o, t, axis_origin);
    normal += jacobian * jacobian.transpose();
    gradient += jacobian * r;
  }
}

// Levenberg-Marquardt from `at`; returns the iterations spent, sets `converged`.
int minimise(const std::vector<Observation>& observations, Parameters& at, double axis_origin, int size,
             int max_iterations, bool& converged) {
  double cost = cost_of(observations, at, axis_origin);
  double damping = 1e-4;
  converged = false;
  int iteration = 0;
  for (; iteration < max_iterations && !converged; ++iteration) {
    Eigen::MatrixXd normal;
    Eigen::VectorXd gradient;
    normal_equations(observations, at, axis_origin, size, normal, gradient);
    bool improved = false;
    for (int attempt = 0; attempt < 30 && !improved; ++attempt) {
      Eigen::MatrixXd damped = normal;
      damped.diagonal() *= 1.0 + damping;
      const Eigen::VectorXd step = damped.ldlt().solve(-gradient);
      const Parameters next = from_vector(as_vector(at, size) + step);
      const double next_cost = cost_of(observations, next, axis_origin);
      if (next_cost <= cost) {
        converged = cost - next_cost <= 1e-12 * (1.0 + cost);
        at = next;
        cost = next_cost;
        damping = std::max(damping * 0.1, 1e-12);
        improved = true;
      } else {
        damping *= 10.0;
      }
    }
    if (!improved) converged = true;  // no downhill step left
  }
  return iteration;
}

// Leaves out rows further than `sigmas` robust spreads from the fit; returns how many are left out.
int reject_outliers(std::vector<Observation>& observations, const Parameters& at, double axis_origin, double sigmas) {
  std::vector<double> absolute;
  absolute.reserve(observations.size());
  for (const Observation& o : observations) absolute.push_back(std::abs(residual_of(o, at, axis_origin)));
  const double limit = sigmas * 1.4826 * median_of(absolute) + 0.01;
  int rejected = 0;
  for (std::size_t i = 0; i < observations.size(); ++i) {
    observations[i].used = std::isfinite(absolute[i]) && absolute[i] <= limit;
    rejected += observations[i].used ? 0 : 1;
  }
  return rejected;
}

std::vector<Observation> observations_of(const std::vector<ZStepFrame>& frames, const ZStepFitOptions& options,
                                         std::vector<double>& level_z) {
  const Eigen::Matrix3d rotation = options.mount.bed_from_camera_rotation();
  const int axis = index_of(options.scan_axis);
  std::vector<Observation> observations;
  for (std::size_t f = 0; f < frames.size(); ++f) {
    const ZStepFrame& frame = frames[f];
    if (frame.line_px.empty()) {
      std::ostringstream text;
      text << "z-step calibration: frame " << f + 1 << " (nozzle Z " << frame.nozzle_mm.z()
           << " mm) shows no laser line; is the head over the bare bed and the laser on?";
      throw DataError(text.str());
    }
    const double z = frame.nozzle_mm.z();
    auto level = std::find_if(level_z.begin(), level_z.end(),
                              [&](double known) { return std::abs(known - z) <= kLevelRounding_mm; });
    if (level == level_z.end()) level = level_z.insert(level_z.end(), z);
    for (const Eigen::Vector2d& pixel : frame.line_px) {
      Observation o;
      o.ray = options.camera.ray_in_camera(pixel.x(), pixel.y());
      o.bed_axis = rotation.row(axis).transpose();
      o.camera_axis_mm = frame.nozzle_mm(axis) + options.camera_offset_mm(axis);
      o.nozzle_z_mm = z;
      o.frame = static_cast<int>(f);
      o.level = static_cast<int>(level - level_z.begin());
      observations.push_back(o);
    }
  }
  return observations;
}

void check_levels(const std::vector<double>& level_z) {
  const auto [low, high] = std::minmax_element(level_z.begin(), level_z.end());
  if (level_z.size() < 3 || *high - *low < kMinSpan_mm) {
    std::ostringstream text;
    text << "z-step calibration: need at least 3 nozzle heights spanning " << kMinSpan_mm << " mm, got "
         << level_z.size();
    if (!level_z.empty()) text << " spanning " << *high - *low << " mm";
    throw DataError(text.str());
  }
}

// Per level: rows, frames, median residual, and its height seen from the highest level with the fit and the start.
void summarise_levels(ZStepFit& fit, const std::vector<Observation>& observations, const std::vector<double>& level_z,
                      const Parameters& at, const Parameters& start, double axis_origin) {
  const std::size_t count = level_z.size();
  std::vector<std::vector<double>> residuals(count), fitted(count), started(count);
  std::vector<std::vector<int>> frames(count);
  for (const Observation& o : observations) {
    if (!o.used) continue;
    const std::size_t k = static_cast<std::size_t>(o.level);
    residuals[k].push_back(residual_of(o, at, axis_origin));
    const double t = depth_of(at.p, o.ray);
    fitted[k].push_back(t + at.slope * lit_axis_mm(o, t, axis_origin));  // bed depth with the slope taken out
    started[k].push_back(depth_of(start.p, o.ray));
    if (std::find(frames[k].begin(), frames[k].end(), o.frame) == frames[k].end()) frames[k].push_back(o.frame);
  }
  const std::size_t top = static_cast<std::size_t>(std::max_element(level_z.begin(), level_z.end()) - level_z.begin());
  const double top_fitted = median_of(fitted[top]), top_started = median_of(started[top]);
  double squares = 0.0;
  for (std::size_t k = 0; k < count; ++k) {
    ZStepLevel level;
    level.nozzle_z_mm = level_z[k];
    level.frames = static_cast<int>(frames[k].size());
    level.rows = static_cast<int>(residuals[k].size());
    if (level.rows == 0)
      throw DataError("z-step calibration: every row of the level at nozzle Z " + std::to_string(level_z[k]) +
                      " mm disagrees with the others");
    level.residual_mm = median_of(residuals[k]);
    level.known_height_mm = level_z[top] - level_z[k];
    level.fitted_height_mm = top_fitted - median_of(fitted[k]);
    level.start_height_mm = top_started - median_of(started[k]);
    squares += level.residual_mm * level.residual_mm;
    fit.levels.push_back(level);
  }
  std::sort(fit.levels.begin(), fit.levels.end(),
            [](const ZStepLevel& a, const ZStepLevel& b) { return a.nozzle_z_mm > b.nozzle_z_mm; });
  fit.level_misfit_mm = std::sqrt(squares / static_cast<double>(count));
}

}  // namespace

std::string ZStepFitOptions::check() const {
  if (std::string problem = camera.check(); !problem.empty()) return problem;
  if (std::string problem = mount.check(); !problem.empty()) return problem;
  if (!(start_camera_above_nozzle_mm > 0.0)) return "start_camera_above_nozzle_mm must be > 0";
  if (max_iterations < 1) return "max_iterations must be >= 1";
  if (!(outlier_sigmas >= 2.0)) return "outlier_sigmas must be >= 2";
  return {};
}

Eigen::Vector3d sheet_as_p(const LaserPlane& plane) {
  if (!(std::abs(plane.distance_mm) > 1e-9)) {
    throw ConfigError("laser plane: distance_mm is 0, the sheet passes through the camera");
  }
  return plane.normal_in_camera / plane.distance_mm;
}

ZStepFit fit_z_steps(const std::vector<ZStepFrame>& frames, const ZStepFitOptions& options) {
  if (std::string problem = options.check(); !problem.empty()) throw ConfigError("z-step fit options: " + problem);
  std::vector<double> level_z;
  std::vector<Observation> observations = observations_of(frames, options, level_z);
  check_levels(level_z);

  Parameters start;
  start.p = sheet_as_p(options.start_plane);
  start.above = options.start_camera_above_nozzle_mm;
  // The lit points' scan-axis coordinates relative to their mean, so that the slope does not trade against the
  // camera height.
  double axis_sum = 0.0, axis_min = INFINITY, axis_max = -INFINITY;
  for (const Observation& o : observations) {
    const double x = lit_axis_mm(o, depth_of(start.p, o.ray), 0.0);
    if (!std::isfinite(x)) throw DataError("z-step calibration: the profile's laser sheet is behind the camera");
    axis_sum += x;
    axis_min = std::min(axis_min, o.camera_axis_mm);
    axis_max = std::max(axis_max, o.camera_axis_mm);
  }
  const double axis_origin = axis_sum / static_cast<double>(observations.size());

  ZStepFit fit;
  fit.slope_fitted = axis_max - axis_min >= kSlopeSpan_mm;
  const int size = fit.slope_fitted ? 5 : 4;
  Parameters at = start;
  for (int round = 0; round < 3; ++round) {
    bool converged = false;
    fit.iterations += minimise(observations, at, axis_origin, size, options.max_iterations, converged);
    fit.converged = converged;
    fit.rows_rejected = reject_outliers(observations, at, axis_origin, options.outlier_sigmas);
  }
  bool converged = false;
  fit.iterations += minimise(observations, at, axis_origin, size, options.max_iterations, converged);
  fit.converged = converged;
  if (!(at.p.norm() > 0.0) || !std::isfinite(at.above)) {
    throw DataError("z-step calibration: no laser sheet in front of the camera explains the levels");
  }

  fit.p = at.p;
  fit.plane.normal_in_camera = at.p.normalized();
  fit.plane.distance_mm = 1.0 / at.p.norm();
  fit.camera_above_nozzle_mm = at.above;
  fit.bed_slope = at.slope;

  // Covariance: sigma^2 (J^T J)^-1 with each frame's rows counted as one observation.
  Eigen::MatrixXd normal;
  Eigen::VectorXd gradient;
  normal_equations(observations, at, axis_origin, size, normal, gradient);
  fit.rows_used = static_cast<int>(observations.size()) - fit.rows_rejected;
  const double squares = cost_of(observations, at, axis_origin);
  fit.rms_residual_mm = std::sqrt(squares / std::max(1, fit.rows_used));
  const double variance = squares / std::max(1, fit.rows_used - size);
  const double correlated_rows = static_cast<double>(fit.rows_used) / static_cast<double>(frames.size());
  const Eigen::MatrixXd covariance = normal.inverse() * variance * correlated_rows;
  fit.p_covariance = covariance.topLeftCorner<3, 3>();
  fit.camera_above_nozzle_sigma_mm = std::sqrt(covariance(3, 3));

  const auto [low, high] = std::minmax_element(level_z.begin(), level_z.end());
  fit.min_depth_mm = *low + at.above;
  fit.max_depth_mm = *high + at.above;
  summarise_levels(fit, observations, level_z, at, start, axis_origin);
  return fit;
}

double ZStepFit::depth_mm(double column_px, double row_px, const CameraIntrinsics& camera) const {
  return depth_of(p, camera.ray_in_camera(column_px, row_px));
}

double ZStepFit::height_sigma_mm(double camera_depth_mm, double height_mm, double row_px,
                                 const CameraIntrinsics& camera) const {
  // The ray that meets the sheet at depth t on this row: p . (x, y, 1) = 1 / t, solved for x.
  const double y = (row_px - camera.cy_px) / camera.fy_px;
  const auto ray_at = [&](double t) { return Eigen::Vector3d((1.0 / t - p.y() * y - p.z()) / p.x(), y, 1.0); };
  const double bed_depth = camera_depth_mm, surface_depth = camera_depth_mm - height_mm;
  if (!(surface_depth > 0.0) || !(std::abs(p.x()) > 0.0)) return kNaN;
  // height = t_bed - t_surface; dt/dp = -t^2 u.
  const Eigen::Vector3d gradient =
      -bed_depth * bed_depth * ray_at(bed_depth) + surface_depth * surface_depth * ray_at(surface_depth);
  const double variance = gradient.dot(p_covariance * gradient) + level_misfit_mm * level_misfit_mm;
  return std::sqrt(std::max(0.0, variance));
}

std::string ZStepFit::brief_report() const {
  std::ostringstream text;
  text << std::fixed << std::setprecision(3) << "sheet " << plane.distance_mm << " mm from the camera, normal ("
       << plane.normal_in_camera.x() << ", " << plane.normal_in_camera.y() << ", " << plane.normal_in_camera.z()
       << "); camera " << camera_above_nozzle_mm << " +- " << camera_above_nozzle_sigma_mm << " mm above the nozzle; ";
  if (slope_fitted) {
    text << "bed slope " << std::setprecision(5) << bed_slope << std::setprecision(3) << " along the scan; ";
  }
  text << levels.size() << " levels over camera depths " << std::setprecision(1) << min_depth_mm << "-" << max_depth_mm
       << " mm; RMS residual " << std::setprecision(4) << rms_residual_mm << " mm, level misfit " << level_misfit_mm
       << " mm";
  if (!converged) text << " (did not converge)";
  return text.str();
}

}  // namespace layerscan::inspect
