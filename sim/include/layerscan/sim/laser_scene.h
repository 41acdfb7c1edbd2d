// Renders what the scanner head's camera sees: a red laser sheet falling on a height field, imaged by a
// pinhole camera looking straight down. This is the core of the virtual scanner; it also makes the bundled
// sample scans (`layerscan sample`) and test scenes with known geometry.
//
// Frames: inspect/camera_frame.h, the same as the measurement's. The camera sits at (camera_x, camera_y,
// camera_height) looking down, mounted as `mount` says (rotation 0: image columns along +X, rows along -Y). The
// laser emitter rides with the camera, `baseline_mm` towards the camera's -x (smaller columns) at the camera's
// height; its sheet contains the camera's y direction (the rows) and falls at the sheet angle towards +x: in the
// camera frame x(depth) = -baseline + depth / tan(angle) (+ sheet_offset_mm, a mount error). A surface at height
// h is lit nearer the emitter, which the camera sees at smaller columns: the study's reverse geometry (at 80 mm
// with 37.3 mm and 65 degrees the sheet meets the bed under the camera). A mirrored mount renders the frame
// flipped left to right, as such a camera delivers it.
#pragma once

#include <functional>
#include <opencv2/core.hpp>
#include <string>

#include "layerscan/inspect/camera_frame.h"

namespace layerscan::sim {

// The surface under the scanner: height above the bed at (x, y) in mm (0 for the bare bed), and an upper bound
// of that height (the renderer searches the sheet below it).
struct HeightField {
  std::function<double(double x_mm, double y_mm)> height_mm;
  double max_height_mm = 0.0;
};

struct LaserCamera {
  int width_px = 640;
  int height_px = 480;
  double focal_length_px = 850.2;  // 10.6277 px/mm at 80 mm, the study's scale
  double cx_px = 319.5;
  double cy_px = 239.5;
  double baseline_mm = 37.3;      // emitter beside the camera, towards -X
  double sheet_angle_deg = 65.0;  // to the bed
  double sheet_offset_mm = 0.0;   // extra shift of the sheet along the camera's x (a mount error); 0: ideal
  inspect::CameraMount mount;     // rotation about the optical axis, mirrored image
  // Red, green and blue response of the sensor to the laser (a bright red line clips to a white core).
  double red_response = 1.0;
  double green_response = 0.8;
  double blue_response = 0.8;

  std::string check() const;
};

struct LaserAppearance {
  double stripe_sigma_px = 1.6;   // Gaussian width of the imaged stripe
  double peak_intensity = 240.0;  // on the bare bed; values above 255 saturate
  double part_albedo = 0.9;       // relative brightness of the stripe on the part (z > 0.05 mm)
  double background = 6.0;        // ambient level of the red channel
  double ambient_other_channels = 4.0;
  double noise_sigma = 1.5;  // additive sensor noise (grey levels)
  int jpeg_quality = 0;      // > 0: round-trip through JPEG at this quality
  // Effects of a real head; at 0 the frame is exactly what it was without them.
  double speckle_contrast = 0.0;   // laser speckle: the stripe's brightness varies along it (std dev, relative)
  double speckle_length_px = 3.0;  // correlation length of the speckle along the stripe (rows)
  double blur_sigma_px = 0.0;      // optical blur (defocus) applied to the light before sensor noise
};

struct CameraPose {
  double x_mm = 0.0;
  double y_mm = 0.0;
  double height_mm = 80.0;  // above the bed
};

// One BGR frame. `seed` makes the noise reproducible.
cv::Mat render_laser_frame(const HeightField& surface, const CameraPose& pose, const LaserCamera& camera,
                           const LaserAppearance& appearance, unsigned seed);

// Where the sheet lights the surface for image row `row_px` (the first surface point along the sheet, shadowing
// included), as X, Y, Z in bed mm; returns false when the row sees no lit point (occluded or off the bed).
bool lit_point_for_row(const HeightField& surface, const CameraPose& pose, const LaserCamera& camera, double row_px,
                       double& x_mm, double& y_mm, double& z_mm, double& column_px);

}  // namespace layerscan::sim
