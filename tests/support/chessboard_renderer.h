// Synthetic chessboard views with known intrinsics and pose, the ground truth for the camera calibration.
//
// A high-resolution board texture (squares plus a white quiet zone) is mapped into the image through the exact
// camera model: every supersampled pixel's ray (distortion removed) meets the board plane, the texture is sampled
// there, and the supersampled image is area-averaged down, so edges are anti-aliased the way a sensor integrates
// them. Without distortion this is exactly a homography warp.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <opencv2/core.hpp>
#include <vector>

#include "layerscan/inspect/triangulation.h"

namespace layerscan::testing {

struct ChessboardScene {
  inspect::CameraIntrinsics camera;
  int board_columns = 5;  // inner corners
  int board_rows = 5;
  double square_mm = 5.0;
  double quiet_zone_mm = 4.0;  // white border around the outer squares

  // Board frame: origin at the first inner corner, x along a row of corners, y along a column, z into the board.
  Eigen::Matrix3d camera_from_board_rotation = Eigen::Matrix3d::Identity();
  Eigen::Vector3d board_origin_in_camera{0.0, 0.0, 100.0};

  int supersampling = 4;
  double texture_pixels_per_mm = 60.0;
  double background = 100.0;  // grey level outside the board
  double black = 25.0;
  double white = 225.0;
  double noise_sigma = 0.0;  // additive Gaussian noise, grey levels
  std::uint64_t noise_seed = 1;
};

// Rotation that tilts the board by `tilt_deg` about an in-plane axis at `tilt_axis_deg` from the image x axis,
// after spinning it by `spin_deg` about the optical axis.
Eigen::Matrix3d board_rotation(double tilt_deg, double tilt_axis_deg, double spin_deg);

// Places the board so that its centre (the middle of the inner-corner grid) lies at `centre_in_camera`.
void centre_board_at(ChessboardScene& scene, const Eigen::Vector3d& centre_in_camera);

// CV_8UC1 image of the scene.
cv::Mat render_chessboard(const ChessboardScene& scene);

// True image positions of the inner corners, row-major (the order OpenCV reports for an upright board).
std::vector<Eigen::Vector2d> chessboard_corners_px(const ChessboardScene& scene);

}  // namespace layerscan::testing
