#include "layerscan/inspect/triangulation.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <opencv2/calib3d.hpp>

namespace layerscan::inspect {
namespace {

using Catch::Matchers::Contains;

TEST_CASE("ReverseGeometry: the study's formula and its inverse", "[triangulation]") {
  const ReverseGeometry geometry;  // D = 80 mm, d = 37.3 mm, k = 10.6277 px/mm
  REQUIRE(geometry.check().empty());

  SECTION("known values") {
    CHECK(geometry.height_mm(0.0) == 0.0);
    // s = 10 mm: h = 80 * 10 / 47.3
    CHECK(geometry.height_mm(10.0 * 10.6277) == Approx(800.0 / 47.3).epsilon(1e-14));
    // Negative displacements (bed below the reference) give negative heights.
    CHECK(geometry.height_mm(-10.6277) == Approx(-80.0 / 36.3).epsilon(1e-14));
  }
  SECTION("round trip over the working range") {
    for (double height = -10.0; height <= 60.0; height += 0.37) {
      CHECK(geometry.height_mm(geometry.displacement_px(height)) == Approx(height).margin(1e-11));
    }
  }
  SECTION("outside the physical range there is no height") {
    CHECK(std::isnan(geometry.height_mm(-37.3 * 10.6277)));
    CHECK(std::isnan(geometry.displacement_px(80.0)));
  }
}

TEST_CASE("ReverseGeometry::check names the bad field", "[triangulation]") {
  ReverseGeometry geometry;
  geometry.camera_to_bed_mm = 0.0;
  CHECK_THAT(geometry.check(), Contains("camera_to_bed_mm"));
  geometry = ReverseGeometry{};
  geometry.baseline_mm = -1.0;
  CHECK_THAT(geometry.check(), Contains("baseline_mm"));
  geometry = ReverseGeometry{};
  geometry.pixels_per_mm = std::nan("");
  CHECK_THAT(geometry.check(), Contains("pixels_per_mm"));
}

TEST_CASE("CameraIntrinsics::check names the bad field", "[triangulation]") {
  CameraIntrinsics camera;
  REQUIRE(camera.check().empty());
  camera.fx_px = -5.0;
  CHECK_THAT(camera.check(), Contains("fx_px"));
  camera = CameraIntrinsics{};
  camera.width_px = 0;
  CHECK_THAT(camera.check(), Contains("width_px"));
  camera = CameraIntrinsics{};
  camera.cy_px = 900.0;
  CHECK_THAT(camera.check(), Contains("cy_px"));
  camera = CameraIntrinsics{};
  camera.distortion[4] = INFINITY;
  CHECK_THAT(camera.check(), Contains("distortion[4]"));
}

TEST_CASE("The study's formula is pinhole + laser plane with the sheet meeting the bed on the axis",
          "[triangulation]") {
  const ReverseGeometry geometry{80.0, 37.3, 10.6277};
  const double cx = 319.5, cy = 239.5;
  const LaserTriangulator triangulator = triangulator_from_reverse_geometry(geometry, 640, 480, cx, cy, cx);
  CHECK(triangulator.camera.fx_px == Approx(850.216));
  CHECK(triangulator.camera.check().empty());

  int compared = 0;
  for (double displacement = -150.0; displacement <= 300.0; displacement += 1.7) {
    for (double row : {0.0, 120.25, 239.5, 479.0}) {
      const auto height = triangulator.height_mm(cx - displacement, row, geometry.camera_to_bed_mm);
      REQUIRE(height.has_value());
      CHECK(*height == Approx(geometry.height_mm(displacement)).margin(1e-9));
      ++compared;
    }
  }
  CHECK(compared > 1000);

  SECTION("the bed line is at the principal point column") {
    const auto bed = triangulator.height_mm(cx, 17.0, geometry.camera_to_bed_mm);
    REQUIRE(bed.has_value());
    CHECK(*bed == Approx(0.0).margin(1e-12));
  }
  SECTION("heights move the line towards smaller columns") {
    const auto raised = triangulator.point_in_camera(cx - 50.0, cy);
    REQUIRE(raised.has_value());
    CHECK(geometry.camera_to_bed_mm - raised->z() > 0.0);
  }
}

TEST_CASE("With the sheet meeting the bed off axis the general model still triangulates exactly", "[triangulation]") {
  const ReverseGeometry geometry{80.0, 37.3, 10.6277};
  const LaserTriangulator triangulator = triangulator_from_reverse_geometry(geometry, 640, 480, 319.5, 239.5, 400.0);
  // A point on the sheet at a known height projects to a pixel that triangulates back to that height.
  for (double height = 0.0; height <= 40.0; height += 2.5) {
    const double z = geometry.camera_to_bed_mm - height;
    // Solve the plane for x at (y = 3 mm, z).
    const Eigen::Vector3d& n = triangulator.plane.normal_in_camera;
    const double x = (triangulator.plane.distance_mm - n.y() * 3.0 - n.z() * z) / n.x();
    const Eigen::Vector2d pixel = triangulator.camera.project({x, 3.0, z});
    const auto measured = triangulator.height_mm(pixel.x(), pixel.y(), geometry.camera_to_bed_mm);
    REQUIRE(measured.has_value());
    CHECK(*measured == Approx(height).margin(1e-9));
  }
  // The bed line is where it was put.
  const auto bed = triangulator.height_mm(400.0, 100.0, geometry.camera_to_bed_mm);
  REQUIRE(bed.has_value());
  CHECK(*bed == Approx(0.0).margin(1e-10));
}

TEST_CASE("project and ray_in_camera are inverse with Brown distortion", "[triangulation]") {
  CameraIntrinsics camera;
  camera.fx_px = 852.5;
  camera.fy_px = 848.0;
  camera.cx_px = 322.0;
  camera.cy_px = 236.0;
  auto distortion = GENERATE(std::array<double, 5>{0, 0, 0, 0, 0}, std::array<double, 5>{-0.28, 0.11, 0, 0, 0},
                             std::array<double, 5>{0.12, -0.05, 0.0015, -0.0008, 0.02},
                             std::array<double, 5>{-0.35, 0.18, -0.001, 0.002, -0.04});
  camera.distortion = distortion;
  REQUIRE(camera.check().empty());

  double worst_pixel_error = 0.0, worst_ray_error = 0.0;
  for (double row = 0.0; row <= 480.0; row += 24.0) {
    for (double column = 0.0; column <= 640.0; column += 32.0) {
      const Eigen::Vector3d ray = camera.ray_in_camera(column, row);
      CHECK(ray.z() == 1.0);
      const Eigen::Vector2d pixel = camera.project(ray * 73.0);  // any depth along the ray
      worst_pixel_error = std::max(worst_pixel_error, (pixel - Eigen::Vector2d(column, row)).norm());
    }
  }
  for (double y = -0.28; y <= 0.28; y += 0.04) {
    for (double x = -0.37; x <= 0.37; x += 0.05) {
      const Eigen::Vector2d pixel = camera.project({x * 50.0, y * 50.0, 50.0});
      const Eigen::Vector3d ray = camera.ray_in_camera(pixel.x(), pixel.y());
      worst_ray_error = std::max(worst_ray_error, (ray - Eigen::Vector3d(x, y, 1.0)).norm());
    }
  }
  CHECK(worst_pixel_error < 1e-9);
  CHECK(worst_ray_error < 1e-12);
}

TEST_CASE("Distortion matches OpenCV's Brown model at a known point", "[triangulation]") {
  CameraIntrinsics camera;
  camera.fx_px = 800.0;
  camera.fy_px = 800.0;
  camera.cx_px = 320.0;
  camera.cy_px = 240.0;
  camera.distortion = {0.1, 0.01, 0.001, 0.002, 0.0001};
  // x = 0.2, y = 0.1: r2 = 0.05, radial = 1 + 0.1*0.05 + 0.01*0.0025 + 0.0001*0.000125 = 1.0050250125
  // xd = 0.2*radial + 2*0.001*0.02 + 0.002*(0.05 + 0.08) = 0.2010050025 + 0.00004 + 0.00026
  // yd = 0.1*radial + 0.001*(0.05 + 0.02) + 2*0.002*0.02 = 0.10050250125 + 0.00007 + 0.00008
  const Eigen::Vector2d pixel = camera.project({0.2, 0.1, 1.0});
  CHECK(pixel.x() == Approx(320.0 + 800.0 * (0.2010050025 + 0.0003)).epsilon(1e-14));
  CHECK(pixel.y() == Approx(240.0 + 800.0 * (0.10050250125 + 0.00015)).epsilon(1e-14));
}

TEST_CASE("project agrees with cv::projectPoints and ray_in_camera with cv::undistortPoints", "[triangulation]") {
  CameraIntrinsics camera;
  camera.fx_px = 861.0;
  camera.fy_px = 857.5;
  camera.cx_px = 331.0;
  camera.cy_px = 270.0;
  camera.distortion = {-0.31, 0.14, 0.0012, -0.0007, -0.03};
  const cv::Matx33d camera_matrix(camera.fx_px, 0, camera.cx_px, 0, camera.fy_px, camera.cy_px, 0, 0, 1);
  const std::vector<double> distortion(camera.distortion.begin(), camera.distortion.end());

  std::vector<cv::Point3d> points;
  for (double y = -0.25; y <= 0.25; y += 0.05) {
    for (double x = -0.35; x <= 0.35; x += 0.07) points.emplace_back(x * 90.0, y * 90.0, 90.0);
  }
  std::vector<cv::Point2d> projected;
  cv::projectPoints(points, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), camera_matrix, distortion, projected);
  std::vector<cv::Point2d> undistorted;
  cv::undistortPoints(projected, undistorted, camera_matrix, distortion, cv::noArray(), cv::noArray(),
                      cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 200, 1e-15));
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Eigen::Vector2d pixel = camera.project({points[i].x, points[i].y, points[i].z});
    CHECK(pixel.x() == Approx(projected[i].x).margin(1e-9));
    CHECK(pixel.y() == Approx(projected[i].y).margin(1e-9));
    const Eigen::Vector3d ray = camera.ray_in_camera(projected[i].x, projected[i].y);
    CHECK(ray.x() == Approx(undistorted[i].x).margin(1e-9));
    CHECK(ray.y() == Approx(undistorted[i].y).margin(1e-9));
  }
}

TEST_CASE("The pinhole model gives the right height at any camera height", "[triangulation]") {
  // The camera and the laser ride on the head; the bed can be nearer or farther than during calibration.
  const ReverseGeometry geometry{80.0, 37.3, 10.6277};
  LaserTriangulator triangulator = triangulator_from_reverse_geometry(geometry, 640, 480, 319.5, 239.5, 319.5);
  triangulator.camera.distortion = {-0.2, 0.05, 0.0005, -0.0003, 0.0};
  for (double camera_height : {60.0, 80.0, 95.0, 120.0}) {
    for (double height : {0.0, 1.5, 4.69, 9.63, 14.55, 24.82}) {
      const double z = camera_height - height;  // the surface point's depth below the camera
      const Eigen::Vector3d& n = triangulator.plane.normal_in_camera;
      for (double y : {-10.0, 0.0, 12.0}) {
        const double x = (triangulator.plane.distance_mm - n.y() * y - n.z() * z) / n.x();
        const Eigen::Vector2d pixel = triangulator.camera.project({x, y, z});
        const auto measured = triangulator.height_mm(pixel.x(), pixel.y(), camera_height);
        REQUIRE(measured.has_value());
        CHECK(*measured == Approx(height).margin(1e-9));
      }
    }
  }
  SECTION("the study's formula is only right at the calibrated distance") {
    triangulator.camera.distortion = {0, 0, 0, 0, 0};
    const double camera_height = 95.0, height = 10.0;
    const Eigen::Vector3d& n = triangulator.plane.normal_in_camera;
    const double z = camera_height - height;
    const double x = (triangulator.plane.distance_mm - n.z() * z) / n.x();
    const Eigen::Vector2d pixel = triangulator.camera.project({x, 0.0, z});
    // The bed at 95 mm sees the line at a different column than at 80 mm, so the fixed formula is off.
    const Eigen::Vector2d bed_pixel = triangulator.camera.project(
        {(triangulator.plane.distance_mm - n.z() * camera_height) / n.x(), 0.0, camera_height});
    const double formula = geometry.height_mm(bed_pixel.x() - pixel.x());
    CHECK(std::abs(formula - height) > 0.5);
    CHECK(*triangulator.height_mm(pixel.x(), pixel.y(), camera_height) == Approx(height).margin(1e-9));
  }
}

TEST_CASE("Degenerate rays give no point", "[triangulation]") {
  LaserPlane plane;
  plane.normal_in_camera = Eigen::Vector3d(1.0, 0.0, -0.5).normalized();
  plane.distance_mm = plane.normal_in_camera.dot(Eigen::Vector3d(0.0, 0.0, 80.0));
  // Parallel to the plane.
  CHECK_FALSE(plane.intersect(Eigen::Vector3d(0.5, 0.3, 1.0)).has_value());
  // The plane lies behind the camera along this ray.
  LaserPlane behind;
  behind.normal_in_camera = {0.0, 0.0, 1.0};
  behind.distance_mm = -10.0;
  CHECK_FALSE(behind.intersect({0.1, 0.2, 1.0}).has_value());
  // A regular ray hits at the expected point.
  const auto hit = plane.intersect({0.0, 0.0, 1.0});
  REQUIRE(hit.has_value());
  CHECK((*hit - Eigen::Vector3d(0.0, 0.0, 80.0)).norm() < 1e-12);

  LaserTriangulator triangulator;
  triangulator.plane = plane;
  triangulator.camera.cx_px = 320.0;
  triangulator.camera.cy_px = 240.0;
  // Column where the ray (x, y, 1) has x = 0.5 * 1: parallel to the plane for any row.
  CHECK_FALSE(triangulator.point_in_camera(320.0 + 0.5 * triangulator.camera.fx_px, 100.0).has_value());
  CHECK_FALSE(triangulator.height_mm(320.0 + 0.5 * triangulator.camera.fx_px, 100.0, 80.0).has_value());
  // A point behind the camera cannot be projected.
  CHECK(std::isnan(triangulator.camera.project({1.0, 1.0, -5.0}).x()));
}

}  // namespace
}  // namespace layerscan::inspect
