#include "layerscan/inspect/triangulation.h"

#include <Eigen/Dense>
#include <cmath>
#include <limits>
#include <sstream>

namespace layerscan::inspect {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

std::string positive_field_error(const char* field, double value) {
  if (std::isfinite(value) && value > 0.0) return {};
  std::ostringstream message;
  message << field << " must be a finite number > 0 (got " << value << ")";
  return message.str();
}

// Brown-Conrady distortion of a normalised point (OpenCV's k1, k2, p1, p2, k3), and its Jacobian.
Eigen::Vector2d distort(const std::array<double, 5>& coefficients, const Eigen::Vector2d& undistorted,
                        Eigen::Matrix2d* jacobian) {
  const double k1 = coefficients[0], k2 = coefficients[1], p1 = coefficients[2], p2 = coefficients[3],
               k3 = coefficients[4];
  const double x = undistorted.x(), y = undistorted.y();
  const double r2 = x * x + y * y;
  const double radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
  const Eigen::Vector2d distorted(x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                                  y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y);
  if (jacobian != nullptr) {
    const double radial_by_r2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
    (*jacobian)(0, 0) = radial + 2.0 * x * x * radial_by_r2 + 2.0 * p1 * y + 6.0 * p2 * x;
    (*jacobian)(0, 1) = 2.0 * x * y * radial_by_r2 + 2.0 * p1 * x + 2.0 * p2 * y;
    (*jacobian)(1, 0) = 2.0 * x * y * radial_by_r2 + 2.0 * p1 * x + 2.0 * p2 * y;
    (*jacobian)(1, 1) = radial + 2.0 * y * y * radial_by_r2 + 6.0 * p1 * y + 2.0 * p2 * x;
  }
  return distorted;
}

bool has_distortion(const std::array<double, 5>& coefficients) {
  for (double coefficient : coefficients) {
    if (coefficient != 0.0) return true;
  }
  return false;
}

}  // namespace

std::string ReverseGeometry::check() const {
  if (auto error = positive_field_error("camera_to_bed_mm", camera_to_bed_mm); !error.empty()) return error;
  if (auto error = positive_field_error("baseline_mm", baseline_mm); !error.empty()) return error;
  if (auto error = positive_field_error("pixels_per_mm", pixels_per_mm); !error.empty()) return error;
  return {};
}

double ReverseGeometry::height_mm(double displacement_px) const {
  const double displacement_mm = displacement_px / pixels_per_mm;  // s, measured at the bed plane
  const double denominator = baseline_mm + displacement_mm;
  // s <= -d would put the surface at or beyond the camera plane: no physical height.
  if (!(denominator > 0.0)) return kNaN;
  return camera_to_bed_mm * displacement_mm / denominator;
}

double ReverseGeometry::displacement_px(double height_mm) const {
  const double denominator = camera_to_bed_mm - height_mm;
  if (!(denominator > 0.0)) return kNaN;  // at or above the camera
  return pixels_per_mm * baseline_mm * height_mm / denominator;
}

std::string CameraIntrinsics::check() const {
  std::ostringstream message;
  if (width_px <= 0) {
    message << "width_px must be > 0 (got " << width_px << ")";
    return message.str();
  }
  if (height_px <= 0) {
    message << "height_px must be > 0 (got " << height_px << ")";
    return message.str();
  }
  if (auto error = positive_field_error("fx_px", fx_px); !error.empty()) return error;
  if (auto error = positive_field_error("fy_px", fy_px); !error.empty()) return error;
  if (!std::isfinite(cx_px) || cx_px < 0.0 || cx_px > width_px) {
    message << "cx_px must lie within the image [0, " << width_px << "] (got " << cx_px << ")";
    return message.str();
  }
  if (!std::isfinite(cy_px) || cy_px < 0.0 || cy_px > height_px) {
    message << "cy_px must lie within the image [0, " << height_px << "] (got " << cy_px << ")";
    return message.str();
  }
  for (std::size_t i = 0; i < distortion.size(); ++i) {
    if (!std::isfinite(distortion[i])) {
      message << "distortion[" << i << "] must be finite (got " << distortion[i] << ")";
      return message.str();
    }
  }
  return {};
}

Eigen::Vector3d CameraIntrinsics::ray_in_camera(double column_px, double row_px) const {
  const Eigen::Vector2d distorted((column_px - cx_px) / fx_px, (row_px - cy_px) / fy_px);
  if (!has_distortion(distortion)) return {distorted.x(), distorted.y(), 1.0};
  // Newton's method on distort(u) = distorted, starting from the distorted point itself; converges in a few
  // steps for any lens whose distortion is monotonic over the image.
  Eigen::Vector2d undistorted = distorted;
  for (int iteration = 0; iteration < 50; ++iteration) {
    Eigen::Matrix2d jacobian;
    const Eigen::Vector2d residual = distort(distortion, undistorted, &jacobian) - distorted;
    const Eigen::Vector2d step = jacobian.partialPivLu().solve(residual);
    if (!step.allFinite()) break;
    undistorted -= step;
    if (step.norm() <= 1e-15 * (1.0 + undistorted.norm())) break;
  }
  return {undistorted.x(), undistorted.y(), 1.0};
}

Eigen::Vector2d CameraIntrinsics::project(const Eigen::Vector3d& point_in_camera) const {
  if (!(point_in_camera.z() > 0.0)) return {kNaN, kNaN};
  const Eigen::Vector2d undistorted = point_in_camera.head<2>() / point_in_camera.z();
  const Eigen::Vector2d distorted = distort(distortion, undistorted, nullptr);
  return {fx_px * distorted.x() + cx_px, fy_px * distorted.y() + cy_px};
}

std::optional<Eigen::Vector3d> LaserPlane::intersect(const Eigen::Vector3d& ray_direction) const {
  const double along_normal = normal_in_camera.dot(ray_direction);
  // A ray (nearly) in the plane's direction has no single intersection.
  if (std::abs(along_normal) <= 1e-12 * ray_direction.norm() * normal_in_camera.norm()) return std::nullopt;
  const double t = distance_mm / along_normal;
  if (!(t > 0.0) || !std::isfinite(t)) return std::nullopt;
  return t * ray_direction;
}

std::optional<Eigen::Vector3d> LaserTriangulator::point_in_camera(double column_px, double row_px) const {
  return plane.intersect(camera.ray_in_camera(column_px, row_px));
}

std::optional<double> LaserTriangulator::height_mm(double column_px, double row_px, double camera_height_mm) const {
  const auto point = point_in_camera(column_px, row_px);
  if (!point) return std::nullopt;
  return camera_height_mm - point->z();
}

LaserTriangulator triangulator_from_reverse_geometry(const ReverseGeometry& geometry, int width_px, int height_px,
                                                     double cx_px, double cy_px, double bed_line_column_px) {
  LaserTriangulator triangulator;
  CameraIntrinsics& camera = triangulator.camera;
  camera.width_px = width_px;
  camera.height_px = height_px;
  camera.fx_px = geometry.pixels_per_mm * geometry.camera_to_bed_mm;
  camera.fy_px = camera.fx_px;
  camera.cx_px = cx_px;
  camera.cy_px = cy_px;
  camera.distortion = {0, 0, 0, 0, 0};

  const double distance_to_bed = geometry.camera_to_bed_mm;
  // The bed point under the reference line, and the sheet's direction in the x-z plane: rising by D over a run
  // of d towards the emitter (smaller columns). The sheet contains the camera's y axis (the line runs along rows).
  const Eigen::Vector3d bed_point((bed_line_column_px - cx_px) / camera.fx_px * distance_to_bed, 0.0, distance_to_bed);
  const Eigen::Vector3d normal = Eigen::Vector3d(distance_to_bed, 0.0, -geometry.baseline_mm).normalized();
  triangulator.plane.normal_in_camera = normal;
  triangulator.plane.distance_mm = normal.dot(bed_point);
  return triangulator;
}

}  // namespace layerscan::inspect
