// Fitting the study's reverse geometry to a phantom: flat levels of known height (a caliper-measured staircase)
// and the laser-line displacement measured on each.
//
// With k (px/mm at the bed) fixed, h = D * dp / (d * k + dp). Only D and the product d * k are observable, so k
// comes from the camera calibration and D, d are fitted. 1/h = (d * k / D) * (1 / dp) + 1 / D is linear in
// (d * k / D, 1 / D): that gives the start, then weighted least squares on the heights refines it. With exactly
// two levels the fit is exact and its residual checks nothing; the result says so.
#pragma once

#include <string>
#include <vector>

#include "layerscan/inspect/triangulation.h"

namespace layerscan::inspect {

struct PhantomLevel {
  double known_height_mm = 0.0;  // caliper height of the level above the bed
  double displacement_px = 0.0;  // robust (median) displacement of the level's cells from the bed line
  int sample_count = 1;          // cells behind the median; the weight of the level in the fit
};

struct PhantomFitOptions {
  double pixels_per_mm = 10.6277;  // k, held fixed (from the chessboard)
  int max_iterations = 100;

  std::string check() const;
};

struct PhantomLevelResidual {
  double known_height_mm = 0.0;
  double displacement_px = 0.0;
  double fitted_height_mm = 0.0;
  double residual_mm = 0.0;  // fitted - known
};

struct PhantomFit {
  ReverseGeometry geometry;
  std::vector<PhantomLevelResidual> levels;
  double rms_residual_mm = 0.0;   // weighted by sample_count
  bool residual_checked = false;  // false with two levels: the fit is exact, the residual is zero by construction
  int iterations = 0;
  bool converged = false;
  // Uncertainty, with each level one observation (the cells of a level share its systematic error): the
  // covariance of (D, d * k) from the levels' residuals, which only a third level can show; with two levels it is
  // not determined and height_sigma_mm is NaN.
  double covariance[2][2] = {{0, 0}, {0, 0}};
  double level_sigma_mm = 0.0;  // residual standard deviation of one level (n - 2 degrees of freedom)
  double min_known_height_mm = 0.0;
  double max_known_height_mm = 0.0;

  // One standard deviation of a height read with the fitted geometry (parameter uncertainty plus one level's
  // scatter); it grows outside [min_known_height_mm, max_known_height_mm], where the fit extrapolates.
  double height_sigma_mm(double height_mm) const;
  bool covers_height(double height_mm) const { return height_mm >= 0.0 && height_mm <= max_known_height_mm + 0.5; }
  std::string brief_report() const;
};

// Throws DataError (naming the level) for fewer than two levels, non-positive heights, displacements or counts,
// two levels at the same displacement, or data that no positive D, d can explain.
PhantomFit fit_phantom(const std::vector<PhantomLevel>& levels, const PhantomFitOptions& options);

}  // namespace layerscan::inspect
