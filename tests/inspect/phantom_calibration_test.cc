#include "layerscan/inspect/phantom_calibration.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <random>

#include "layerscan/common/error.h"

namespace layerscan::inspect {
namespace {

using Catch::Matchers::Contains;

std::vector<PhantomLevel> levels_from(const ReverseGeometry& truth, const std::vector<double>& heights_mm) {
  std::vector<PhantomLevel> levels;
  for (double height : heights_mm) levels.push_back({height, truth.displacement_px(height), 400});
  return levels;
}

TEST_CASE("Phantom fit recovers a known geometry from exact observations", "[phantom]") {
  const ReverseGeometry truth{83.7, 35.1, 10.6277};
  PhantomFitOptions options;
  options.pixels_per_mm = truth.pixels_per_mm;

  SECTION("the staircase's three levels") {
    const PhantomFit fit = fit_phantom(levels_from(truth, {4.69, 9.63, 14.55}), options);
    CHECK(fit.geometry.camera_to_bed_mm == Approx(truth.camera_to_bed_mm).margin(1e-9));
    CHECK(fit.geometry.baseline_mm == Approx(truth.baseline_mm).margin(1e-9));
    CHECK(fit.geometry.pixels_per_mm == truth.pixels_per_mm);
    CHECK(fit.residual_checked);
    CHECK(fit.converged);
    CHECK(fit.rms_residual_mm < 1e-10);
    REQUIRE(fit.levels.size() == 3);
    CHECK(fit.levels[1].fitted_height_mm == Approx(9.63).margin(1e-10));
  }
  SECTION("two levels: exact, and the residual is not a check") {
    const PhantomFit fit = fit_phantom(levels_from(truth, {2.35, 20.10}), options);
    CHECK(fit.geometry.camera_to_bed_mm == Approx(truth.camera_to_bed_mm).margin(1e-9));
    CHECK(fit.geometry.baseline_mm == Approx(truth.baseline_mm).margin(1e-9));
    CHECK_FALSE(fit.residual_checked);
    CHECK_THAT(fit.brief_report(), Contains("not checked"));
    CHECK(std::isnan(fit.height_sigma_mm(10.0)));  // two levels show no scatter: the uncertainty is not known
  }
  SECTION("all six of the study's heights") {
    const PhantomFit fit = fit_phantom(levels_from(truth, {2.35, 4.69, 9.63, 14.55, 20.10, 24.82}), options);
    CHECK(fit.geometry.camera_to_bed_mm == Approx(truth.camera_to_bed_mm).margin(1e-9));
    CHECK(fit.geometry.baseline_mm == Approx(truth.baseline_mm).margin(1e-9));
  }
}

TEST_CASE("Phantom fit with noisy displacements stays close and reports the residual", "[phantom]") {
  const ReverseGeometry truth{80.0, 37.3, 10.6277};
  PhantomFitOptions options;
  std::mt19937 generator(7);
  std::normal_distribution<double> noise(0.0, 0.05);  // px: the median of a few hundred cells
  std::vector<PhantomLevel> levels = levels_from(truth, {2.35, 4.69, 9.63, 14.55, 20.10, 24.82});
  double worst_height_error = 0.0;
  for (PhantomLevel& level : levels) level.displacement_px += noise(generator);
  const PhantomFit fit = fit_phantom(levels, options);
  CHECK(fit.converged);
  CHECK(fit.residual_checked);
  CHECK(fit.geometry.camera_to_bed_mm == Approx(80.0).margin(1.0));
  CHECK(fit.geometry.baseline_mm == Approx(37.3).margin(0.5));
  // 0.05 px at ~4.7 px/mm (for h ~ 10 mm) is ~0.01 mm: the residuals stay at that level.
  CHECK(fit.rms_residual_mm < 0.03);
  CHECK(fit.rms_residual_mm > 0.0);
  for (const PhantomLevelResidual& level : fit.levels) {
    CHECK(std::abs(level.residual_mm) < 0.05);
    worst_height_error = std::max(
        worst_height_error,
        std::abs(fit.geometry.height_mm(truth.displacement_px(level.known_height_mm)) - level.known_height_mm));
  }
  CHECK(worst_height_error < 0.05);
  // The stated uncertainty covers the true error within the levels' range, and grows beyond it.
  for (const double height : {3.0, 12.0, 22.0}) {
    const double error = std::abs(fit.geometry.height_mm(truth.displacement_px(height)) - height);
    CHECK(error <= 3.0 * fit.height_sigma_mm(height));
  }
  CHECK(fit.covers_height(24.0));
  CHECK_FALSE(fit.covers_height(40.0));
  CHECK(fit.height_sigma_mm(40.0) > fit.height_sigma_mm(15.0));

  SECTION("the fit minimises the weighted height residual: nudging D or d only makes it worse") {
    const auto weighted_cost = [&](const ReverseGeometry& geometry) {
      double cost = 0.0;
      for (const PhantomLevel& level : levels) {
        const double r = geometry.height_mm(level.displacement_px) - level.known_height_mm;
        cost += level.sample_count * r * r;
      }
      return cost;
    };
    const double best = weighted_cost(fit.geometry);
    for (double delta : {-1e-3, 1e-3}) {
      ReverseGeometry nudged = fit.geometry;
      nudged.camera_to_bed_mm += delta;
      CHECK(weighted_cost(nudged) > best);
      nudged = fit.geometry;
      nudged.baseline_mm += delta;
      CHECK(weighted_cost(nudged) > best);
    }
  }
}

TEST_CASE("Phantom fit rejects data it cannot use, naming the level", "[phantom]") {
  const PhantomFitOptions options;
  CHECK_THROWS_AS(fit_phantom({{4.69, 20.0, 10}}, options), DataError);
  CHECK_THROWS_WITH(fit_phantom({{4.69, 20.0, 10}, {9.63, -3.0, 10}}, options),
                    Contains("level 2") && Contains("displacement"));
  CHECK_THROWS_WITH(fit_phantom({{0.0, 20.0, 10}, {9.63, 30.0, 10}}, options),
                    Contains("level 1") && Contains("known height"));
  CHECK_THROWS_WITH(fit_phantom({{4.69, 20.0, 0}, {9.63, 30.0, 10}}, options), Contains("sample_count"));
  CHECK_THROWS_WITH(fit_phantom({{4.69, 20.0, 10}, {9.63, 20.0, 10}}, options), Contains("do not differ"));
  // Heights that fall as the displacement grows: no camera explains that.
  CHECK_THROWS_WITH(fit_phantom({{9.63, 20.0, 10}, {4.69, 40.0, 10}}, options), Contains("no positive"));
  PhantomFitOptions bad;
  bad.pixels_per_mm = 0.0;
  CHECK_THAT(bad.check(), Contains("pixels_per_mm"));
}

}  // namespace
}  // namespace layerscan::inspect
