// From a laser-line position in the image to a height above the bed.
//
// Two models:
//  * ReverseGeometry - the study's formula h = D*s/(d+s), s = displacement_px / k: camera looking straight down
//    from height D, laser emitter at baseline d beside it, sheet tilted so that it meets the bed under the
//    camera. Used for replaying legacy folders with the study's nominal geometry or a phantom calibration.
//  * Pinhole camera + laser plane in camera coordinates: a pixel's ray meets the plane in a 3-D point. This is
//    the model the in-situ job uses, because it is valid at any camera height (the camera rides on the head).
// ReverseGeometry is the special case of the second model where the sheet meets the bed on the optical axis
// (tests/inspect/triangulation_test.cc proves it).
//
// Camera frame: x along image columns (right), y along image rows (down), z along the optical axis (towards
// the bed). Units are mm and px throughout.
#pragma once

#include <Eigen/Core>
#include <array>
#include <optional>
#include <string>

namespace layerscan::inspect {

struct ReverseGeometry {
  double camera_to_bed_mm = 80.0;  // D
  double baseline_mm = 37.3;       // d
  double pixels_per_mm = 10.6277;  // k, image scale at the bed plane

  std::string check() const;  // empty when valid, else names the field
  // Height above the bed for a displacement from the reference line towards smaller columns
  // (displacement_px = reference_column_px - measured_column_px). Negative displacements give negative heights.
  // NaN when displacement_px / k <= -d (no physical surface).
  double height_mm(double displacement_px) const;
  // Inverse of height_mm; NaN for heights at or above the camera (height_mm >= D).
  double displacement_px(double height_mm) const;
};

// Pinhole camera with Brown-Conrady distortion (OpenCV's k1, k2, p1, p2, k3).
struct CameraIntrinsics {
  int width_px = 640;
  int height_px = 480;
  double fx_px = 850.0;
  double fy_px = 850.0;
  double cx_px = 319.5;
  double cy_px = 239.5;
  std::array<double, 5> distortion{0, 0, 0, 0, 0};

  std::string check() const;
  // Unit-free ray direction (x, y, 1) through pixel (column, row), distortion removed.
  Eigen::Vector3d ray_in_camera(double column_px, double row_px) const;
  // Pixel (column, row) of a camera-frame point with z > 0, distortion applied.
  Eigen::Vector2d project(const Eigen::Vector3d& point_in_camera) const;
};

// The laser sheet as a plane n . X = distance_mm in camera coordinates (n is a unit vector).
struct LaserPlane {
  Eigen::Vector3d normal_in_camera{1.0, 0.0, 0.0};
  double distance_mm = 0.0;

  // Intersection of the ray t * direction (t > 0) with the plane; nullopt when parallel or behind the camera.
  std::optional<Eigen::Vector3d> intersect(const Eigen::Vector3d& ray_direction) const;
};

// Camera + laser plane: where the stripe seen at a pixel lies in 3-D.
struct LaserTriangulator {
  CameraIntrinsics camera;
  LaserPlane plane;

  std::optional<Eigen::Vector3d> point_in_camera(double column_px, double row_px) const;
  // Height above a bed that lies `camera_height_mm` below the camera, for a camera looking straight down.
  std::optional<double> height_mm(double column_px, double row_px, double camera_height_mm) const;
};

// The study's geometry expressed in the general model: fx = fy = k * D, principal point at (cx, cy), and a sheet
// through the bed point seen at column `bed_line_column_px`, tilted by atan(D / d) to the bed, emitter on the
// side of smaller columns. With bed_line_column_px == cx the two models agree exactly.
LaserTriangulator triangulator_from_reverse_geometry(const ReverseGeometry& geometry, int width_px, int height_px,
                                                     double cx_px, double cy_px, double bed_line_column_px);

}  // namespace layerscan::inspect
