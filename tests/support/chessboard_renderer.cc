#include "chessboard_renderer.h"

#include <cmath>
#include <opencv2/imgproc.hpp>

namespace layerscan::testing {
namespace {

constexpr double kRadiansPerDegree = 3.14159265358979323846 / 180.0;

// The board texture: squares from -square to (corners) * square on each axis, plus the quiet zone.
cv::Mat board_texture(const ChessboardScene& scene, double& texture_origin_mm) {
  texture_origin_mm = -scene.square_mm - scene.quiet_zone_mm;  // board coordinate of texture pixel 0's edge
  const double extent_x_mm = (scene.board_columns + 1) * scene.square_mm + 2.0 * scene.quiet_zone_mm;
  const double extent_y_mm = (scene.board_rows + 1) * scene.square_mm + 2.0 * scene.quiet_zone_mm;
  const int width = static_cast<int>(std::ceil(extent_x_mm * scene.texture_pixels_per_mm));
  const int height = static_cast<int>(std::ceil(extent_y_mm * scene.texture_pixels_per_mm));
  cv::Mat texture(height, width, CV_32FC1);
  for (int row = 0; row < height; ++row) {
    const double y_mm = texture_origin_mm + (row + 0.5) / scene.texture_pixels_per_mm;
    const int square_row = static_cast<int>(std::floor(y_mm / scene.square_mm)) + 1;
    for (int column = 0; column < width; ++column) {
      const double x_mm = texture_origin_mm + (column + 0.5) / scene.texture_pixels_per_mm;
      const int square_column = static_cast<int>(std::floor(x_mm / scene.square_mm)) + 1;
      const bool on_squares = square_row >= 0 && square_row <= scene.board_rows && square_column >= 0 &&
                              square_column <= scene.board_columns;
      const bool dark = on_squares && (square_row + square_column) % 2 == 0;
      texture.at<float>(row, column) = static_cast<float>(dark ? scene.black : scene.white);
    }
  }
  return texture;
}

}  // namespace

Eigen::Matrix3d board_rotation(double tilt_deg, double tilt_axis_deg, double spin_deg) {
  const Eigen::Vector3d axis(std::cos(tilt_axis_deg * kRadiansPerDegree), std::sin(tilt_axis_deg * kRadiansPerDegree),
                             0.0);
  return (Eigen::AngleAxisd(tilt_deg * kRadiansPerDegree, axis) *
          Eigen::AngleAxisd(spin_deg * kRadiansPerDegree, Eigen::Vector3d::UnitZ()))
      .toRotationMatrix();
}

void centre_board_at(ChessboardScene& scene, const Eigen::Vector3d& centre_in_camera) {
  const Eigen::Vector3d centre_in_board(0.5 * (scene.board_columns - 1) * scene.square_mm,
                                        0.5 * (scene.board_rows - 1) * scene.square_mm, 0.0);
  scene.board_origin_in_camera = centre_in_camera - scene.camera_from_board_rotation * centre_in_board;
}

cv::Mat render_chessboard(const ChessboardScene& scene) {
  double texture_origin_mm = 0.0;
  const cv::Mat texture = board_texture(scene, texture_origin_mm);
  const int s = scene.supersampling;
  const int width = scene.camera.width_px * s, height = scene.camera.height_px * s;
  const Eigen::Matrix3d& rotation = scene.camera_from_board_rotation;
  const Eigen::Vector3d normal = rotation.col(2);
  const double plane_distance = normal.dot(scene.board_origin_in_camera);

  cv::Mat map(height, width, CV_32FC2);
  for (int row = 0; row < height; ++row) {
    const double row_px = (row + 0.5) / s - 0.5;  // supersample centre in original pixel coordinates
    for (int column = 0; column < width; ++column) {
      const double column_px = (column + 0.5) / s - 0.5;
      const Eigen::Vector3d ray = scene.camera.ray_in_camera(column_px, row_px);
      const double along = normal.dot(ray);
      cv::Vec2f& target = map.at<cv::Vec2f>(row, column);
      target = {-1e6f, -1e6f};  // outside the texture: background
      if (std::abs(along) < 1e-12) continue;
      const double t = plane_distance / along;
      if (t <= 0.0) continue;
      const Eigen::Vector3d in_board = rotation.transpose() * (t * ray - scene.board_origin_in_camera);
      // Texture pixel centres sit at (index + 0.5) / resolution from the texture's edge.
      target = {static_cast<float>((in_board.x() - texture_origin_mm) * scene.texture_pixels_per_mm - 0.5),
                static_cast<float>((in_board.y() - texture_origin_mm) * scene.texture_pixels_per_mm - 0.5)};
    }
  }
  cv::Mat supersampled;
  cv::remap(texture, supersampled, map, cv::noArray(), cv::INTER_LINEAR, cv::BORDER_CONSTANT,
            cv::Scalar(scene.background));
  cv::Mat image;
  cv::resize(supersampled, image, cv::Size(scene.camera.width_px, scene.camera.height_px), 0, 0, cv::INTER_AREA);
  if (scene.noise_sigma > 0.0) {
    cv::Mat noise(image.size(), CV_32FC1);
    cv::RNG rng(scene.noise_seed);
    rng.fill(noise, cv::RNG::NORMAL, 0.0, scene.noise_sigma);
    image += noise;
  }
  cv::Mat result;
  image.convertTo(result, CV_8UC1);  // rounds and saturates
  return result;
}

std::vector<Eigen::Vector2d> chessboard_corners_px(const ChessboardScene& scene) {
  std::vector<Eigen::Vector2d> corners;
  for (int row = 0; row < scene.board_rows; ++row) {
    for (int column = 0; column < scene.board_columns; ++column) {
      const Eigen::Vector3d in_board(column * scene.square_mm, row * scene.square_mm, 0.0);
      corners.push_back(
          scene.camera.project(scene.camera_from_board_rotation * in_board + scene.board_origin_in_camera));
    }
  }
  return corners;
}

}  // namespace layerscan::testing
