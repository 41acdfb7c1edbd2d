// Finding the model on the bed: from the first layers' extrusion segments, and from a measured height map.
#include <catch2/catch.hpp>

#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <random>

#include "layerscan/common/error.h"
#include "layerscan/inspect/model_registration.h"
#include "temp_folder.h"

using namespace layerscan::inspect;
using Segment = std::array<Eigen::Vector2d, 2>;

namespace {

std::filesystem::path shared_model(const std::string& name) {
  const auto data = layerscan::testing::shared_data_dir();
  if (data.empty() || !std::filesystem::is_regular_file(data / "models" / name)) return {};
  return data / "models" / name;
}

// Angle difference modulo a symmetry period (90 degrees for a square).
double angle_error(double found_deg, double truth_deg, double period_deg) {
  const double difference = std::fmod(std::abs(found_deg - truth_deg), period_deg);
  return std::min(difference, period_deg - difference);
}

// A first layer as a slicer prints it, from the model placed where the G-code put it: the outline as the outer
// perimeter, an inner perimeter 0.45 mm inside (shrunk towards the centre: exact for a square), and solid infill
// lines 0.45 mm apart along X between the inner perimeter's edges (convex outlines only).
std::vector<Segment> first_layer_toolpaths(const Model& placed) {
  const Eigen::Vector2d centre = 0.5 * (placed.placed_min_mm() + placed.placed_max_mm()).head<2>();
  std::vector<Segment> segments;
  const auto outlines = placed.slice(placed.placed_min_mm().z() + 0.1);
  for (auto outline : outlines) {
    if (outline.size() > 1 && (outline.front() - outline.back()).norm() > 1e-9) outline.push_back(outline.front());
    std::vector<Eigen::Vector2d> inner;
    for (const auto& point : outline) {
      const double radius = (point - centre).norm();
      inner.push_back(centre + (point - centre) * std::max(0.0, radius - 0.45) / std::max(radius, 1e-9));
    }
    for (std::size_t i = 0; i + 1 < outline.size(); ++i) {
      segments.push_back({outline[i], outline[i + 1]});
      segments.push_back({inner[i], inner[i + 1]});
    }
    double low_y = 1e9, high_y = -1e9;
    for (const auto& point : inner) {
      low_y = std::min(low_y, point.y());
      high_y = std::max(high_y, point.y());
    }
    for (double y = low_y + 0.45; y < high_y - 0.2; y += 0.45) {
      std::vector<double> crossings;
      for (std::size_t i = 0; i + 1 < inner.size(); ++i) {
        const auto& a = inner[i];
        const auto& b = inner[i + 1];
        if ((a.y() - y) * (b.y() - y) < 0) crossings.push_back(a.x() + (y - a.y()) / (b.y() - a.y()) * (b.x() - a.x()));
      }
      if (crossings.size() < 2) continue;
      std::sort(crossings.begin(), crossings.end());
      segments.push_back({Eigen::Vector2d(crossings.front() + 0.45, y), Eigen::Vector2d(crossings.back() - 0.45, y)});
    }
  }
  return segments;
}

// A bare bed with the model on it, as the scanner would see it from above (heights in mm, with noise).
BedHeightMap scanned(const Model& placed, double cell_mm, unsigned seed) {
  BedHeightMap map;
  map.cell_mm = cell_mm;
  map.origin_mm = placed.placed_min_mm().head<2>() - Eigen::Vector2d(9.3, 8.1);
  const int columns = static_cast<int>((placed.placed_max_mm().x() - placed.placed_min_mm().x() + 18.6) / cell_mm);
  const int rows = static_cast<int>((placed.placed_max_mm().y() - placed.placed_min_mm().y() + 16.2) / cell_mm);
  // Each cell averages what falls into it (5 x 5 samples), as BedHeightMap::from_points does.
  constexpr int kSamples = 5;
  const double fine_cell = cell_mm / kSamples;
  const Eigen::Vector2d fine_origin = map.origin_mm - Eigen::Vector2d::Constant(cell_mm / 2 - fine_cell / 2);
  cv::Mat1f fine = placed.expected_heights(fine_origin, fine_cell, columns * kSamples, rows * kSamples, 1e9);
  for (float& value : fine) value = std::isfinite(value) ? value : 0.0f;
  cv::resize(fine, map.height_mm, cv::Size(columns, rows), 0, 0, cv::INTER_AREA);
  std::mt19937 random(seed);
  std::normal_distribution<float> noise(0.0f, 0.03f);
  std::uniform_real_distribution<float> dropout(0.0f, 1.0f);
  for (float& value : map.height_mm) {
    value += noise(random);
    if (dropout(random) < 0.1f) value = std::numeric_limits<float>::quiet_NaN();  // shadows, misses
  }
  return map;
}

}  // namespace

TEST_CASE("a box's first layer is found where the G-code put it", "[registration]") {
  const auto box_file = shared_model("box.stl");
  if (box_file.empty()) {
    WARN("skipped: ../shared/data/models/box.stl is absent");
    return;
  }
  Model model = Model::load_stl(box_file);

  SECTION("translation only") {
    Model truth = Model::load_stl(box_file);
    truth.place({87.6, 121.35, 0.0}, 0.0);
    const auto segments = first_layer_toolpaths(truth);
    const ToolpathRegistration fit = register_model_to_toolpaths(model, segments);
    INFO(fit.brief());
    REQUIRE(fit.valid);
    CHECK(fit.centre_mm.x() == Approx(87.6).margin(0.1));
    CHECK(fit.centre_mm.y() == Approx(121.35).margin(0.1));
    CHECK(fit.rotation_deg == 0.0);
    CHECK(fit.inside_fraction > 0.98);
    CHECK(fit.covered_fraction > 0.98);
    CHECK_FALSE(fit.model_mismatch);
  }
  SECTION("translation and rotation") {
    Model truth = Model::load_stl(box_file);
    truth.place({104.2, 97.8, 0.0}, 23.0);
    const auto segments = first_layer_toolpaths(truth);
    ToolpathRegistrationOptions options;
    options.search_rotation = true;
    const ToolpathRegistration fit = register_model_to_toolpaths(model, segments, options);
    INFO(fit.brief());
    REQUIRE(fit.valid);
    CHECK(fit.centre_mm.x() == Approx(104.2).margin(0.1));
    CHECK(fit.centre_mm.y() == Approx(97.8).margin(0.1));
    CHECK(angle_error(fit.rotation_deg, 23.0, 90.0) < 1.0);  // a square looks the same every 90 degrees
    CHECK(std::abs(fit.rotation_deg) <= 45.0);               // of those, the least rotated
    CHECK(fit.score > 0.95);
    // Without the rotation search the fit is poor, and says so.
    const ToolpathRegistration unrotated = register_model_to_toolpaths(model, segments);
    CHECK(unrotated.score < fit.score);
  }
  SECTION("registering a model that is placed already gives the same absolute placement") {
    Model truth = Model::load_stl(box_file);
    truth.place({60.0, 70.0, 0.0}, 0.0);
    model.place({20.0, 30.0, 0.0}, 0.0);
    const ToolpathRegistration fit = register_model_to_toolpaths(model, first_layer_toolpaths(truth));
    CHECK(fit.centre_mm.x() == Approx(60.0).margin(0.1));
    CHECK(fit.centre_mm.y() == Approx(70.0).margin(0.1));
    model.place({20.0, 30.0, 0.0}, 10.0);
    CHECK_THROWS_AS(register_model_to_toolpaths(model, first_layer_toolpaths(truth)), layerscan::DataError);
  }
}

TEST_CASE("a sphere registers although its second, thinner layer is much wider than its first", "[registration]") {
  const auto sphere_file = shared_model("sphere.stl");
  if (sphere_file.empty()) {
    WARN("skipped: ../shared/data/models/sphere.stl is absent");
    return;
  }
  // Cura's sphere: a 0.3 mm first layer, then 0.1 mm layers. Each layer's outline as its outer perimeter.
  Model truth = Model::load_stl(sphere_file);
  truth.place({117.5, 117.5, 0.0}, 0.0);
  std::vector<Segment> segments;
  for (const double z : {0.15, 0.35}) {
    for (auto outline : truth.slice(z)) {
      outline.push_back(outline.front());
      for (std::size_t i = 0; i + 1 < outline.size(); ++i) segments.push_back({outline[i], outline[i + 1]});
    }
  }
  const Model sphere = Model::load_stl(sphere_file);
  ToolpathRegistrationOptions options;
  options.first_layer_height_mm = 0.3;
  options.toolpath_top_mm = 0.4;
  const ToolpathRegistration fit = register_model_to_toolpaths(sphere, segments, options);
  INFO(fit.brief());
  REQUIRE(fit.valid);
  CHECK_FALSE(fit.model_mismatch);  // (the second layer's ring lay outside a footprint sliced at 0.15 mm only)
  CHECK(fit.inside_fraction > 0.95);
  CHECK(fit.centre_mm.x() == Approx(117.5).margin(0.1));
  CHECK(fit.centre_mm.y() == Approx(117.5).margin(0.1));
}

TEST_CASE("a model that does not match the G-code scores low", "[registration]") {
  const auto box_file = shared_model("box.stl");
  const auto sphere_file = shared_model("sphere.stl");
  const auto cylinder_file = shared_model("cylinder.stl");
  if (box_file.empty() || sphere_file.empty() || cylinder_file.empty()) {
    WARN("skipped: ../shared/data/models/{box,sphere,cylinder}.stl are absent");
    return;
  }
  Model box = Model::load_stl(box_file);
  box.place({110.0, 110.0, 0.0}, 0.0);
  const auto segments = first_layer_toolpaths(box);

  // The sphere touches the bed in a small disc: most of the box's extrusion lies outside it.
  const Model sphere = Model::load_stl(sphere_file);
  const ToolpathRegistration sphere_fit = register_model_to_toolpaths(sphere, segments);
  INFO(sphere_fit.brief());
  REQUIRE(sphere_fit.valid);
  CHECK(sphere_fit.inside_fraction < 0.3);
  CHECK(sphere_fit.model_mismatch);
  CHECK_THAT(sphere_fit.message, Catch::Contains("does not match"));

  // A cylinder's round outline is not the box's square one.
  const Model cylinder = Model::load_stl(cylinder_file);
  const ToolpathRegistration cylinder_fit = register_model_to_toolpaths(cylinder, segments);
  INFO(cylinder_fit.brief());
  CHECK(cylinder_fit.score < 0.8);
  CHECK(cylinder_fit.model_mismatch);

  // Nothing to register to.
  const ToolpathRegistration empty = register_model_to_toolpaths(box, {});
  CHECK_FALSE(empty.valid);
  ToolpathRegistrationOptions bad;
  bad.cell_mm = 0.0;
  CHECK_THROWS_AS(register_model_to_toolpaths(box, segments, bad), layerscan::DataError);
}

TEST_CASE("the model is found in a measured height map", "[registration]") {
  const auto box_file = shared_model("box.stl");
  const auto pyramid_file = shared_model("pyramid.stl");
  if (box_file.empty() || pyramid_file.empty()) {
    WARN("skipped: ../shared/data/models/{box,pyramid}.stl are absent");
    return;
  }
  const Model model = Model::load_stl(box_file);

  SECTION("translation") {
    Model truth = Model::load_stl(box_file);
    truth.place({31.7, -2.4, 0.0}, 0.0);
    const HeightRegistration fit = register_model_to_heights(model, scanned(truth, 0.5, 1));
    INFO(fit.brief());
    REQUIRE(fit.valid);
    CHECK(fit.centre_mm.x() == Approx(31.7).margin(0.1));
    CHECK(fit.centre_mm.y() == Approx(-2.4).margin(0.1));
    CHECK(fit.object_agreement > 0.95);
    CHECK_FALSE(fit.model_mismatch);
  }
  SECTION("translation and rotation") {
    Model truth = Model::load_stl(box_file);
    truth.place({40.0, 5.0, 0.0}, -31.0);
    HeightRegistrationOptions options;
    options.search_rotation = true;
    const HeightRegistration fit = register_model_to_heights(model, scanned(truth, 0.5, 2), options);
    INFO(fit.brief());
    REQUIRE(fit.valid);
    CHECK(fit.centre_mm.x() == Approx(40.0).margin(0.15));
    CHECK(fit.centre_mm.y() == Approx(5.0).margin(0.15));
    CHECK(angle_error(fit.rotation_deg, -31.0, 90.0) < 1.0);
    CHECK_FALSE(fit.model_mismatch);
  }
  SECTION("another model does not fit") {
    Model truth = Model::load_stl(box_file);
    truth.place({31.7, -2.4, 0.0}, 0.0);
    const Model pyramid = Model::load_stl(pyramid_file);
    const HeightRegistration fit = register_model_to_heights(pyramid, scanned(truth, 0.5, 3));
    INFO(fit.brief());
    REQUIRE(fit.valid);
    CHECK(fit.object_agreement < 0.5);
    CHECK(fit.model_mismatch);
  }
  SECTION("a bare bed has nothing to register to") {
    BedHeightMap bare;
    bare.cell_mm = 0.5;
    bare.height_mm = cv::Mat1f(40, 40, 0.0f);
    const HeightRegistration fit = register_model_to_heights(model, bare);
    CHECK_FALSE(fit.valid);
    CHECK_THAT(fit.message, Catch::Contains("stands out"));
    CHECK_THAT(fit.message, !Catch::Contains("flipped"));
  }
  SECTION("a part that reads as a pit hints at a flipped camera image") {
    Model truth = Model::load_stl(box_file);
    truth.place({31.7, -2.4, 0.0}, 0.0);
    BedHeightMap pit = scanned(truth, 0.5, 4);
    pit.height_mm = -pit.height_mm;  // a flipped image reverses the heights (layer_inspector.h, ImageFlipCheck)
    const HeightRegistration fit = register_model_to_heights(model, pit);
    CHECK_FALSE(fit.valid);
    CHECK_THAT(fit.message, Catch::Contains("stands out") && Catch::Contains("camera.mount.mirrored"));
  }
}
