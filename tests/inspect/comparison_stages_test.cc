// The stages of compare_layer one by one (comparison_stages.h).
#include <catch2/catch.hpp>

#include <limits>

#include "layerscan/inspect/comparison_stages.h"

using namespace layerscan::inspect;

namespace {

constexpr double kCell = 0.2;
const GridGeometry kGrid{{100.0, 100.0}, kCell};  // a 40 x 40 mm window from (100, 100)
constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

// A 20 x 20 mm block of `height` at x, y 110-130 mm (cells 50-149); NaN (no material) around it.
cv::Mat1f expected_block(double height) {
  cv::Mat1f map(200, 200, kNaN);
  map(cv::Rect(50, 50, 100, 100)).setTo(static_cast<float>(height));
  return map;
}

// Every cell measured exactly: `truth` with the bed (0) where it has no material.
cv::Mat1f measured_from(const cv::Mat1f& truth) {
  cv::Mat1f map = truth.clone();
  cv::patchNaNs(map, 0.0);
  return map;
}

ComparisonMaps maps_of(const cv::Mat1f& truth, const cv::Mat1f& expected) {
  ComparisonMaps maps;
  maps.measured_mm = measured_from(truth);
  maps.expected_mm = expected;
  return maps;
}

// The stages up to the statistics, as compare_layer runs them.
struct Staged {
  JudgementMasks masks;
  LayerShift shift;
  DeviationStatistics statistics;
};

Staged run_to_statistics(const ComparisonMaps& maps, const DefectOptions& options) {
  Staged staged;
  staged.masks = judgement_masks(maps, kGrid, options);
  staged.shift = find_layer_shift(maps, staged.masks, kGrid, options);
  staged.statistics = deviation_statistics(maps, staged.masks, staged.shift.registration, kGrid);
  return staged;
}

}  // namespace

TEST_CASE("judgement masks: the part, its margin, what is judged and what registers", "[comparison_stages]") {
  ComparisonMaps maps = maps_of(expected_block(5.0), expected_block(5.0));
  maps.not_judged = cv::Mat1b(200, 200, static_cast<std::uint8_t>(0));
  maps.not_judged(cv::Rect(60, 60, 10, 10)).setTo(255);
  maps.not_judged(cv::Rect(146, 90, 8, 20)).setTo(255);  // a band across the +X wall
  maps.excess_only = cv::Mat1b(200, 200, static_cast<std::uint8_t>(0));
  maps.excess_only(cv::Rect(100, 100, 10, 10)).setTo(255);
  DefectOptions options;
  options.scan_step_mm = 1.0;  // along X
  const JudgementMasks masks = judgement_masks(maps, kGrid, options);
  CHECK(cv::countNonZero(masks.part) == 100 * 100);
  // The 3 mm margin (15 cells) around the part is checked, no further.
  CHECK(masks.checked(100, 149 + 15) == 255);
  CHECK(masks.checked(100, 149 + 17) == 0);
  // Not-judged cells are not checked; excess-only ones are checked, not judged.
  CHECK(masks.checked_or_not(65, 65) == 255);
  CHECK(masks.checked(65, 65) == 0);
  CHECK(masks.checked(105, 105) == 255);
  CHECK(masks.judged(105, 105) == 0);
  CHECK(masks.judged(120, 120) == 255);
  // The whole-model registration takes the checked cells, and the not-judged ones too where the expected surface
  // is no step within 0.4 mm (2 cells): on the flat top, not beside the step between cells 149 and 150 (+X wall).
  CHECK(masks.registered(100, 80) == 255);
  CHECK(masks.registered(65, 65) == 255);
  CHECK(masks.registered(100, 146) == 255);
  CHECK(masks.registered(100, 147) == 0);
  CHECK(masks.registered(100, 152) == 0);
  CHECK(masks.registered(100, 153) == 255);
  // It leaves out the excess-only cells.
  CHECK(masks.registered(105, 105) == 0);
  // The ledge model: off a wall facing the scan axis (X), out to half a step more (0.4 + 0.5 mm, 5 cells); off a
  // wall facing across it, from the next cell on.
  CHECK(masks.ledge_registered(100, 155) == 0);
  CHECK(masks.ledge_registered(100, 156) == 255);
  CHECK(masks.ledge_registered(150, 100) == 0);
  CHECK(masks.ledge_registered(151, 100) == 255);
}

TEST_CASE("registration strategies: a moved block by the whole model, a ledge by the ledge model",
          "[comparison_stages]") {
  const cv::Mat1f expected = expected_block(5.0);
  DefectOptions options;
  SECTION("the whole block moved by (+1.0, -0.6) mm") {
    cv::Mat1f truth(200, 200, kNaN);
    truth(cv::Rect(55, 47, 100, 100)).setTo(5.0f);
    const ComparisonMaps maps = maps_of(truth, expected);
    const JudgementMasks masks = judgement_masks(maps, kGrid, options);
    const Registration whole = register_shift(maps, masks.registered, ShiftModel::kWhole, kGrid, options);
    CHECK(whole.accepted);
    CHECK(whole.dx_cells == 5);
    CHECK(whole.dy_cells == -3);
    CHECK(whole.cost_mm == Approx(0.0).margin(1e-6));
    const LayerShift shift = find_layer_shift(maps, masks, kGrid, options);
    CHECK(shift.shifted);
    CHECK(shift.registration.model == ShiftModel::kWhole);
    CHECK(shift.shift_mm.x() == Approx(1.0).margin(1e-9));
    CHECK(shift.shift_mm.y() == Approx(-0.6).margin(1e-9));
    CHECK_FALSE(shift.ledge_axis.has_value());
  }
  SECTION("the layers below moved by -0.6 mm in Y: a ledge along the -Y wall") {
    options.scan_step_mm = 1.0;
    cv::Mat1f truth(200, 200, kNaN);
    truth(cv::Rect(50, 47, 100, 100)).setTo(4.4f);
    truth(cv::Rect(50, 50, 100, 100)).setTo(5.0f);
    const ComparisonMaps maps = maps_of(truth, expected);
    const JudgementMasks masks = judgement_masks(maps, kGrid, options);
    const Registration ledge = register_shift(maps, masks.ledge_registered, ShiftModel::kLedge, kGrid, options);
    CHECK(ledge.accepted);
    CHECK(ledge.dx_cells == 0);
    CHECK(ledge.dy_cells == -3);
    CHECK_FALSE(register_shift(maps, masks.registered, ShiftModel::kWhole, kGrid, options).accepted);
    const LayerShift shift = find_layer_shift(maps, masks, kGrid, options);
    CHECK(shift.shifted);
    CHECK(shift.registration.model == ShiftModel::kLedge);
    CHECK(shift.shift_mm.y() == Approx(-0.6).margin(1e-9));
  }
  SECTION("a clean layer is not shifted") {
    const ComparisonMaps maps = maps_of(expected, expected);
    const LayerShift shift = find_layer_shift(maps, judgement_masks(maps, kGrid, options), kGrid, options);
    CHECK_FALSE(shift.shifted);
    CHECK(shift.shift_mm.norm() == 0.0);
  }
}

TEST_CASE("registration strategies: the ledge off the walls and the fit on slopes", "[comparison_stages]") {
  DefectOptions options;
  SECTION("samples 0.3 mm beyond the +X wall on every line of the part") {
    const cv::Mat1f expected = expected_block(5.0);
    cv::Mat1f truth = expected.clone();
    truth(cv::Rect(150, 50, 1, 100)).setTo(5.0f);  // the ledge: one cell of material beyond the wall
    ComparisonMaps maps = maps_of(truth, expected);
    maps.beyond_wall_mm = cv::Mat1f(200, 200, kNaN);
    maps.beyond_wall_mm(cv::Rect(150, 50, 1, 100)).setTo(0.3f);
    const JudgementMasks masks = judgement_masks(maps, kGrid, options);
    CHECK(ledge_off_walls(maps.measured_mm, expected, masks.part, masks.checked_or_not, maps.beyond_wall_mm,
                          layerscan::BedAxis::kX, options) == Approx(0.3).margin(1e-6));
    const LayerShift shift = find_layer_shift(maps, masks, kGrid, options);
    CHECK(shift.shifted);
    CHECK(shift.ledge_axis == layerscan::BedAxis::kX);
    CHECK(shift.shift_mm.x() == Approx(0.3).margin(1e-6));
    CHECK(shift.ledge_beyond(maps, options).data == maps.beyond_wall_mm.data);
    // Narrower than min_ledge_mm it is the scan's placement or the line's width at the wall, not a shift (a
    // sweep's job raises it by what its timing lets a profile stray).
    DefectOptions sweep = options;
    sweep.min_ledge_mm = 0.35;
    CHECK_FALSE(find_layer_shift(maps, masks, kGrid, sweep).shifted);
    // On a fifth of the lines or fewer it is a seam or a blob, not a ledge.
    maps.beyond_wall_mm(cv::Rect(150, 65, 1, 85)).setTo(kNaN);
    CHECK(ledge_off_walls(maps.measured_mm, expected, masks.part, masks.checked_or_not, maps.beyond_wall_mm,
                          layerscan::BedAxis::kX, options) == 0.0);
  }
  SECTION("a ramp of slope 0.5 read as moved by 0.6 mm along X") {
    cv::Mat1f expected(200, 200, kNaN), truth(200, 200, kNaN), slope(200, 200, kNaN);
    for (int row = 50; row < 150; ++row) {
      for (int column = 50; column < 150; ++column) {
        expected(row, column) = static_cast<float>(0.5 * (column - 40) * kCell);
        truth(row, column) = static_cast<float>(expected(row, column) - 0.5 * 0.6);
        slope(row, column) = 0.5f;
      }
    }
    cv::Mat1b cells(200, 200, static_cast<std::uint8_t>(0));
    cells(cv::Rect(50, 50, 100, 100)).setTo(255);
    const SlopeFit fit = fit_shift_on_slopes(measured_from(truth), expected, cells, slope, options);
    CHECK(fit.cells == 100 * 100);
    CHECK(fit.shift_mm == Approx(0.6).margin(1e-4));
    CHECK(fit.cost_before == Approx(0.3).margin(1e-4));
    CHECK(fit.cost_after == Approx(0.0).margin(1e-4));
  }
}

TEST_CASE("deviation statistics: after the shift, on the judged part and its solid surface", "[comparison_stages]") {
  const cv::Mat1f expected = expected_block(5.0);
  DefectOptions options;
  SECTION("a top 0.1 mm low, half of the window unmeasured") {
    cv::Mat1f truth = expected.clone();
    truth(cv::Rect(50, 50, 100, 100)).setTo(4.9f);
    ComparisonMaps maps = maps_of(truth, expected);
    maps.measured_mm(cv::Rect(0, 0, 200, 100)).setTo(kNaN);  // y < 120 unmeasured
    const Staged staged = run_to_statistics(maps, options);
    const DeviationStatistics& statistics = staged.statistics;
    CHECK(statistics.coverage == Approx(0.5).margin(0.01));
    CHECK(statistics.part.median == Approx(-0.1).margin(1e-5));
    CHECK(statistics.median_abs_deviation_mm == Approx(0.1).margin(1e-5));
    CHECK(statistics.measured_part_area_mm2 == Approx(20.0 * 10.0).margin(0.01));
    // The solid surface: 1 mm in from the outline, where measured.
    CHECK(statistics.surface_area_mm2 == Approx(18.0 * 9.0).margin(0.5));
    CHECK(statistics.surface_median_deviation_mm == Approx(-0.1).margin(1e-5));
    CHECK(std::isnan(statistics.deviation_mm(10, 10)));
  }
  SECTION("a block moved by (+0.8, -0.4) mm reads as the model once registered") {
    cv::Mat1f truth(200, 200, kNaN);
    truth(cv::Rect(54, 48, 100, 100)).setTo(5.0f);
    const Staged staged = run_to_statistics(maps_of(truth, expected), options);
    REQUIRE(staged.shift.registration.accepted);
    CHECK(staged.statistics.part.median == Approx(0.0).margin(1e-6));
    CHECK(staged.statistics.median_abs_deviation_mm == Approx(0.0).margin(1e-6));
  }
}

TEST_CASE("detached part: the bed shows through most of the footprint", "[comparison_stages]") {
  const cv::Mat1f expected = expected_block(5.0);
  DefectOptions options;
  const ComparisonMaps maps = maps_of(cv::Mat1f(200, 200, kNaN), expected);  // nothing but the bed
  const Staged staged = run_to_statistics(maps, options);
  const std::optional<Defect> detached =
      detached_part(maps, staged.masks, staged.statistics.deviation_mm, kGrid, options);
  REQUIRE(detached);
  CHECK(detached->type == DefectType::kDetachedPart);
  CHECK(detached->area_mm2 == Approx(400.0).margin(0.01));
  CHECK(detached->centroid_mm.x() == Approx(119.9).margin(0.01));  // cell centres 110 .. 129.8
  CHECK(detached->centroid_mm.y() == Approx(119.9).margin(0.01));
  CHECK(detached->max_deviation_mm == Approx(-5.0).margin(1e-6));
  // A hole down to the bed over a quarter of the part is not a detachment.
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(50, 50, 50, 50)).setTo(0.0f);
  const ComparisonMaps holed = maps_of(truth, expected);
  const Staged holed_staged = run_to_statistics(holed, options);
  CHECK_FALSE(detached_part(holed, holed_staged.masks, holed_staged.statistics.deviation_mm, kGrid, options));
}

TEST_CASE("region classification: missing material, excess and warping where they are", "[comparison_stages]") {
  const cv::Mat1f expected = expected_block(5.0);
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(80, 60, 15, 10)).setTo(4.2f);   // 3 x 2 mm, 0.8 mm deep, cells x 80-94, y 60-69
  truth(cv::Rect(152, 95, 8, 8)).setTo(1.0f);    // a 1.6 x 1.6 mm, 1 mm blob on the bed beside the part
  truth(cv::Rect(50, 145, 100, 5)).setTo(6.0f);  // the +Y edge lifted by 1 mm over its 1 mm band
  const ComparisonMaps maps = maps_of(truth, expected);
  DefectOptions options;
  options.min_area_mm2 = 2.0;
  const Staged staged = run_to_statistics(maps, options);
  const ThresholdRegions regions =
      classify_regions(maps, staged.masks, staged.statistics, staged.shift, false, kGrid, options);
  CHECK(cv::countNonZero(regions.low) == 150);
  REQUIRE(regions.defects.size() == 3);
  const Defect& missing = regions.defects[0];
  CHECK(missing.type == DefectType::kMissingMaterial);
  CHECK(missing.area_mm2 == Approx(6.0).margin(0.01));
  CHECK(missing.centroid_mm.x() == Approx(100 + 87 * kCell).margin(1e-6));
  CHECK(missing.centroid_mm.y() == Approx(100 + 64.5 * kCell).margin(1e-6));
  CHECK(missing.max_deviation_mm == Approx(-0.8).margin(1e-5));
  // The high regions in label order: the blob (first met scanning rows) and the lifted edge.
  CHECK(regions.defects[1].type == DefectType::kExcess);
  CHECK(regions.defects[1].centroid_mm.x() == Approx(100 + 155.5 * kCell).margin(1e-6));
  CHECK(regions.defects[1].area_mm2 == Approx(1.6 * 1.6).margin(0.01));
  CHECK(regions.defects[2].type == DefectType::kWarping);
  CHECK(regions.defects[2].area_mm2 == Approx(20.0).margin(0.01));
  // A detached part reports no missing regions.
  CHECK(classify_regions(maps, staged.masks, staged.statistics, staged.shift, true, kGrid, options).defects.size() ==
        2);
}

TEST_CASE("under-extrusion: a wide shallow dip, or a whole top below the baseline", "[comparison_stages]") {
  const cv::Mat1f expected = expected_block(5.0);
  DefectOptions options;
  const cv::Mat1b nothing_away(200, 200, static_cast<std::uint8_t>(0));
  SECTION("a 6 x 6 mm dip 0.15 mm low") {
    cv::Mat1f truth = expected.clone();
    truth(cv::Rect(70, 100, 30, 30)).setTo(4.85f);  // x 114-120, y 120-126
    const ComparisonMaps maps = maps_of(truth, expected);
    const Staged staged = run_to_statistics(maps, options);
    const std::vector<Defect> dips =
        under_extrusion(staged.statistics.deviation_mm, staged.masks, nothing_away, staged.statistics, kGrid, options);
    REQUIRE(dips.size() == 1);
    CHECK(dips[0].type == DefectType::kUnderExtrusion);
    CHECK(dips[0].centroid_mm.x() == Approx(116.9).margin(0.2));
    CHECK(dips[0].centroid_mm.y() == Approx(122.9).margin(0.2));
    // The dip's 36 mm2, widened where the 2 mm window still holds enough of it.
    CHECK(dips[0].area_mm2 > 30.0);
    CHECK(dips[0].area_mm2 < 49.0);
    CHECK(dips[0].max_deviation_mm == Approx(-0.15).margin(1e-5));
    // Next to a hole or a blob it is theirs.
    cv::Mat1b away = nothing_away.clone();
    away(cv::Rect(70, 100, 30, 30)).setTo(255);  // as if it were a hole found
    CHECK(
        under_extrusion(staged.statistics.deviation_mm, staged.masks, away, staged.statistics, kGrid, options).empty());
  }
  SECTION("a whole top 0.1 mm low against a baseline of 0") {
    cv::Mat1f truth = expected.clone();
    truth(cv::Rect(50, 50, 100, 100)).setTo(4.9f);
    const ComparisonMaps maps = maps_of(truth, expected);
    const Staged staged = run_to_statistics(maps, options);
    CHECK(under_extrusion(staged.statistics.deviation_mm, staged.masks, nothing_away, staged.statistics, kGrid,
                          options)
              .empty());  // no baseline: a uniform offset
    options.surface_baseline_mm = 0.0;
    const std::vector<Defect> whole =
        under_extrusion(staged.statistics.deviation_mm, staged.masks, nothing_away, staged.statistics, kGrid, options);
    REQUIRE(whole.size() == 1);
    CHECK(whole[0].mean_deviation_mm == Approx(-0.1).margin(1e-5));
    CHECK(whole[0].area_mm2 == Approx(18.0 * 18.0).margin(1.0));
    CHECK(whole[0].centroid_mm.x() == Approx(120.0).margin(0.3));
  }
}

TEST_CASE("height drift: a uniform offset no region explains", "[comparison_stages]") {
  const cv::Mat1f expected = expected_block(5.0);
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(50, 50, 100, 100)).setTo(5.3f);
  const ComparisonMaps maps = maps_of(truth, expected);
  DefectOptions options;
  const Staged staged = run_to_statistics(maps, options);
  const std::optional<Defect> drift = height_drift({}, staged.statistics, staged.masks.part, kGrid, options);
  REQUIRE(drift);
  CHECK(drift->type == DefectType::kHeightDrift);
  CHECK(drift->mean_deviation_mm == Approx(0.3).margin(1e-5));
  CHECK(drift->area_mm2 == Approx(400.0).margin(0.01));
  CHECK(drift->centroid_mm.x() == Approx(120.0).margin(0.3));
  Defect detached;
  detached.type = DefectType::kDetachedPart;
  CHECK_FALSE(height_drift({detached}, staged.statistics, staged.masks.part, kGrid, options));
  options.drift_threshold_mm = 0.35;
  CHECK_FALSE(height_drift({}, staged.statistics, staged.masks.part, kGrid, options));
}

TEST_CASE("the stages in order are compare_layer", "[comparison_stages]") {
  const cv::Mat1f expected = expected_block(5.0);
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(80, 60, 15, 10)).setTo(4.2f);
  const ComparisonMaps maps = maps_of(truth, expected);
  const LayerComparison comparison = compare_layer(maps, kGrid, DefectOptions{});
  REQUIRE(comparison.defects.size() == 1);
  CHECK(comparison.defects[0].type == DefectType::kMissingMaterial);
  CHECK(comparison.defects[0].area_mm2 == Approx(6.0).margin(0.01));
  CHECK(compare_layer(maps.measured_mm, maps.expected_mm, kGrid, DefectOptions{}).defects.size() == 1);
  ComparisonMaps bad = maps;
  bad.not_judged = cv::Mat1b(10, 10, static_cast<std::uint8_t>(0));
  CHECK_THROWS_WITH(compare_layer(bad, kGrid, DefectOptions{}),
                    Catch::Contains("not-judged and excess-only masks must have the size of the maps"));
}
