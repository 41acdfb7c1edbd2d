#include <catch2/catch.hpp>

#include <opencv2/imgproc.hpp>
#include <random>

#include "layerscan/inspect/deviation.h"

using namespace layerscan::inspect;

namespace {

constexpr double kCell = 0.2;
const GridGeometry kGrid{{100.0, 100.0}, kCell};  // a 40 x 40 mm window from (100, 100)

// A 20 x 20 mm block of `height` centred in the window; NaN (no material) around it.
cv::Mat1f expected_block(double height) {
  cv::Mat1f map(200, 200, std::numeric_limits<float>::quiet_NaN());
  map(cv::Rect(50, 50, 100, 100)).setTo(static_cast<float>(height));
  return map;
}

// The measurement of `truth` (NaN = bed) with noise; every cell is measured.
cv::Mat1f measure(const cv::Mat1f& truth, double noise = 0.03, unsigned seed = 1) {
  std::mt19937 random(seed);
  std::normal_distribution<float> gaussian(0.0f, static_cast<float>(noise));
  cv::Mat1f map(truth.size());
  for (int r = 0; r < truth.rows; ++r) {
    for (int c = 0; c < truth.cols; ++c) {
      map(r, c) = (std::isfinite(truth(r, c)) ? truth(r, c) : 0.0f) + gaussian(random);
    }
  }
  return map;
}

std::vector<Defect> of_type(const LayerComparison& comparison, DefectType type) {
  std::vector<Defect> found;
  for (const auto& defect : comparison.defects) {
    if (defect.type == type) found.push_back(defect);
  }
  return found;
}

}  // namespace

TEST_CASE("a clean layer has no defects and full coverage", "[deviation]") {
  const auto expected = expected_block(5.0);
  const auto comparison = compare_layer(measure(expected), expected, kGrid, DefectOptions{});
  CHECK(comparison.defects.empty());
  CHECK(comparison.coverage == Approx(1.0));
  CHECK(std::abs(comparison.median_deviation_mm) < 0.01);
  CHECK(comparison.median_abs_deviation_mm == Approx(0.03 * 0.6745).margin(0.005));
  CHECK(comparison.surface_area_mm2 == Approx(18.0 * 18.0).margin(1.0));  // 1 mm in from the outline
  CHECK(comparison.surface_median_abs_deviation_mm == Approx(0.03 * 0.6745).margin(0.005));
}

TEST_CASE("height accuracy is taken on solid surfaces, not on the flanks of beads", "[deviation]") {
  // A 20 x 20 mm top whose outer 0.6 mm (the rounded flanks of its perimeters) reads 0.15 mm low, and a
  // 1.2 mm band of perimeters around a hole that reads 0.1 mm low all over.
  const auto expected = expected_block(5.0);
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(50, 50, 100, 100)).setTo(4.85f);
  truth(cv::Rect(53, 53, 94, 94)).setTo(5.0f);
  const auto top = compare_layer(measure(truth, 0.01), expected, kGrid, DefectOptions{});
  CHECK(top.surface_median_abs_deviation_mm < 0.02);
  CHECK(top.surface_area_mm2 == Approx(18.0 * 18.0).margin(1.0));

  cv::Mat1f band = expected.clone();
  band(cv::Rect(56, 56, 88, 88)).setTo(std::numeric_limits<float>::quiet_NaN());
  cv::Mat1f low = band.clone();
  low(cv::Rect(50, 50, 100, 100)).setTo(4.9f);
  low(cv::Rect(56, 56, 88, 88)).setTo(std::numeric_limits<float>::quiet_NaN());
  const auto ring = compare_layer(measure(low, 0.01), band, kGrid, DefectOptions{});
  CHECK(ring.median_abs_deviation_mm == Approx(0.1).margin(0.01));
  CHECK(ring.surface_area_mm2 == 0.0);
  CHECK(ring.surface_median_abs_deviation_mm == 0.0);
}

TEST_CASE("missing material is found where it is, at its size", "[deviation]") {
  const auto expected = expected_block(5.0);
  auto truth = expected.clone();
  truth(cv::Rect(80, 60, 15, 10)).setTo(4.2f);  // 3 x 2 mm, 0.8 mm deep, at x 116-119, y 112-114
  const auto comparison = compare_layer(measure(truth), expected, kGrid, DefectOptions{});
  const auto missing = of_type(comparison, DefectType::kMissingMaterial);
  REQUIRE(missing.size() == 1);
  CHECK(comparison.defects.size() == 1);
  CHECK(missing[0].area_mm2 == Approx(6.0).epsilon(0.1));
  CHECK(missing[0].max_deviation_mm == Approx(-0.8).margin(0.12));
  CHECK(missing[0].bbox_mm[0] == Approx(115.9).margin(0.2));
  CHECK(missing[0].bbox_mm[1] == Approx(111.9).margin(0.2));
  CHECK(missing[0].bbox_mm[2] == Approx(118.9).margin(0.2));
  CHECK(missing[0].bbox_mm[3] == Approx(113.9).margin(0.2));
}

TEST_CASE("under-extrusion is a wide, shallow, grooved dip", "[deviation]") {
  const auto expected = expected_block(5.0);
  auto truth = expected.clone();
  // 6 x 6 mm at x 114-120, y 120-126: thin beads, a 0.2 mm groove 0.24 mm deep after every 0.4 mm of bead. No
  // cell is 0.4 mm low, the mean is 0.08 mm low.
  for (int row = 100; row < 130; ++row) {
    if (row % 3 == 0) truth(cv::Rect(70, row, 30, 1)).setTo(4.76f);
  }
  auto comparison = compare_layer(measure(truth, 0.02), expected, kGrid, DefectOptions{});
  REQUIRE(comparison.defects.size() == 1);
  const Defect& dip = comparison.defects[0];
  CHECK(dip.type == DefectType::kUnderExtrusion);
  CHECK(dip.centroid_mm.x() == Approx(116.9).margin(0.5));
  CHECK(dip.centroid_mm.y() == Approx(122.9).margin(0.5));
  CHECK(dip.area_mm2 > 9.0);
  CHECK(dip.area_mm2 < 36.0);
  CHECK(dip.mean_deviation_mm < -0.05);
  CHECK(to_string(dip.type) == "under_extrusion");

  SECTION("a uniform offset of the part is not a dip, nor is noise") {
    cv::Mat1f low = expected.clone();
    low.setTo(4.9f, low == low);  // NaN != NaN: only the part
    CHECK(compare_layer(measure(low, 0.03), expected, kGrid, DefectOptions{}).defects.empty());
  }
  SECTION("a whole top thinner than the part's first solid layers read is one") {
    cv::Mat1f low = expected.clone();
    low.setTo(4.9f, low == low);
    DefectOptions options;
    options.surface_baseline_mm = 0.0;  // the bottom layers read the model
    comparison = compare_layer(measure(low, 0.03), expected, kGrid, options);
    REQUIRE(comparison.defects.size() == 1);
    const Defect& whole = comparison.defects[0];
    CHECK(whole.type == DefectType::kUnderExtrusion);
    CHECK(whole.mean_deviation_mm == Approx(-0.1).margin(0.01));
    CHECK(whole.area_mm2 == Approx(18.0 * 18.0).margin(1.0));  // the solid surface, 1 mm in from the outline
    CHECK(whole.centroid_mm.x() == Approx(120.0).margin(0.3));
    options.surface_baseline_mm = -0.08;  // they read as low: an offset from the start (a Z offset), no defect
    CHECK(compare_layer(measure(low, 0.03), expected, kGrid, options).defects.empty());
    options.surface_baseline_mm = 0.0;
    options.min_under_extrusion_area_mm2 = 2 * 18.0 * 18.0 + 10.0;  // the surface is under half of it
    CHECK(compare_layer(measure(low, 0.03), expected, kGrid, options).defects.empty());
  }
  SECTION("the rim of a hole belongs to the hole") {
    auto hole = expected.clone();
    hole(cv::Rect(90, 90, 20, 20)).setTo(4.92f);  // a 4 x 4 mm shelf 0.08 mm low ...
    hole(cv::Rect(95, 95, 10, 10)).setTo(4.0f);   // ... around a 2 x 2 mm, 1 mm deep hole
    comparison = compare_layer(measure(hole, 0.02), expected, kGrid, DefectOptions{});
    REQUIRE(comparison.defects.size() == 1);
    CHECK(comparison.defects[0].type == DefectType::kMissingMaterial);
  }
  SECTION("one profile running along the groove between two beads is no dip; two profiles are") {
    DefectOptions options;
    options.scan_step_mm = 1.0;  // along X
    cv::Mat1f groove = expected.clone();
    groove(cv::Rect(60, 60, 5, 60)).setTo(4.82f);  // one profile's cells, 12 mm along a wall's beads
    CHECK(compare_layer(measure(groove, 0.01), expected, kGrid, options).defects.empty());
    groove(cv::Rect(60, 60, 10, 60)).setTo(4.82f);
    const auto two =
        of_type(compare_layer(measure(groove, 0.01), expected, kGrid, options), DefectType::kUnderExtrusion);
    CHECK(two.size() == 1);
  }
  SECTION("one profile deep in a groove beside a barely low surface is no dip") {
    DefectOptions options;
    options.scan_step_mm = 1.0;  // along X
    cv::Mat1f groove = expected.clone();
    groove(cv::Rect(50, 60, 40, 40)).setTo(4.98f);  // 8 x 8 mm, 0.02 mm low: a third of the threshold
    groove(cv::Rect(70, 60, 5, 40)).setTo(4.75f);   // one profile's cells in it, 0.25 mm low over 8 mm
    CHECK(of_type(compare_layer(measure(groove, 0.01), expected, kGrid, options), DefectType::kUnderExtrusion).empty());
    groove(cv::Rect(75, 60, 5, 40)).setTo(4.75f);  // its neighbour as well: two profiles
    CHECK(of_type(compare_layer(measure(groove, 0.01), expected, kGrid, options), DefectType::kUnderExtrusion).size() ==
          1);
  }
  SECTION("a row of pits across the profiles, 0.8 mm wide, is a line, not a thin layer") {
    DefectOptions options;
    options.scan_step_mm = 1.0;
    cv::Mat1f pits = expected.clone();
    pits(cv::Rect(60, 80, 50, 4)).setTo(4.65f);  // 10 mm along X, on every profile
    const auto dips = [&]() {
      return of_type(compare_layer(measure(pits, 0.01), expected, kGrid, options), DefectType::kUnderExtrusion).size();
    };
    CHECK(dips() == 0);
    pits(cv::Rect(60, 80, 50, 12)).setTo(4.8f);  // 2.4 mm across: a dip
    CHECK(dips() == 1);
  }
  SECTION("smaller than min_under_extrusion_area_mm2 is not reported") {
    DefectOptions options;
    options.min_under_extrusion_area_mm2 = 40.0;
    CHECK(compare_layer(measure(truth, 0.02), expected, kGrid, options).defects.empty());
  }
}

TEST_CASE("a blob beside the part is excess, lifted edges are warping", "[deviation]") {
  const auto expected = expected_block(5.0);
  auto truth = expected.clone();
  truth(cv::Rect(152, 95, 8, 8)).setTo(1.0f);   // a 1.6 x 1.6 mm, 1 mm high blob on the bed just outside the part
  truth(cv::Rect(50, 50, 100, 5)).setTo(6.0f);  // the front edge lifted by 1 mm over its 1 mm band
  const auto comparison = compare_layer(measure(truth), expected, kGrid, DefectOptions{});
  const auto excess = of_type(comparison, DefectType::kExcess);
  const auto warping = of_type(comparison, DefectType::kWarping);
  REQUIRE(excess.size() == 1);
  CHECK(excess[0].centroid_mm.x() == Approx(100 + 155.5 * kCell).margin(0.05));
  CHECK(excess[0].centroid_mm.y() == Approx(100 + 98.5 * kCell).margin(0.05));
  CHECK(excess[0].max_deviation_mm == Approx(1.0).margin(0.12));
  REQUIRE(warping.size() == 1);
  CHECK(warping[0].area_mm2 == Approx(20.0).epsilon(0.1));
}

TEST_CASE("a layer shift is registered, not reported as crescents", "[deviation]") {
  const auto expected = expected_block(5.0);
  cv::Mat1f truth(expected.size(), std::numeric_limits<float>::quiet_NaN());
  truth(cv::Rect(50 + 4, 50 - 2, 100, 100)).setTo(5.0f);  // shifted by (+0.8, -0.4) mm
  const auto comparison = compare_layer(measure(truth), expected, kGrid, DefectOptions{});
  const auto shifts = of_type(comparison, DefectType::kLayerShift);
  REQUIRE(shifts.size() == 1);
  CHECK(shifts[0].shift_mm.x() == Approx(0.8).margin(0.01));
  CHECK(shifts[0].shift_mm.y() == Approx(-0.4).margin(0.01));
  CHECK(comparison.defects.size() == 1);
}

TEST_CASE("a shift along the scan axis counts from one scan step on", "[deviation]") {
  const auto expected = expected_block(5.0);
  DefectOptions options;
  options.scan_step_mm = 1.0;
  options.scan_axis = layerscan::BedAxis::kX;  // profiles 1 mm apart along X
  cv::Mat1f along(expected.size(), std::numeric_limits<float>::quiet_NaN());
  along(cv::Rect(50 + 3, 50, 100, 100)).setTo(5.0f);  // 0.6 mm along X: where the samples fell
  auto comparison = compare_layer(measure(along), expected, kGrid, options);
  CHECK(of_type(comparison, DefectType::kLayerShift).empty());
  CHECK(comparison.shift_mm.x() == Approx(0.6).margin(0.01));  // still registered, and reported as the offset

  cv::Mat1f across(expected.size(), std::numeric_limits<float>::quiet_NaN());
  across(cv::Rect(50, 50 + 3, 100, 100)).setTo(5.0f);  // 0.6 mm across the scan axis (Y)
  REQUIRE(of_type(compare_layer(measure(across), expected, kGrid, options), DefectType::kLayerShift).size() == 1);

  cv::Mat1f far(expected.size(), std::numeric_limits<float>::quiet_NaN());
  far(cv::Rect(50 + 5, 50, 100, 100)).setTo(5.0f);  // one step along X
  const auto shifts = of_type(compare_layer(measure(far), expected, kGrid, options), DefectType::kLayerShift);
  REQUIRE(shifts.size() == 1);
  CHECK(shifts[0].shift_mm.x() == Approx(1.0).margin(0.01));
}

TEST_CASE("a detached part and a uniformly low part are told apart", "[deviation]") {
  const auto expected = expected_block(5.0);
  cv::Mat1f gone(expected.size(), std::numeric_limits<float>::quiet_NaN());
  auto comparison = compare_layer(measure(gone), expected, kGrid, DefectOptions{});
  REQUIRE(comparison.defects.size() == 1);
  CHECK(comparison.defects[0].type == DefectType::kDetachedPart);

  cv::Mat1f low = expected.clone();
  low(cv::Rect(50, 50, 100, 100)).setTo(4.4f);
  DefectOptions with_baseline;
  with_baseline.surface_baseline_mm = 0.0;  // a drift, not also an under-extrusion of the whole top
  comparison = compare_layer(measure(low), expected, kGrid, with_baseline);
  REQUIRE(comparison.defects.size() == 1);
  CHECK(comparison.defects[0].type == DefectType::kHeightDrift);
  CHECK(comparison.defects[0].mean_deviation_mm == Approx(-0.6).margin(0.02));

  cv::Mat1f slightly = expected.clone();
  slightly(cv::Rect(50, 50, 100, 100)).setTo(5.3f);  // too small for a region, large enough for drift
  comparison = compare_layer(measure(slightly), expected, kGrid, DefectOptions{});
  REQUIRE(comparison.defects.size() == 1);
  CHECK(comparison.defects[0].type == DefectType::kHeightDrift);
}

TEST_CASE("a detached part is found where only excess is judged (sparse infill)", "[deviation]") {
  const auto expected = expected_block(5.0);
  cv::Mat1b infill(expected.size(), static_cast<std::uint8_t>(0));
  infill(cv::Rect(50, 50, 100, 100)).setTo(255);  // the whole cross-section is sparse infill
  cv::Mat1f gone(expected.size(), std::numeric_limits<float>::quiet_NaN());
  auto comparison =
      compare_layer(measure(gone, 0.02), expected, kGrid, DefectOptions{}, cv::Mat1b(), cv::Mat1b(), infill);
  REQUIRE(comparison.defects.size() == 1);
  CHECK(comparison.defects[0].type == DefectType::kDetachedPart);
  CHECK(comparison.defects[0].area_mm2 == Approx(400.0).epsilon(0.05));
  CHECK(comparison.defects[0].centroid_mm.x() == Approx(100 + 99.5 * kCell).margin(0.2));

  // Gaps of sparse infill reach down to the bottom layers, never to the bed: not a detached part.
  cv::Mat1f gaps = expected.clone();
  gaps(cv::Rect(50, 50, 100, 100)).setTo(0.8f);
  comparison = compare_layer(measure(gaps, 0.02), expected, kGrid, DefectOptions{}, cv::Mat1b(), cv::Mat1b(), infill);
  CHECK(comparison.defects.empty());
}

TEST_CASE("a layer shift is registered on slopes that are not judged", "[deviation]") {
  // A 20 x 20 mm pyramid on a 1 mm base, its sides rising 0.5 mm per mm, all of it and 1 mm around it not
  // judged: the scan sees the layers below shifted by 0.6 mm in Y, the outline within the unjudged band.
  cv::Mat1f expected(200, 200, std::numeric_limits<float>::quiet_NaN());
  cv::Mat1f truth = expected.clone();
  for (int r = 50; r < 150; ++r) {
    for (int c = 50; c < 150; ++c) {
      const int inside = std::min({r - 50, 149 - r, c - 50, 149 - c});
      expected(r, c) = 1.0f + 0.5f * inside * static_cast<float>(kCell);
      truth(r + 3, c) = expected(r, c);
    }
  }
  cv::Mat1b not_judged(expected.size(), static_cast<std::uint8_t>(0));
  not_judged(cv::Rect(45, 45, 110, 110)).setTo(255);
  const auto comparison =
      compare_layer(measure(truth, 0.02), expected, kGrid, DefectOptions{}, cv::Mat1b(), not_judged);
  const auto shifts = of_type(comparison, DefectType::kLayerShift);
  REQUIRE(shifts.size() == 1);
  CHECK(shifts[0].shift_mm.x() == Approx(0.0).margin(0.01));
  CHECK(shifts[0].shift_mm.y() == Approx(0.6).margin(0.01));

  // Samples next to a step (the outlines across the scan axis, not judged) cannot place it: both walls read
  // 0.4 mm to the right, the flat top as it should be, is no shift.
  const auto block = expected_block(5.0);
  cv::Mat1f walls = block.clone();
  walls(cv::Rect(50, 50, 2, 100)).setTo(std::numeric_limits<float>::quiet_NaN());
  walls(cv::Rect(150, 50, 2, 100)).setTo(5.0f);
  cv::Mat1b outline(block.size(), static_cast<std::uint8_t>(0));
  outline(cv::Rect(48, 50, 5, 100)).setTo(255);
  outline(cv::Rect(148, 50, 5, 100)).setTo(255);
  const auto clean = compare_layer(measure(walls, 0.02), block, kGrid, DefectOptions{}, cv::Mat1b(), outline);
  CHECK(of_type(clean, DefectType::kLayerShift).empty());
}

TEST_CASE("a shift of a prismatic part shows as a ledge of the layers below", "[deviation]") {
  // The head lost 0.6 mm in Y three layers ago, the camera with it: the new layers stand where the model has
  // them, the old ones (0.6 mm lower) stick out as a 0.6 mm ledge along the -Y wall, which the scan places to
  // within a cell (Y is across the scan axis). Moving the whole expected block explains nothing.
  const auto expected = expected_block(5.0);
  DefectOptions options;
  options.scan_step_mm = 1.0;
  cv::Mat1f truth(expected.size(), std::numeric_limits<float>::quiet_NaN());
  truth(cv::Rect(50, 50 - 3, 100, 100)).setTo(4.4f);
  truth(cv::Rect(50, 50, 100, 100)).setTo(5.0f);
  const auto comparison = compare_layer(measure(truth, 0.02), expected, kGrid, options);
  const auto shifts = of_type(comparison, DefectType::kLayerShift);
  REQUIRE(shifts.size() == 1);
  CHECK(shifts[0].shift_mm.x() == Approx(0.0).margin(0.01));
  CHECK(shifts[0].shift_mm.y() == Approx(-0.6).margin(0.01));
  CHECK(comparison.defects.size() == 1);  // the ledge is the shift's, not an excess beside the part

  // Walls one cell wider than the model all round, and a 0.4 mm ledge of the first layer (an elephant's foot)
  // along one wall, are no shift.
  cv::Mat1f wide(expected.size(), std::numeric_limits<float>::quiet_NaN());
  wide(cv::Rect(49, 49, 102, 102)).setTo(5.0f);
  CHECK(of_type(compare_layer(measure(wide, 0.02), expected, kGrid, options), DefectType::kLayerShift).empty());
  // A round part whose +X outline reads up to 0.6 mm wide where the scan sees it, with the wall's shadow
  // beyond: a ledge there would lie mostly in the shadow, unseen, so it explains nothing.
  cv::Mat1f round(expected.size(), std::numeric_limits<float>::quiet_NaN());
  cv::Mat1f smeared = round.clone();
  for (int r = 0; r < round.rows; ++r) {
    for (int c = 0; c < round.cols; ++c) {
      const double radius = std::hypot(r - 100.0, c - 100.0) * kCell;
      if (radius <= 10.0) round(r, c) = smeared(r, c) = 5.0f;
      if (c > 100 && radius > 10.0 && radius <= 10.6) smeared(r, c) = 5.0f;
      if (c > 100 && radius > 10.0 && (c - 100) * kCell > 4.0) smeared(r, c) = -1.0f;  // shadow (below: NaN)
    }
  }
  cv::Mat1f seen = measure(smeared, 0.02);
  seen.setTo(std::numeric_limits<float>::quiet_NaN(), smeared == -1.0f);
  CHECK(of_type(compare_layer(seen, round, kGrid, options), DefectType::kLayerShift).empty());

  cv::Mat1f foot(expected.size(), std::numeric_limits<float>::quiet_NaN());
  foot(cv::Rect(50, 50 - 2, 100, 100)).setTo(0.2f);
  foot(cv::Rect(50, 50, 100, 100)).setTo(5.0f);
  CHECK(of_type(compare_layer(measure(foot, 0.02), expected, kGrid, options), DefectType::kLayerShift).empty());
}

// For the block of expected_block: the along-X distance of each cell off the block's -X / +X walls, within 3 mm
// on the rows the block spans (what expected_for_layer gives when each cell's sample is at its centre).
cv::Mat1f beyond_block_walls() {
  cv::Mat1f beyond(200, 200, std::numeric_limits<float>::quiet_NaN());
  for (int r = 50; r < 150; ++r) {
    for (int c = 35; c < 50; ++c) beyond(r, c) = static_cast<float>((c - 49.5) * kCell);
    for (int c = 150; c < 165; ++c) beyond(r, c) = static_cast<float>((c - 149.5) * kCell);
  }
  return beyond;
}

TEST_CASE("a shift along the scan axis shows as a ledge just off the walls facing it", "[deviation]") {
  // The head lost steps along X, the scan axis: the layers below stick out 0.5 mm beyond the -X wall, 0.6 mm
  // lower than the top. One profile lit that ledge 0.3 mm off the wall; the cells around it take its sample (and
  // near the wall, as on any wall along the scan axis, are not judged). Registration cannot place it: within half
  // a scan step of the wall.
  const auto expected = expected_block(5.0);
  DefectOptions options;
  options.scan_step_mm = 1.0;
  cv::Mat1b not_judged(expected.size(), static_cast<std::uint8_t>(0));
  not_judged.colRange(47, 53).setTo(255);
  not_judged.colRange(147, 153).setTo(255);
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(46, 50, 4, 100)).setTo(4.4f);  // out to a cell beyond those not judged: no excess, the shift's
  cv::Mat1f beyond = beyond_block_walls();
  beyond(cv::Rect(46, 50, 4, 100)).setTo(-0.3f);
  const auto comparison =
      compare_layer(measure(truth, 0.02), expected, kGrid, options, cv::Mat1b(), not_judged, cv::Mat1b(), beyond);
  const auto shifts = of_type(comparison, DefectType::kLayerShift);
  REQUIRE(shifts.size() == 1);
  CHECK(shifts[0].shift_mm.x() == Approx(-0.3).margin(0.01));  // at least: the ledge seen
  CHECK(shifts[0].shift_mm.y() == 0.0);
  CHECK(comparison.defects.size() == 1);
  // Without the samples' positions nothing tells the ledge from a wall placed within half a step.
  CHECK(of_type(compare_layer(measure(truth, 0.02), expected, kGrid, options, cv::Mat1b(), not_judged),
                DefectType::kLayerShift)
            .empty());

  // A shift found with `cells` (left, top, width, height) reading `height`, their samples `off_wall` mm off the
  // nearer wall along X (and `cells2` likewise, if given).
  const auto shift_with = [&](cv::Rect cells, float height, float off_wall, cv::Rect cells2 = {}, float off_wall2 = 0) {
    cv::Mat1f seen = expected.clone();
    cv::Mat1f off = beyond_block_walls();
    for (const auto& [rect, value] : {std::pair{cells, off_wall}, {cells2, off_wall2}}) {
      if (rect.area() == 0) continue;
      seen(rect).setTo(height);
      off(rect).setTo(value);
    }
    const auto compared =
        compare_layer(measure(seen, 0.02), expected, kGrid, options, cv::Mat1b(), not_judged, cv::Mat1b(), off);
    return !of_type(compared, DefectType::kLayerShift).empty();
  };
  CHECK(shift_with(cv::Rect(46, 50, 4, 100), 4.4f, -0.3f));
  // A seam's blob on a few lines is no ledge; nor are walls wider than the model on both sides, a bead's rounded
  // edge a few hundredths off the wall, an elephant's foot along it (too low), or the bare bed.
  CHECK_FALSE(shift_with(cv::Rect(48, 90, 2, 12), 4.8f, -0.3f));
  CHECK_FALSE(shift_with(cv::Rect(48, 50, 2, 100), 5.0f, -0.2f, cv::Rect(150, 50, 2, 100), 0.2f));
  CHECK_FALSE(shift_with(cv::Rect(46, 50, 4, 100), 4.4f, -0.05f));
  CHECK_FALSE(shift_with(cv::Rect(48, 50, 2, 100), 0.25f, -0.3f));
  CHECK_FALSE(shift_with(cv::Rect(), 0.0f, 0.0f));
}

TEST_CASE("a small part's shift across the scan axis shows as a ledge off the walls facing it", "[deviation]") {
  // A 6 x 6 mm part 1.2 mm high (a nut's top) whose head lost 0.5 mm along Y, across the scan axis: the layers
  // below, 1.0 mm high, stick out beyond its -Y wall as one rounded bead (0.8 mm, 0.1 and 0.3 mm off the wall).
  // Registration leaves out the cells that close to a wall, and the part has nothing else that moved.
  cv::Mat1f expected(200, 200, std::numeric_limits<float>::quiet_NaN());
  expected(cv::Rect(85, 85, 30, 30)).setTo(1.2f);
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(85, 83, 30, 2)).setTo(0.8f);
  cv::Mat1f across(expected.size(), std::numeric_limits<float>::quiet_NaN());
  for (int r = 70; r < 85; ++r) across.row(r).colRange(85, 115).setTo(static_cast<float>((r - 84.5) * kCell));
  for (int r = 115; r < 130; ++r) across.row(r).colRange(85, 115).setTo(static_cast<float>((r - 114.5) * kCell));
  DefectOptions options;
  options.scan_step_mm = 1.0;
  const auto compare = [&](const cv::Mat1f& seen, const cv::Mat1f& off) {
    return compare_layer(measure(seen, 0.02), expected, kGrid, options, cv::Mat1b(), cv::Mat1b(), cv::Mat1b(),
                         cv::Mat1f(), cv::Mat1f(), off);
  };
  const auto comparison = compare(truth, across);
  const auto shifts = of_type(comparison, DefectType::kLayerShift);
  REQUIRE(shifts.size() == 1);
  CHECK(shifts[0].shift_mm.x() == 0.0);
  CHECK(shifts[0].shift_mm.y() == Approx(-0.3).margin(0.01));                    // at least: the widest ledge seen
  CHECK(comparison.defects.size() == 1);                                         // the ledge is the shift's, not excess
  CHECK(of_type(compare(truth, cv::Mat1f()), DefectType::kLayerShift).empty());  // registration alone: none
  // The same bead on both sides is a wide wall, not a shift; nor is the clean part.
  truth(cv::Rect(85, 115, 30, 2)).setTo(0.8f);
  CHECK(of_type(compare(truth, across), DefectType::kLayerShift).empty());
  CHECK(compare(expected, across).defects.empty());
}

TEST_CASE("a shift along the scan axis under a step is fitted on the slopes of a cone", "[deviation]") {
  // A cone 10 mm in radius, 6 mm high (slope 0.6), centred in the window; the layers below the top are its slopes
  // (`bias`: its +X half reads that much high). The head lost 0.5 mm along X, the scan axis: cells cannot place
  // that, the model's slope at the samples can.
  const auto cone = [](double shift_x, double bias) {
    cv::Mat1f map(200, 200, std::numeric_limits<float>::quiet_NaN());
    for (int r = 0; r < map.rows; ++r) {
      for (int c = 0; c < map.cols; ++c) {
        const double radius = std::hypot(c * kCell - 20.0 - shift_x, r * kCell - 20.0);
        if (radius < 10.0) map(r, c) = static_cast<float>(0.6 * (10.0 - radius) + (c > 100 ? bias : 0.0));
      }
    }
    return map;
  };
  cv::Mat1f slope(200, 200, std::numeric_limits<float>::quiet_NaN());
  for (int r = 0; r < slope.rows; ++r) {
    for (int c = 0; c < slope.cols; ++c) {
      const double dx = c * kCell - 20.0, radius = std::hypot(dx, r * kCell - 20.0);
      if (radius > 0.3 && radius < 9.9) slope(r, c) = static_cast<float>(-0.6 * dx / radius);
    }
  }
  const cv::Mat1f expected = cone(0.0, 0.0);
  DefectOptions options;
  options.scan_step_mm = 1.0;
  const auto compare = [&](const cv::Mat1f& seen, const cv::Mat1f& slopes) {
    return compare_layer(seen, expected, kGrid, options, cv::Mat1b(), cv::Mat1b(), cv::Mat1b(), cv::Mat1f(), slopes);
  };
  const cv::Mat1f shifted = measure(cone(0.5, 0.0), 0.02);
  const auto shifts = of_type(compare(shifted, slope), DefectType::kLayerShift);
  REQUIRE(shifts.size() == 1);
  CHECK(shifts[0].shift_mm.x() == Approx(0.5).margin(0.05));
  CHECK(shifts[0].shift_mm.y() == 0.0);
  // Registration alone finds an offset under a step along the scan axis, which it cannot tell from sampling.
  CHECK(of_type(compare(shifted, cv::Mat1f()), DefectType::kLayerShift).empty());
  // A clean cone, and one whose +X half reads 0.05 mm high (its layers' staircase), are not shifted.
  CHECK(of_type(compare(measure(expected, 0.02), slope), DefectType::kLayerShift).empty());
  CHECK(of_type(compare(measure(cone(0.0, 0.05), 0.02), slope), DefectType::kLayerShift).empty());
  // Nor is a cone whose slopes are seen on a few cells only (5 mm2), however well they fit.
  cv::Mat1f few = cv::Mat1f(slope.size(), std::numeric_limits<float>::quiet_NaN());
  slope(cv::Rect(60, 95, 25, 5)).copyTo(few(cv::Rect(60, 95, 25, 5)));
  CHECK(of_type(compare(shifted, few), DefectType::kLayerShift).empty());
}

TEST_CASE("a height drift is judged over at least the smallest defect's area", "[deviation]") {
  // A pyramid's tip: 1 mm2 judged, 0.3 mm low (a drift's offset, a region's area too small).
  cv::Mat1f expected(200, 200, std::numeric_limits<float>::quiet_NaN());
  expected(cv::Rect(100, 100, 5, 5)).setTo(20.0f);
  cv::Mat1f tip = expected.clone();
  tip(cv::Rect(100, 100, 5, 5)).setTo(19.7f);
  CHECK(compare_layer(measure(tip, 0.01), expected, kGrid, DefectOptions{}).defects.empty());
  cv::Mat1f top = expected_block(20.0);
  cv::Mat1f low = top.clone();
  low(cv::Rect(50, 50, 100, 100)).setTo(19.7f);
  const auto comparison = compare_layer(measure(low, 0.01), top, kGrid, DefectOptions{});
  REQUIRE(comparison.defects.size() == 1);
  CHECK(comparison.defects[0].type == DefectType::kHeightDrift);
}

TEST_CASE("unmeasured cells are neither good nor bad", "[deviation]") {
  const auto expected = expected_block(5.0);
  auto measured = measure(expected);
  measured(cv::Rect(60, 60, 40, 40)).setTo(std::numeric_limits<float>::quiet_NaN());  // occluded, 8 x 8 mm
  const auto comparison = compare_layer(measured, expected, kGrid, DefectOptions{});
  CHECK(comparison.defects.empty());
  CHECK(comparison.coverage < 0.95);
  CHECK(comparison.coverage > 0.85);
}

TEST_CASE("comparison inputs are checked", "[deviation][badarg]") {
  const auto expected = expected_block(5.0);
  CHECK_THROWS_WITH(compare_layer(expected, expected, kGrid, DefectOptions{}, cv::Mat1b(), cv::Mat1b(), cv::Mat1b(),
                                  cv::Mat1f(10, 10, 0.0f)),
                    Catch::Contains("beyond-wall and slope maps"));
  DefectOptions no_share;
  no_share.min_ledge_share = 0;
  CHECK_THROWS_WITH(compare_layer(expected, expected, kGrid, no_share), Catch::Contains("min_ledge_share"));
  CHECK_THROWS(compare_layer(cv::Mat1f(10, 10, 0.0f), expected, kGrid, DefectOptions{}));
  DefectOptions bad;
  bad.min_depth_mm = 0;
  CHECK_THROWS(compare_layer(expected, expected, kGrid, bad));
}

TEST_CASE("a clog over walls and sparse infill is missing material, a sagging line is not", "[deviation][thin]") {
  // A 20 x 20 mm block of sparse infill (judged for excess only): lines 0.4 mm wide every 2 mm, across the scan
  // axis, laid at the top (5 mm); the gaps between them read 1.5 mm lower, as infill gaps do.
  const auto expected = expected_block(5.0);
  cv::Mat1b infill(expected.size(), static_cast<std::uint8_t>(0));
  infill(cv::Rect(50, 50, 100, 100)).setTo(255);
  cv::Mat1b lines(expected.size(), static_cast<std::uint8_t>(0));
  for (int column = 50; column < 150; column += 10) lines(cv::Rect(column, 50, 2, 100)).setTo(255);
  cv::Mat1f truth = expected.clone();
  truth(cv::Rect(50, 50, 100, 100)).setTo(3.5f);
  expected.copyTo(truth, lines);
  const auto compare = [&](const cv::Mat1f& surface) {
    return compare_layer(ComparisonMaps{measure(surface, 0.02), expected, cv::Mat1b(), cv::Mat1b(), infill, cv::Mat1f(),
                                        cv::Mat1f(), cv::Mat1f(), lines},
                         kGrid, DefectOptions{});
  };
  CHECK(compare(truth).defects.empty());

  // No material laid over a 6 x 6 mm patch for some layers: its lines read 1.2 mm low.
  cv::Mat1f clogged = truth.clone();
  cv::Mat1f patch = clogged(cv::Rect(70, 70, 30, 30));
  for (float& value : patch) value = std::min(value, 3.8f);
  const auto defects = of_type(compare(clogged), DefectType::kMissingMaterial);
  REQUIRE(defects.size() == 1);
  CHECK(defects[0].centroid_mm.x() == Approx(100 + 85 * kCell).margin(1.0));
  CHECK(defects[0].centroid_mm.y() == Approx(100 + 85 * kCell).margin(1.0));
  CHECK(defects[0].max_deviation_mm == Approx(-1.2).margin(0.1));

  // Lines that sag 0.4 mm (less than min_thin_depth_mm), or a line that reads nothing (in a shadow): no defect.
  cv::Mat1f sagging = truth.clone();
  cv::Mat1f sag = sagging(cv::Rect(70, 70, 30, 30));
  for (float& value : sag) value = value > 4.0f ? 4.6f : value;
  CHECK(compare(sagging).defects.empty());
  cv::Mat1f measured_shadow = measure(truth, 0.02);
  measured_shadow(cv::Rect(70, 70, 30, 30)).setTo(std::numeric_limits<float>::quiet_NaN());
  CHECK(compare_layer(ComparisonMaps{measured_shadow, expected, cv::Mat1b(), cv::Mat1b(), infill, cv::Mat1f(),
                                     cv::Mat1f(), cv::Mat1f(), lines},
                      kGrid, DefectOptions{})
            .defects.empty());
}

TEST_CASE("a real top's texture is not an under-extrusion, a dip deeper than the texture still is",
          "[deviation][texture]") {
  // Pillowing and bead ridges: a surface that wanders over millimetres with a robust spread of about 0.05 mm, as
  // the study's real staircase tops read (0.046-0.061 mm), plus speckle.
  const auto expected = expected_block(5.0);
  std::mt19937 random(7);
  std::normal_distribution<float> gaussian(0.0f, 1.0f);
  cv::Mat1f wander(expected.size());
  for (float& value : wander) value = gaussian(random);
  cv::GaussianBlur(wander, wander, cv::Size(0, 0), 1.0 / kCell);  // correlated over about 1 mm
  cv::Scalar mean, deviation;
  cv::meanStdDev(wander(cv::Rect(50, 50, 100, 100)), mean, deviation);
  wander = (wander - mean[0]) * (0.05 / deviation[0]);
  cv::Mat1f textured = expected + wander;  // NaN stays NaN off the part
  DefectOptions fixed_only;
  fixed_only.under_extrusion_texture_factor = 0.0;
  const auto dips = [&](const cv::Mat1f& surface, const DefectOptions& options) {
    return of_type(compare_layer(measure(surface, 0.01), expected, kGrid, options), DefectType::kUnderExtrusion);
  };
  // With the fixed 0.06 mm threshold alone, the texture's own hollows read as thin layers.
  CHECK_FALSE(dips(textured, fixed_only).empty());
  CHECK(dips(textured, DefectOptions{}).empty());
  // A 6 x 6 mm patch 0.25 mm thin on that surface is found.
  cv::Mat1f thin = textured.clone();
  thin(cv::Rect(70, 100, 30, 30)) -= 0.25f;
  const auto found = dips(thin, DefectOptions{});
  REQUIRE(found.size() == 1);
  CHECK(found[0].centroid_mm.x() == Approx(117.0).margin(1.0));
  CHECK(found[0].centroid_mm.y() == Approx(123.0).margin(1.0));
}
