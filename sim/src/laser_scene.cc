#include "layerscan/sim/laser_scene.h"

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <random>
#include <vector>

#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"

namespace layerscan::sim {

std::string LaserCamera::check() const {
  if (width_px < 8 || height_px < 8) return "camera: width_px and height_px must be >= 8";
  if (!(focal_length_px > 0)) return "camera: focal_length_px must be > 0";
  if (!(sheet_angle_deg > 1 && sheet_angle_deg < 89)) return "camera: sheet_angle_deg must be in (1, 89)";
  if (!(baseline_mm > 0)) return "camera: baseline_mm must be > 0";
  if (const std::string problem = mount.check(); !problem.empty()) return problem;
  return {};
}

namespace {

constexpr double kPi = 3.14159265358979323846;

struct Ray {
  double x_mm, y_mm, z_mm;
};

}  // namespace

bool lit_point_for_row(const HeightField& surface, const CameraPose& pose, const LaserCamera& camera, double row_px,
                       double& x_mm, double& y_mm, double& z_mm, double& column_px) {
  const double cot = 1.0 / std::tan(camera.sheet_angle_deg * kPi / 180.0);
  const double f = camera.focal_length_px;
  const Eigen::Isometry3d bed_from_camera =
      camera.mount.bed_from_camera(Eigen::Vector3d(pose.x_mm, pose.y_mm, pose.height_mm));
  // Points of the sheet that image onto this row, parameterised by their height z: in the camera frame at depth
  // height - z, then on the bed.
  const auto point_at = [&](double z) {
    const double depth = pose.height_mm - z;
    const Eigen::Vector3d in_camera(-camera.baseline_mm + depth * cot + camera.sheet_offset_mm,
                                    (row_px - camera.cy_px) * depth / f, depth);
    const Eigen::Vector3d on_bed = bed_from_camera * in_camera;
    return Ray{on_bed.x(), on_bed.y(), z};
  };
  const auto under_surface = [&](double z) {
    const Ray p = point_at(z);
    return surface.height_mm(p.x_mm, p.y_mm) >= z;
  };
  // Light travels down the sheet from the emitter's side: the lit point is the highest z at which the sheet is
  // at or below the surface. Coarse search from the top, then bisection. The coarse heights are whole multiples
  // of the step, so what a frame shows does not depend on the tallest thing on the bed, and the step is finer
  // than the slivers the sheet cuts near an edge (at 0.05 mm, a 1 mm blob elsewhere made the sheet miss the top
  // of a strip along the demo's edge and light the wall 0.1-0.3 mm lower).
  const double top = std::min(surface.max_height_mm + 0.01, pose.height_mm * 0.95);
  constexpr double kStep = 0.01;
  double z_hit = -1.0;
  for (long step = static_cast<long>(std::floor(top / kStep)); step >= 0; --step) {
    const double z = static_cast<double>(step) * kStep;
    if (under_surface(z)) {
      double above = z + kStep;
      double below = z;
      for (int i = 0; i < 20; ++i) {
        const double middle = 0.5 * (above + below);
        (under_surface(middle) ? below : above) = middle;
      }
      z_hit = below;
      break;
    }
  }
  if (z_hit < 0.0) z_hit = 0.0;  // the bare bed
  const Ray hit = point_at(z_hit);
  // Use the surface's own height there (flat tops render exactly at their height).
  const double surface_height = std::max(0.0, surface.height_mm(hit.x_mm, hit.y_mm));
  const double z = std::abs(surface_height - z_hit) < 0.02 ? surface_height : z_hit;
  const Ray lit = point_at(z);

  // Camera occlusion: the view ray from the camera to the lit point must stay above the surface.
  constexpr int kSamples = 64;
  for (int i = 1; i < kSamples; ++i) {
    const double t = static_cast<double>(i) / kSamples;
    const double sx = pose.x_mm + t * (lit.x_mm - pose.x_mm);
    const double sy = pose.y_mm + t * (lit.y_mm - pose.y_mm);
    const double sz = pose.height_mm + t * (lit.z_mm - pose.height_mm);
    if (surface.height_mm(sx, sy) > sz + 0.05) return false;
  }
  x_mm = lit.x_mm;
  y_mm = lit.y_mm;
  z_mm = lit.z_mm;
  const Eigen::Vector3d lit_in_camera = bed_from_camera.inverse() * Eigen::Vector3d(lit.x_mm, lit.y_mm, lit.z_mm);
  column_px = camera.cx_px + f * lit_in_camera.x() / lit_in_camera.z();
  if (camera.mount.mirrored) column_px = (camera.width_px - 1) - column_px;  // as the flipped image shows it
  return column_px >= 0 && column_px < camera.width_px;
}

cv::Mat render_laser_frame(const HeightField& surface, const CameraPose& pose, const LaserCamera& camera,
                           const LaserAppearance& appearance, unsigned seed) {
  if (const auto problem = camera.check(); !problem.empty()) throw ConfigError(problem);
  if (!surface.height_mm) throw ConfigError("render_laser_frame: the height field has no function");
  const double responses[3] = {camera.blue_response, camera.green_response, camera.red_response};  // BGR
  const double ambient[3] = {appearance.ambient_other_channels, appearance.ambient_other_channels,
                             appearance.background};

  // Speckle draws from its own generator so the sensor noise is the same with and without it.
  std::mt19937 speckle_random(seed ^ 0x5bd1e995u);
  std::normal_distribution<double> speckle_noise(0.0, 1.0);
  const double speckle_memory = std::exp(-1.0 / std::max(appearance.speckle_length_px, 0.1));
  double speckle_state = speckle_noise(speckle_random);

  // The light on the sensor first (the stripe per row), then blur, then sensor noise and quantisation.
  cv::Mat1f light(camera.height_px, camera.width_px, 0.0f);
  const double sigma = std::max(appearance.stripe_sigma_px, 0.05);
  const double area_to_peak = sigma * std::sqrt(2.0 * kPi);
  for (int row = 0; row < camera.height_px; ++row) {
    float* profile = light[row];
    double x, y, z, column;
    if (lit_point_for_row(surface, pose, camera, row, x, y, z, column)) {
      double amplitude = appearance.peak_intensity * (z > 0.05 ? appearance.part_albedo : 1.0);
      if (appearance.speckle_contrast > 0.0) {
        // AR(1) along the rows keeps unit variance with the requested correlation length.
        speckle_state = speckle_memory * speckle_state +
                        std::sqrt(1.0 - speckle_memory * speckle_memory) * speckle_noise(speckle_random);
        amplitude *= std::max(0.0, 1.0 + appearance.speckle_contrast * speckle_state);
      }
      const int first = std::max(0, static_cast<int>(std::floor(column - 6 * sigma)));
      const int last = std::min(camera.width_px - 1, static_cast<int>(std::ceil(column + 6 * sigma)));
      for (int c = first; c <= last; ++c) {
        // Pixel c covers [c - 0.5, c + 0.5): integrate the Gaussian over it.
        const double lower = std::erf((c - 0.5 - column) / (sigma * std::sqrt(2.0)));
        const double upper = std::erf((c + 0.5 - column) / (sigma * std::sqrt(2.0)));
        profile[c] = static_cast<float>(amplitude * 0.5 * (upper - lower) * area_to_peak);
      }
    }
  }
  if (appearance.blur_sigma_px > 0.0) {
    cv::GaussianBlur(light, light, cv::Size(0, 0), appearance.blur_sigma_px, appearance.blur_sigma_px,
                     cv::BORDER_REPLICATE);
  }

  // Sensor noise for the whole frame at once (OpenCV's generator is several times faster than drawing each
  // sample from <random>, and the renderer runs for every snapshot of the virtual printer).
  cv::Mat3f sensor_noise(camera.height_px, camera.width_px);
  cv::RNG noise_random(seed);
  noise_random.fill(sensor_noise, cv::RNG::NORMAL, 0.0, std::max(appearance.noise_sigma, 0.0));
  cv::Mat frame(camera.height_px, camera.width_px, CV_8UC3);
  for (int row = 0; row < camera.height_px; ++row) {
    const float* profile = light[row];
    const auto* noise_row = sensor_noise.ptr<cv::Vec3f>(row);
    auto* pixels = frame.ptr<cv::Vec3b>(row);
    for (int c = 0; c < camera.width_px; ++c) {
      for (int channel = 0; channel < 3; ++channel) {
        const double value = ambient[channel] + responses[channel] * profile[c] + noise_row[c][channel];
        pixels[c][channel] = static_cast<std::uint8_t>(std::clamp(std::lround(value), 0l, 255l));
      }
    }
  }
  if (appearance.jpeg_quality > 0) {
    frame = decode_image(encode_jpeg(frame, appearance.jpeg_quality, "laser scene"), "laser scene", ImageRead::kColour);
  }
  return frame;
}

}  // namespace layerscan::sim
