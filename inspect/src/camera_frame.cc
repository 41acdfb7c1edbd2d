#include "layerscan/inspect/camera_frame.h"

#include <Eigen/LU>
#include <cmath>

#include "layerscan/common/check.h"

namespace layerscan::inspect {

std::string CameraMount::check() const {
  if (rotation_deg != 0 && rotation_deg != 90 && rotation_deg != 180 && rotation_deg != 270) {
    return "camera.mount.rotation_deg must be 0, 90, 180 or 270";
  }
  return {};
}

Eigen::Matrix3d CameraMount::bed_from_camera_rotation() const {
  LAYERSCAN_CHECK(check().empty(), check());
  // Rotation 0: columns along +X, rows along -Y, the optical axis along -Z.
  Eigen::Matrix3d looking_down;
  looking_down << 1, 0, 0,  //
      0, -1, 0,             //
      0, 0, -1;
  const Eigen::Matrix3d turn =
      Eigen::AngleAxisd(rotation_deg * M_PI / 180.0, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  Eigen::Matrix3d rotation = turn * looking_down;
  rotation = rotation.array().round().matrix();  // exact for quarter turns
  LAYERSCAN_CHECK(std::abs(rotation.determinant() - 1.0) < 1e-12, "bed_from_camera must be a proper rotation");
  return rotation;
}

Eigen::Isometry3d CameraMount::bed_from_camera(const Eigen::Vector3d& camera_in_bed_mm) const {
  Eigen::Isometry3d transform = Eigen::Isometry3d::Identity();
  transform.linear() = bed_from_camera_rotation();
  transform.translation() = camera_in_bed_mm;
  return transform;
}

double CameraMount::unmirrored_column_px(double column_px, int width_px) const {
  return mirrored ? (width_px - 1) - column_px : column_px;
}

}  // namespace layerscan::inspect
