// Camera calibration from chessboard images (Zhang's method via cv::calibrateCamera), with a verdict on what
// the view set actually determines.
//
// The focal length is only observable through perspective: boards seen at clearly different tilts. A set of
// nearly fronto-parallel views (the study's 11 images) lets the focal length trade off against the board
// distance and the radial distortion, so OpenCV returns numbers such as fx = 6133 px, k2 = -5758 that fit the
// corners well and mean nothing. What such a set does determine is the image scale at the board plane (px/mm,
// from the corner spacing alone) and, roughly, where the principal point is. The result says which is which.
#pragma once

#include <array>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "layerscan/inspect/triangulation.h"

namespace layerscan::inspect {

struct CameraCalibrationOptions {
  int board_columns = 5;  // inner corners along a board row
  int board_rows = 5;     // inner corners along a board column
  double square_mm = 5.0;
  int min_views = 3;  // boards that must be found for a calibration

  // OpenCV's model: k1, k2, p1, p2, k3. Fixing terms helps weak view sets; the study used the full model.
  bool fix_k3 = false;
  bool zero_tangential = false;

  // Verdict thresholds: the focal length counts as determined only when all hold.
  double min_max_tilt_deg = 15.0;  // at least one board tilted this much against the image plane
  // At least one board whose depth changes by this fraction across it (focal-length free perspective measure).
  double min_perspective = 0.02;
  double max_relative_focal_std = 0.02;      // standard deviation of fx, fy over their value
  double max_abs_radial_coefficient = 10.0;  // |k1|, |k2|, |k3| beyond this is not a real lens
  double max_principal_point_std_px = 10.0;  // principal point counts as determined below this
  // When the focal length is not determined, the principal point is bounded by refitting with the focal length
  // held at values across [min, max] x image width (k1, k2 free): the radial pattern locates its centre.
  double sweep_min_focal_per_width = 0.5;  // ~90 deg horizontal field of view
  double sweep_max_focal_per_width = 3.0;  // ~19 deg
  int sweep_steps = 6;

  std::string check() const;  // empty when valid, else names the field
};

struct CalibrationView {
  std::string file;  // file name (or caller-given name for in-memory images)
  bool found = false;
  std::vector<cv::Point2f> corners_px;  // sub-pixel corners, row-major, when found
  double reprojection_error_px = 0.0;   // RMS over this view's corners with the fitted model
  double tilt_deg = 0.0;                // board plane against the image plane, from the fitted pose
  double perspective = 0.0;             // relative depth change across the board (independent of the focal length)
  double pixels_per_mm = 0.0;           // mean spacing of adjacent corners / square size
  // Scale along the image axes at the board centre (from the board-to-image homography): a displacement of the
  // (vertical) laser line is along x, so pixels_per_mm_x is the k of the reverse geometry.
  double pixels_per_mm_x = 0.0;
  double pixels_per_mm_y = 0.0;
};

// Standard deviations of the intrinsics (OpenCV's stdDeviationsIntrinsics), same order as CameraIntrinsics.
struct IntrinsicsDeviations {
  double fx_px = 0.0, fy_px = 0.0, cx_px = 0.0, cy_px = 0.0;
  std::array<double, 5> distortion{0, 0, 0, 0, 0};
};

// One refit with the focal length held fixed.
struct FixedFocalFit {
  double focal_px = 0.0;
  double rms_reprojection_error_px = 0.0;
  double cx_px = 0.0, cy_px = 0.0, cx_std_px = 0.0, cy_std_px = 0.0;
};

// Where the principal point can be, as a box in pixels, and what bounds it.
struct PrincipalPointRegion {
  double min_column_px = 0.0, max_column_px = 0.0, min_row_px = 0.0, max_row_px = 0.0;
  std::string bounded_by;
  std::vector<FixedFocalFit> fixed_focal_fits;  // the sweep behind the box, when the focal length is not determined
};

struct CalibrationVerdict {
  bool focal_length_determined = false;
  bool distortion_determined = false;
  bool principal_point_determined = false;
  std::vector<std::string> reasons;  // why something is not determined (empty when everything is)
};

struct CameraCalibrationResult {
  std::vector<CalibrationView> views;  // one per input image, in input order
  int views_used = 0;
  cv::Size image_size;

  // What cv::calibrateCamera returned; only meaningful as far as the verdict says.
  double rms_reprojection_error_px = 0.0;
  CameraIntrinsics intrinsics;
  IntrinsicsDeviations deviations;

  // Determined by any view set: the image scale at the board plane (the bed when the board lies on it).
  double pixels_per_mm = 0.0;
  double pixels_per_mm_std = 0.0;  // scatter of the per-view values
  double pixels_per_mm_x = 0.0;    // means of the per-view values along the image axes
  double pixels_per_mm_y = 0.0;
  PrincipalPointRegion principal_point;

  double max_tilt_deg = 0.0;
  double tilt_spread_deg = 0.0;  // largest angle between two board normals
  double max_perspective = 0.0;
  CalibrationVerdict verdict;

  std::string brief_report() const;  // one line
  std::string full_report() const;   // per-view table, fitted values, verdict
  nlohmann::json to_json() const;
};

struct CalibrationImage {
  std::string name;
  cv::Mat image;  // CV_8UC1 or CV_8UC3 (BGR)
};

// Calibrates from in-memory images. Throws DataError when fewer than options.min_views boards are found (the
// message lists the images and the board size looked for), ImageError when the images differ in size.
CameraCalibrationResult calibrate_camera(const std::vector<CalibrationImage>& images,
                                         const CameraCalibrationOptions& options);

// Reads every .jpg/.jpeg/.png/.bmp/.tif in `folder` (natural order) and calibrates. Throws FileError for a missing
// or empty folder, ImageError for an unreadable image, DataError as above; every message names the folder or file.
CameraCalibrationResult calibrate_camera_from_folder(const std::filesystem::path& folder,
                                                     const CameraCalibrationOptions& options);

}  // namespace layerscan::inspect
