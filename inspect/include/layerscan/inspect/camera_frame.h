// The scanner head's camera over the bed: the one place the frames are defined.
//
//   bed     X, Y along the machine's axes, Z up from the bed surface (mm). Right-handed.
//   camera  x along image columns (right), y along image rows (down the image), z along the optical axis, into
//           the scene (OpenCV's convention). Right-handed.
//
// The camera looks straight down: z points along -Z. Seen from above, with the mount at rotation 0:
//
//          image                                  bed, from above
//     (0,0) +-------> x  (columns)                  ^ Y
//           |                                       |
//           |                                       |
//           v y  (rows)                             +-------> X
//
// columns run along +X and rows along -Y, so bed_from_camera's rotation is diag(1, -1, -1), determinant +1. (A
// camera whose columns ran along +X *and* rows along +Y would be a mirror image, determinant -1: no real camera
// looks down that way.) `rotation_deg` turns the camera, and the laser fixed to it, about the optical axis in
// 90 degree steps, counter-clockwise seen from above: at 90 columns run along +Y and rows along +X. A camera that
// flips its image (a driver's flip setting, a mirror in the light path) is not a rotation: `mirrored` undoes the
// flip on the pixel column first, so the transform itself stays a proper rotation.
#pragma once

#include <Eigen/Geometry>
#include <string>

namespace layerscan::inspect {

struct CameraMount {
  int rotation_deg = 0;   // 0, 90, 180 or 270
  bool mirrored = false;  // the camera's image is flipped left to right

  std::string check() const;  // empty when valid, else names the field
  // The rotation of bed_from_camera: a proper rotation (determinant +1, checked).
  Eigen::Matrix3d bed_from_camera_rotation() const;
  // The camera with its optical centre at `camera_in_bed_mm`, looking straight down.
  Eigen::Isometry3d bed_from_camera(const Eigen::Vector3d& camera_in_bed_mm) const;
  // The column an unflipped camera would have seen (an image `width_px` wide); the column itself when not mirrored.
  double unmirrored_column_px(double column_px, int width_px) const;
};

}  // namespace layerscan::inspect
