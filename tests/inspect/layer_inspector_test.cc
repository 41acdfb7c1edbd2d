#include "layerscan/inspect/layer_inspector.h"

#include <catch2/catch.hpp>

#include <limits>

#include "layerscan/common/error.h"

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

LayerResult layer_at(int index) {
  LayerResult layer;
  layer.index = index;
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
  CHECK(missing.type == DefectType::MissingMaterial);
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
  CHECK(second.comparison.defects[0].type == DefectType::UnderExtrusion);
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

TEST_CASE("the defect tracker joins a defect seen again within its radius", "[layer_inspector]") {
  DefectTracker tracker(3.0);
  const auto layer_with = [](int index, std::vector<std::pair<DefectType, Eigen::Vector2d>> defects, double area) {
    LayerResult layer = layer_at(index);
    layer.z_mm = 0.2 * (index + 1);
    for (const auto& [type, at] : defects) {
      Defect defect;
      defect.type = type;
      defect.centroid_mm = at;
      defect.area_mm2 = area;
      defect.max_deviation_mm = -0.1 * index;
      layer.comparison.defects.push_back(defect);
    }
    return layer;
  };
  CHECK(tracker.add(layer_with(4, {{DefectType::MissingMaterial, {100, 100}}}, 4.0)) == std::vector<bool>{true});
  // Seen again 2 mm on, and an excess at the same place (another type): one continued, one new track.
  CHECK(tracker.add(layer_with(6, {{DefectType::MissingMaterial, {102, 100}}, {DefectType::Excess, {102, 100}}},
                               6.0)) == std::vector<bool>{false, true});
  // 3.5 mm from where it was last seen: a new one.
  CHECK(tracker.add(layer_with(8, {{DefectType::MissingMaterial, {105.5, 100}}}, 1.0)) == std::vector<bool>{true});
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
}

TEST_CASE("layer inspector options are checked", "[layer_inspector][badarg]") {
  LayerInspectorOptions options;
  options.defects.min_depth_mm = 0.0;
  CHECK_THROWS_AS(LayerInspector(options), DataError);
  options = {};
  options.expected.scan_axis = 2;
  CHECK_FALSE(options.check().empty());
  options = {};
  options.bed_drift_limit_mm = std::numeric_limits<double>::quiet_NaN();
  CHECK_FALSE(options.check().empty());
}
