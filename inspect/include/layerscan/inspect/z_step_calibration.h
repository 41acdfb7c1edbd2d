// Fitting the in-situ triangulation from the printer's own Z: the head held over the bare bed at several known
// nozzle heights (the leadscrew is the reference, no phantom), the laser line seen in every image row at each.
// Raising the head by h is, for the camera, the bed lying h further away: the levels are flat surfaces of known
// height relative to the lowest, over the whole working range of the triangulation.
//
// Model (the in-situ one, triangulation.h): a pinhole camera with known intrinsics looking straight down from
// camera_above_nozzle_mm above the nozzle tip; the laser sheet is the plane p . X = 1 in camera coordinates
// (p = normal / distance). The ray of a row's line pixel, u = (x, y, 1), meets the sheet at depth t = 1 / (p . u);
// over the bare bed that depth is the camera's height above the lit bed point:
//     t = z_nozzle + camera_above_nozzle_mm - slope * X_lit      (X_lit: the lit point's bed coordinate along the
//                                                                 scan axis, relative to the first observation)
// Unknowns: p (3), camera_above_nozzle_mm and, when the observations span head positions along the scan axis,
// the bed's slope along it. A slope across the scan axis (along the stripe) looks exactly like a tilt of the sheet
// from one head position; it stays in p, and the job's own bed reference takes it out.
//
// Uncertainty: the parameter covariance from the fit, with the rows of one frame counted as one observation (their
// errors are not independent: speckle and the line fit move neighbouring rows together), plus the misfit left per
// level (what the model does not explain, assumed to persist at every depth).
#pragma once

#include <Eigen/Core>
#include <string>
#include <vector>

#include "layerscan/common/bed_axis.h"
#include "layerscan/inspect/camera_frame.h"
#include "layerscan/inspect/triangulation.h"

namespace layerscan::inspect {

// One frame over the bare bed: where the head was (machine mm, from M114) and the line pixel of each row seen.
struct ZStepFrame {
  Eigen::Vector3d nozzle_mm = Eigen::Vector3d::Zero();
  std::vector<Eigen::Vector2d> line_px;  // (column, row), the column already un-mirrored (CameraMount)
};

struct ZStepFitOptions {
  CameraIntrinsics camera;                 // held fixed (from the chessboard calibration or the profile)
  CameraMount mount;                       // which bed axis the image columns run along
  Eigen::Vector2d camera_offset_mm{0, 0};  // camera axis beside the nozzle (scan_plan.camera_offset_mm)
  BedAxis scan_axis = BedAxis::kX;
  LaserPlane start_plane;  // the profile's sheet: the start of the iteration
  double start_camera_above_nozzle_mm = 75.0;
  int max_iterations = 50;
  double outlier_sigmas = 5.0;  // rows further than this many robust spreads from the fit are left out

  std::string check() const;
};

struct ZStepLevel {
  double nozzle_z_mm = 0.0;
  int frames = 0;
  int rows = 0;
  double residual_mm = 0.0;  // median of (fitted depth - leadscrew depth) over the level's rows
  // Height of this level above the lowest, as the bed-depth difference measured with the fit and with the start
  // geometry; the leadscrew says nozzle_z_mm - lowest nozzle Z.
  double known_height_mm = 0.0;
  double fitted_height_mm = 0.0;
  double start_height_mm = 0.0;
};

struct ZStepFit {
  LaserPlane plane;
  double camera_above_nozzle_mm = 0.0;
  double bed_slope = 0.0;     // along the scan axis (mm per mm); 0 and not fitted when slope_fitted is false
  bool slope_fitted = false;  // the observations spanned >= 5 mm along the scan axis
  Eigen::Vector3d p = Eigen::Vector3d::Zero();  // the sheet as p . X = 1
  Eigen::Matrix3d p_covariance = Eigen::Matrix3d::Zero();
  double camera_above_nozzle_sigma_mm = 0.0;
  double rms_residual_mm = 0.0;  // over the rows kept
  double level_misfit_mm = 0.0;  // RMS of the per-level median residuals
  int rows_used = 0;
  int rows_rejected = 0;
  int iterations = 0;
  bool converged = false;
  double min_depth_mm = 0.0;  // camera-to-bed depths the levels covered
  double max_depth_mm = 0.0;
  std::vector<ZStepLevel> levels;

  // Depth (camera z) at which the ray of pixel (column, row) meets the fitted sheet; NaN when it misses it.
  double depth_mm(double column_px, double row_px, const CameraIntrinsics& camera) const;
  // One standard deviation of a height measured with this fit, for a camera at `camera_depth_mm` above the bed
  // reference (both at the image row `row_px`) and a surface `height_mm` above that bed, seen from the same camera
  // height. Extrapolation shows: the value grows outside [min_depth_mm, max_depth_mm].
  double height_sigma_mm(double camera_depth_mm, double height_mm, double row_px, const CameraIntrinsics& camera) const;
  bool covers_depth(double depth_mm) const { return depth_mm >= min_depth_mm - 0.5 && depth_mm <= max_depth_mm + 0.5; }
  std::string brief_report() const;
};

// The sheet of the profile as p (p . X = 1): normal / distance. Throws ConfigError when the plane passes through
// the camera (distance 0).
Eigen::Vector3d sheet_as_p(const LaserPlane& plane);

// Throws DataError naming the problem: fewer than 3 distinct nozzle heights 2 mm apart in all, a frame without
// rows, or data that no sheet in front of the camera explains.
ZStepFit fit_z_steps(const std::vector<ZStepFrame>& frames, const ZStepFitOptions& options);

}  // namespace layerscan::inspect
