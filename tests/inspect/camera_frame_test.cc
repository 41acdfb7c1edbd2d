// The camera frame against a camera built independently: OpenCV's projection of a look-at camera over the bed.
#include "layerscan/inspect/camera_frame.h"

#include <catch2/catch.hpp>

#include <Eigen/LU>
#include <opencv2/calib3d.hpp>
#include <opencv2/core/eigen.hpp>
#include <vector>

#include "layerscan/inspect/triangulation.h"

using namespace layerscan::inspect;

namespace {

// A camera at `centre` looking straight down whose image "up" points along `up` on the bed (OpenCV frame: x right,
// y down, z forward), as a camera_from_bed rotation: rows are the camera axes in bed coordinates.
Eigen::Matrix3d look_down(const Eigen::Vector3d& up) {
  const Eigen::Vector3d forward(0, 0, -1);
  const Eigen::Vector3d down = -up;
  const Eigen::Vector3d right = down.cross(forward);
  Eigen::Matrix3d camera_from_bed;
  camera_from_bed.row(0) = right;
  camera_from_bed.row(1) = down;
  camera_from_bed.row(2) = forward;
  return camera_from_bed;
}

CameraIntrinsics study_camera() {
  CameraIntrinsics camera;
  camera.fx_px = camera.fy_px = 850.2;
  return camera;
}

// OpenCV's projection of bed points through the look-at camera.
std::vector<cv::Point2d> opencv_project(const std::vector<Eigen::Vector3d>& bed_points,
                                        const Eigen::Matrix3d& camera_from_bed, const Eigen::Vector3d& centre,
                                        const CameraIntrinsics& camera) {
  cv::Mat rotation, rvec;
  cv::eigen2cv(camera_from_bed, rotation);
  cv::Rodrigues(rotation, rvec);
  const Eigen::Vector3d t = -camera_from_bed * centre;
  const cv::Mat tvec = (cv::Mat_<double>(3, 1) << t.x(), t.y(), t.z());
  const cv::Mat k = (cv::Mat_<double>(3, 3) << camera.fx_px, 0, camera.cx_px, 0, camera.fy_px, camera.cy_px, 0, 0, 1);
  std::vector<cv::Point3d> points;
  for (const auto& p : bed_points) points.emplace_back(p.x(), p.y(), p.z());
  std::vector<cv::Point2d> pixels;
  cv::projectPoints(points, rvec, tvec, k, cv::noArray(), pixels);
  return pixels;
}

}  // namespace

TEST_CASE("camera frame: a camera looking down sees +X to the right and +Y up the image", "[camera_frame]") {
  const CameraMount mount;  // rotation 0, not mirrored
  const Eigen::Matrix3d rotation = mount.bed_from_camera_rotation();
  CHECK(rotation.determinant() == Approx(1.0));
  const Eigen::Vector3d centre(100, 100, 80);
  const CameraIntrinsics camera = study_camera();
  const Eigen::Isometry3d camera_from_bed = mount.bed_from_camera(centre).inverse();
  const Eigen::Vector2d middle = camera.project(camera_from_bed * Eigen::Vector3d(100, 100, 0));
  const Eigen::Vector2d right = camera.project(camera_from_bed * Eigen::Vector3d(105, 100, 0));
  const Eigen::Vector2d back = camera.project(camera_from_bed * Eigen::Vector3d(100, 105, 0));
  CHECK(middle.x() == Approx(camera.cx_px));
  CHECK(middle.y() == Approx(camera.cy_px));
  CHECK(right.x() > middle.x());  // +X: larger columns
  CHECK(right.y() == Approx(middle.y()));
  CHECK(back.y() < middle.y());  // +Y: up the image, smaller rows
  CHECK(back.x() == Approx(middle.x()));
}

TEST_CASE("camera frame: bed points projected by an independent camera are recovered at every rotation",
          "[camera_frame]") {
  const CameraIntrinsics camera = study_camera();
  const Eigen::Vector3d centre(60, 140, 92.5);
  const std::vector<Eigen::Vector3d> bed_points{{60, 140, 0}, {71.3, 133.2, 0.6}, {52, 150, 4.2}, {66, 128, 12.5}};
  // Image "up" on the bed for each quarter turn, counter-clockwise seen from above.
  const std::pair<int, Eigen::Vector3d> mounts[] = {
      {0, {0, 1, 0}}, {90, {-1, 0, 0}}, {180, {0, -1, 0}}, {270, {1, 0, 0}}};
  for (const auto& [rotation_deg, up] : mounts) {
    INFO("rotation " << rotation_deg);
    CameraMount mount;
    mount.rotation_deg = rotation_deg;
    const Eigen::Matrix3d camera_from_bed = look_down(up);
    CHECK((mount.bed_from_camera_rotation() - camera_from_bed.transpose()).norm() < 1e-12);
    const std::vector<cv::Point2d> pixels = opencv_project(bed_points, camera_from_bed, centre, camera);
    const Eigen::Isometry3d bed_from_camera = mount.bed_from_camera(centre);
    for (std::size_t i = 0; i < bed_points.size(); ++i) {
      // Back through the pixel to the point's known depth below the camera.
      const Eigen::Vector3d ray = camera.ray_in_camera(pixels[i].x, pixels[i].y);
      const double depth = centre.z() - bed_points[i].z();
      const Eigen::Vector3d recovered = bed_from_camera * (ray * depth);
      CHECK((recovered - bed_points[i]).norm() < 1e-9);
      // And forward: our projection is OpenCV's.
      const Eigen::Vector2d projected = camera.project(bed_from_camera.inverse() * bed_points[i]);
      CHECK(projected.x() == Approx(pixels[i].x).margin(1e-9));
      CHECK(projected.y() == Approx(pixels[i].y).margin(1e-9));
    }
  }
}

TEST_CASE("camera frame: a mirrored camera's column is unflipped, bad rotations are refused",
          "[camera_frame][badarg]") {
  CameraMount mount;
  mount.mirrored = true;
  CHECK(mount.unmirrored_column_px(0.0, 640) == 639.0);
  CHECK(mount.unmirrored_column_px(319.5, 640) == 319.5);
  CHECK(CameraMount{}.unmirrored_column_px(12.0, 640) == 12.0);
  mount.rotation_deg = 45;
  CHECK_THAT(mount.check(), Catch::Contains("rotation_deg must be 0, 90, 180 or 270"));
}
