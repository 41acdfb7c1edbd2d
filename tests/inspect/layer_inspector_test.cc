#include "layerscan/inspect/layer_inspector.h"

#include <catch2/catch.hpp>

#include <cmath>
#include <limits>
#include <map>

#include "layerscan/common/error.h"
#include "layerscan/inspect/job_report.h"
#include "layerscan/inspect/scanner_profile.h"

using namespace layerscan;
using namespace layerscan::inspect;

namespace {

constexpr double kCell = 0.2;
const GridGeometry kGrid{{100.0, 100.0}, kCell};  // a 40 x 40 mm window from (100, 100)
constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

// A 20 x 20 mm block of `height` at x, y 110-130 mm (cells 50-149); NaN (no material) around it.
cv::Mat1f block(double height) {
  cv::Mat1f map(200, 200, kNaN);
  map(cv::Rect(50, 50, 100, 100)).setTo(static_cast<float>(height));
  return map;
}

// The scan of `truth`: every cell measured, the bed (0) where it has no material, plus `bed_offset_mm` everywhere.
MeasuredSurface measured_of(const cv::Mat1f& truth, double bed_offset_mm = 0.0) {
  cv::Mat1f heights = truth.clone();
  cv::patchNaNs(heights, 0.0);
  heights += bed_offset_mm;
  return {kGrid, heights, {}};
}

// An L-shaped first layer of `height` (asymmetric under every mirror): a 20 x 6 mm bar along X at y 110-116 and a
// 6 x 20 mm bar along Y at x 110-116; NaN (no material) around it.
cv::Mat1f l_shape(double height) {
  cv::Mat1f map(200, 200, kNaN);
  map(cv::Rect(50, 50, 100, 30)).setTo(static_cast<float>(height));
  map(cv::Rect(50, 50, 30, 100)).setTo(static_cast<float>(height));
  return map;
}

// The column where the study's scanner sees the laser on a surface `height_mm` above the bed, in image row `row`.
double column_for_height(const InSituScanner& scanner, double height_mm, double row) {
  const double depth = ScannerProfile{}.geometry.camera_to_bed_mm - height_mm;
  double low = 0.0;  // the surface rises towards smaller columns: depth grows with the column
  double high = scanner.triangulator.camera.width_px - 1.0;
  for (int i = 0; i < 60; ++i) {
    const double middle = 0.5 * (low + high);
    (scanner.triangulator.point_in_camera(middle, row)->z() < depth ? low : high) = middle;
  }
  return 0.5 * (low + high);
}

// What the scanner, its profile saying the camera does not flip, reads for a surface `height_mm` above the bed when
// the camera does flip its image left to right: the line's column mirrored (camera_frame.h), triangulated as is,
// taken from the bed as the same camera reads it (BedReference).
double flipped_reading_mm(double height_mm) {
  const InSituScanner scanner = InSituScanner::from_profile(ScannerProfile{});
  const double last_column = scanner.triangulator.camera.width_px - 1.0;
  const double distance = ScannerProfile{}.geometry.camera_to_bed_mm;
  const auto read = [&](double height) {
    const double seen = last_column - column_for_height(scanner, height, 240.0);
    return distance - scanner.triangulator.point_in_camera(seen, 240.0)->z();
  };
  return read(height_mm) - read(0.0);
}

// The scan of `truth` through a flipped camera (flipped_reading_mm for each height), the bed 0 where no material.
MeasuredSurface flipped_measured_of(const cv::Mat1f& truth) {
  cv::Mat1f heights = truth.clone();
  cv::patchNaNs(heights, 0.0);
  std::map<float, float> readings;
  for (auto& value : heights) {
    if (value == 0.0f) continue;
    if (!readings.count(value)) readings[value] = static_cast<float>(flipped_reading_mm(value));
    value = readings[value];
  }
  return {kGrid, heights, {}};
}

LayerResult layer_at(int index) {
  LayerResult layer;
  layer.id = ScanLayer::layer(index);
  layer.z_mm = 5.0;
  layer.scanned = true;
  return layer;
}

}  // namespace

TEST_CASE("wall cells are those a vertical wall runs through", "[layer_inspector]") {
  const cv::Mat1b walls = wall_cells(block(5.0), 0.4);
  CHECK(walls(100, 49) == 255);  // beside the -X wall
  CHECK(walls(100, 50) == 255);
  CHECK(walls(100, 51) == 0);
  CHECK(walls(100, 48) == 0);
  CHECK(walls(100, 100) == 0);
  // The ring of cells next to the step, one each side of it: 102 x 102 less 98 x 98.
  CHECK(cv::countNonZero(walls) == 102 * 102 - 98 * 98);
}

TEST_CASE("along the scan axis the cells within a step of a wall are not judged either", "[layer_inspector]") {
  const ExpectedLayer along_x = expected_from_heights(block(5.0), 0.4, 1, BedAxis::kX);
  CHECK(along_x.not_judged(100, 48) == 255);  // one more cell each side of the walls across X
  CHECK(along_x.not_judged(100, 51) == 255);
  CHECK(along_x.not_judged(100, 52) == 0);
  CHECK(along_x.not_judged(48, 100) == 0);  // the walls across Y keep their ring of one cell
  CHECK(along_x.not_judged(49, 100) == 255);
  // The ring, widened by one cell on both sides of each wall across X and at the corners along X.
  CHECK(cv::countNonZero(along_x.not_judged) == 104 * 102 - 96 * 98);
  const ExpectedLayer along_y = expected_from_heights(block(5.0), 0.4, 1, BedAxis::kY);
  CHECK(along_y.not_judged(48, 100) == 255);
  CHECK(along_y.not_judged(100, 48) == 0);
}

TEST_CASE("the layer inspector records the layer: maps, comparison, what is not judged", "[layer_inspector]") {
  LayerInspectorOptions options;
  LayerInspector inspector(options);
  cv::Mat1f truth = block(5.0);
  truth(cv::Rect(80, 60, 15, 10)).setTo(4.2f);  // 3 x 2 mm, 0.8 mm deep, at x 116-119, y 112-114
  const ExpectedLayer expected = expected_from_heights(block(5.0), options.defects.min_depth_mm);
  LayerResult layer = layer_at(7);
  const std::vector<bool> fresh = inspector.inspect(measured_of(truth), expected, layer);
  CHECK(layer.grid.origin_mm == kGrid.origin_mm);
  CHECK(layer.measured_mm(65, 85) == Approx(4.2));
  CHECK(std::isnan(layer.expected_mm(10, 10)));
  CHECK(cv::countNonZero(layer.not_judged) == cv::countNonZero(wall_cells(block(5.0), 0.4)));
  REQUIRE(layer.comparison.defects.size() == 1);
  const Defect& missing = layer.comparison.defects[0];
  CHECK(missing.type == DefectType::kMissingMaterial);
  CHECK(missing.area_mm2 == Approx(6.0).margin(0.01));
  CHECK(missing.centroid_mm.x() == Approx(117.4).margin(1e-6));
  CHECK(missing.centroid_mm.y() == Approx(112.9).margin(1e-6));
  CHECK(fresh == std::vector<bool>{true});
  CHECK(layer.notes.empty());
  REQUIRE(inspector.tracker().tracks().size() == 1);
  CHECK(inspector.tracker().tracks()[0].first_layer == 7);
}

TEST_CASE("the layer inspector keeps the first clean solid surface as the baseline", "[layer_inspector]") {
  LayerInspector inspector(LayerInspectorOptions{});
  const ExpectedLayer expected = expected_from_heights(block(5.0), 0.4);
  CHECK(std::isnan(inspector.surface_baseline_mm()));
  LayerResult first = layer_at(0);
  inspector.inspect(measured_of(block(5.02)), expected, first);
  CHECK(first.comparison.defects.empty());
  CHECK(inspector.surface_baseline_mm() == Approx(0.02).margin(1e-5));
  // A whole top 0.1 mm below that is an under-extrusion; the baseline is kept, not followed.
  LayerResult second = layer_at(1);
  inspector.inspect(measured_of(block(4.92)), expected, second);
  REQUIRE(second.comparison.defects.size() == 1);
  CHECK(second.comparison.defects[0].type == DefectType::kUnderExtrusion);
  CHECK(inspector.surface_baseline_mm() == Approx(0.02).margin(1e-5));
}

TEST_CASE("the layer inspector notes a bare bed that reads off 0", "[layer_inspector]") {
  LayerInspectorOptions options;
  options.bed_drift_limit_mm = 0.1;
  LayerInspector inspector(options);
  ExpectedLayer expected = expected_from_heights(block(5.0), 0.4);
  LayerResult layer = layer_at(3);
  inspector.inspect(measured_of(block(5.0), 0.125), expected, layer);
  REQUIRE(layer.notes.size() == 1);
  CHECK(layer.notes[0] ==
        "the bare bed around the part reads 0.125 mm: the bed reference may have drifted (re-scan it)");
  LayerResult within = layer_at(4);
  inspector.inspect(measured_of(block(5.0), 0.05), expected, within);
  CHECK(within.notes.empty());
  LayerInspectorOptions unchecked;  // the limit infinite: not checked
  LayerResult off = layer_at(5);
  LayerInspector(unchecked).inspect(measured_of(block(5.0), 0.125), expected, off);
  CHECK(off.notes.empty());
}

TEST_CASE("the defect tracker joins a defect seen again within its radius or where it was last seen",
          "[layer_inspector]") {
  DefectTracker tracker(3.0);
  // Defects of 1 x 1 mm (half = 0.5) unless told.
  const auto layer_with = [](int index, std::vector<std::pair<DefectType, Eigen::Vector2d>> defects, double area,
                             double half = 0.5) {
    LayerResult layer = layer_at(index);
    layer.z_mm = 0.2 * (index + 1);
    for (const auto& [type, at] : defects) {
      Defect defect;
      defect.type = type;
      defect.centroid_mm = at;
      defect.bbox_mm = {at.x() - half, at.y() - half, at.x() + half, at.y() + half};
      defect.area_mm2 = area;
      defect.max_deviation_mm = -0.1 * index;
      layer.comparison.defects.push_back(defect);
    }
    return layer;
  };
  CHECK(tracker.add(layer_with(4, {{DefectType::kMissingMaterial, {100, 100}}}, 4.0)) == std::vector<bool>{true});
  // Seen again 2 mm on, and an excess at the same place (another type): one continued, one new track.
  CHECK(tracker.add(layer_with(6, {{DefectType::kMissingMaterial, {102, 100}}, {DefectType::kExcess, {102, 100}}},
                               6.0)) == std::vector<bool>{false, true});
  // 3.5 mm from where it was last seen: a new one.
  CHECK(tracker.add(layer_with(8, {{DefectType::kMissingMaterial, {105.5, 100}}}, 1.0)) == std::vector<bool>{true});
  const std::vector<DefectTrack>& tracks = tracker.tracks();
  REQUIRE(tracks.size() == 3);
  CHECK(tracks[0].type == "missing_material");
  CHECK(tracks[0].first_layer == 4);
  CHECK(tracks[0].first_z_mm == Approx(1.0));
  CHECK(tracks[0].last_layer == 6);
  CHECK(tracks[0].layers == 2);
  CHECK(tracks[0].centroid_mm.x() == Approx(102.0));
  CHECK(tracks[0].max_area_mm2 == Approx(6.0));
  CHECK(tracks[0].worst_deviation_mm == Approx(-0.6));
  CHECK(tracks[1].type == "excess");
  CHECK(tracks[2].first_layer == 8);
  CHECK(tracker.last_ids() == std::vector<int>{3});

  // A clog's low patch wanders as material is laid around it: 5 mm on, but overlapping the 6 x 6 mm box where it
  // was last seen, it is the same defect.
  CHECK(tracker.add(layer_with(10, {{DefectType::kMissingMaterial, {130, 100}}}, 30.0, 3.0)) ==
        std::vector<bool>{true});
  CHECK(tracker.add(layer_with(
            11, {{DefectType::kMissingMaterial, {135, 100}}, {DefectType::kMissingMaterial, {100, 150}}}, 20.0, 3.0)) ==
        std::vector<bool>{false, true});
  CHECK(tracker.last_ids() == std::vector<int>{4, 5});
  CHECK(tracker.tracks()[3].seen_on == std::vector<int>{10, 11});
}

TEST_CASE("the layer inspector marks each defect with its track", "[layer_inspector]") {
  LayerInspector inspector{LayerInspectorOptions{}};
  const ExpectedLayer expected = expected_from_heights(block(5.0), 0.4);
  cv::Mat1f holed = block(5.0);
  holed(cv::Rect(90, 90, 20, 20)).setTo(3.0f);  // 4 x 4 mm, 2 mm deep
  for (int index = 3; index <= 4; ++index) {
    LayerResult layer = layer_at(index);
    inspector.inspect(measured_of(holed, 0.0), expected, layer);
    REQUIRE(layer.comparison.defects.size() == 1);
    CHECK(layer.comparison.defects[0].track_id == 1);
  }
}

TEST_CASE("layer inspector options are checked", "[layer_inspector][badarg]") {
  LayerInspectorOptions options;
  options.defects.min_depth_mm = 0.0;
  CHECK_THROWS_AS(LayerInspector(options), DataError);
  options = {};
  options.bed_drift_limit_mm = std::numeric_limits<double>::quiet_NaN();
  CHECK_FALSE(options.check().empty());
}

TEST_CASE("a camera image flipped left to right reads the part as a pit, not as a mirror image", "[layer_inspector]") {
  // The laser line runs along the image rows and its column gives the height: a flip moves it the wrong way.
  InSituScanner scanner = InSituScanner::from_profile(ScannerProfile{});
  const double last_column = scanner.triangulator.camera.width_px - 1.0;
  const double flipped_column = last_column - column_for_height(scanner, 0.3, 240.0);
  cv::Mat frame(480, 640, CV_8UC3, cv::Scalar(4, 4, 6));
  for (int row = 0; row < 480; ++row) {
    for (int column = 0; column < 640; ++column) {
      const double value = 6 + 220 * std::exp(-0.5 * std::pow((column - flipped_column) / 1.6, 2));
      frame.at<cv::Vec3b>(row, column) =
          cv::Vec3b(static_cast<uchar>(value * 0.8), static_cast<uchar>(value * 0.8), static_cast<uchar>(value));
    }
  }
  const ScanPose pose{150.0, 100.0, 80.0};
  const FramePoints as_is = frame_points(frame, pose, scanner);  // the profile does not say mirrored
  REQUIRE(as_is.points_mm.size() >= 470);
  for (const auto& point : as_is.points_mm) {
    CHECK(point.z() == Approx(flipped_reading_mm(0.3)).margin(0.01));
    CHECK(point.z() == Approx(-0.3).margin(0.03));
    CHECK(point.x() == Approx(150.0).margin(0.2));  // where the profile is: the map is not mirrored
  }
  scanner.mount.mirrored = true;  // the profile set right
  for (const auto& point : frame_points(frame, pose, scanner).points_mm) CHECK(point.z() == Approx(0.3).margin(0.01));
}

TEST_CASE("the layer inspector reports a flipped camera image as a setup error, not as defects", "[layer_inspector]") {
  const ExpectedLayer expected = expected_from_heights(l_shape(0.3), 0.4);
  const MeasuredSurface flipped = flipped_measured_of(l_shape(0.3));
  const ImageFlipCheck flip = check_image_flip(flipped.height_mm, expected);
  CHECK(flip.conclusive);
  CHECK(flip.flipped);
  CHECK(flip.expected_mm == Approx(0.3));
  CHECK(flip.measured_mm == Approx(-0.3).margin(0.03));
  CHECK(flip.direct_residual_mm == Approx(0.6).margin(0.03));
  CHECK(flip.flipped_residual_mm < 0.03);
  // Through sensor noise (0.05 mm) as well, either way.
  cv::Mat1f noise(200, 200);
  cv::randn(noise, 0.0, 0.05);
  CHECK(check_image_flip(flipped.height_mm + noise, expected).flipped);
  CHECK_FALSE(check_image_flip(measured_of(l_shape(0.3)).height_mm + noise, expected).flipped);

  // Without the check the flipped first layer is missing material.
  LayerInspectorOptions unchecked;
  unchecked.detect_image_flip = false;
  LayerResult plain = layer_at(0);
  LayerInspector(unchecked).inspect(flipped, expected, plain);
  CHECK(plain.setup_error.empty());
  CHECK_FALSE(plain.comparison.defects.empty());

  LayerInspector inspector(LayerInspectorOptions{});
  LayerResult first = layer_at(0);
  CHECK(inspector.inspect(flipped, expected, first).empty());
  CHECK_THAT(first.setup_error, Catch::Contains("mirrored") && Catch::Contains("camera.mount.mirrored"));
  CHECK(first.comparison.defects.empty());
  CHECK(inspector.setup_error() == first.setup_error);
  CHECK(inspector.tracker().tracks().empty());
  CHECK(std::isnan(inspector.surface_baseline_mm()));
  CHECK(layer_json(first)["setup_error"] == first.setup_error);  // the job report's layer.json carries it
  CHECK_FALSE(layer_json(plain).contains("setup_error"));
  // Every later layer carries it: its measurement is as wrong.
  LayerResult second = layer_at(1);
  inspector.inspect(flipped_measured_of(l_shape(0.5)), expected_from_heights(l_shape(0.5), 0.4), second);
  CHECK(second.setup_error == first.setup_error);
  CHECK(second.comparison.defects.empty());
}

TEST_CASE("the image flip check claims nothing for a camera set right, a missing layer or a thin one",
          "[layer_inspector]") {
  const ExpectedLayer expected = expected_from_heights(l_shape(0.3), 0.4);
  const ImageFlipCheck right = check_image_flip(measured_of(l_shape(0.3)).height_mm, expected);
  CHECK(right.conclusive);
  CHECK_FALSE(right.flipped);
  CHECK(right.direct_residual_mm < 1e-6);
  CHECK(right.flipped_residual_mm == Approx(0.6));

  // Nothing printed reads as the bed: as far from either reading, and reported as the defect it is.
  const cv::Mat1f bare(200, 200, 0.0f);
  const ImageFlipCheck missing = check_image_flip(bare, expected);
  CHECK(missing.conclusive);
  CHECK_FALSE(missing.flipped);
  LayerInspector missing_inspector(LayerInspectorOptions{});
  LayerResult missing_layer = layer_at(0);
  missing_inspector.inspect({kGrid, bare, {}}, expected, missing_layer);
  CHECK(missing_layer.setup_error.empty());
  CHECK_FALSE(missing_layer.comparison.defects.empty());

  // A 0.1 mm layer cannot tell; the job's first layer that can is checked, once.
  const ImageFlipCheck thin =
      check_image_flip(flipped_measured_of(l_shape(0.1)).height_mm, expected_from_heights(l_shape(0.1), 0.4));
  CHECK_FALSE(thin.conclusive);
  CHECK_FALSE(thin.flipped);
  LayerInspector inspector(LayerInspectorOptions{});
  LayerResult good = layer_at(0);
  inspector.inspect(measured_of(l_shape(0.3)), expected, good);
  CHECK(good.setup_error.empty());
  CHECK(good.comparison.defects.empty());
  LayerResult later = layer_at(1);  // not checked again
  inspector.inspect(flipped_measured_of(l_shape(0.3)), expected, later);
  CHECK(later.setup_error.empty());
  CHECK(inspector.setup_error().empty());
}

TEST_CASE("the image flip check does not depend on the part's shape: a symmetric block tells as well",
          "[layer_inspector]") {
  // A flip reverses the heights, not the footprint: a square reads as a pit as plainly as an L.
  const ExpectedLayer expected = expected_from_heights(block(0.3), 0.4);
  CHECK(check_image_flip(flipped_measured_of(block(0.3)).height_mm, expected).flipped);
  CHECK_FALSE(check_image_flip(measured_of(block(0.3)).height_mm, expected).flipped);
  LayerInspector inspector(LayerInspectorOptions{});
  LayerResult layer = layer_at(0);
  inspector.inspect(measured_of(block(0.3)), expected, layer);
  CHECK(layer.setup_error.empty());
}
