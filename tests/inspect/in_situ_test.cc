#include "layerscan/inspect/in_situ.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <random>

#include "layerscan/common/error.h"
#include "layerscan/inspect/model.h"
#include "stl_builder.h"

using namespace layerscan::inspect;
using layerscan::DataError;

namespace {

// A profile across Y at X = x (one snapshot on a flat surface of height z), samples every 0.094 mm.
std::vector<Eigen::Vector3d> profile_at(double x, double z_of_y_low, double z_of_y_high, double y_split) {
  std::vector<Eigen::Vector3d> points;
  for (double y = 90.0; y <= 110.0; y += 0.094) points.emplace_back(x, y, y < y_split ? z_of_y_low : z_of_y_high);
  return points;
}

// A 10 x 10 x 2 mm box placed at (100..110, 100..110), a 0.2 mm grid over (95..115)^2 and an empty toolpath
// raster at half its cell.
struct BoxScene {
  Model model;
  GridGeometry grid;
  int rows = 0, columns = 0;
  ToolpathRaster raster;
  // The cell whose centre is nearest (x, y).
  cv::Point cell(double x, double y) const {
    return cv::Point(static_cast<int>(std::lround((x - grid.origin_mm.x()) / grid.cell_mm)),
                     static_cast<int>(std::lround((y - grid.origin_mm.y()) / grid.cell_mm)));
  }
  // A sample at every cell's centre.
  cv::Mat2f centred_samples() const {
    cv::Mat2f samples(rows, columns);
    for (int r = 0; r < rows; ++r) {
      for (int c = 0; c < columns; ++c) {
        const Eigen::Vector2d centre = grid.centre_of(r, c);
        samples(r, c) = cv::Vec2f(static_cast<float>(centre.x()), static_cast<float>(centre.y()));
      }
    }
    return samples;
  }
};

BoxScene box_scene(double rotation_deg = 0.0) {
  Model model = Model::parse_stl(layerscan::testing::ascii_stl(layerscan::testing::box_facets({0, 0, 0}, {10, 10, 2})),
                                 "box.stl");
  model.place(Eigen::Vector3d(105, 105, 0), rotation_deg);
  int rows = 0, columns = 0;
  const GridGeometry grid = GridLattice{0.2}.grid_for({95, 95}, {115, 115}, rows, columns);
  ToolpathRaster raster(GridGeometry{grid.origin_mm, 0.1}, rows * 2, columns * 2);
  return {std::move(model), grid, rows, columns, std::move(raster)};
}

}  // namespace

TEST_CASE("in-situ: the scanner from the study's profile triangulates the bed at the design distance", "[in_situ]") {
  const InSituScanner scanner = InSituScanner::from_profile(ScannerProfile{});
  REQUIRE(scanner.check().empty());
  // The sheet meets the bed (80 mm below the camera) on the optical axis: column cx, any row.
  const auto point = scanner.triangulator.point_in_camera(319.5, 100.0);
  REQUIRE(point);
  CHECK(point->z() == Approx(80.0).margin(1e-3));
  CHECK(point->x() == Approx(0.0).margin(1e-3));
  // A surface 5 mm higher is lit nearer the emitter: smaller columns, and it triangulates at 75 mm depth.
  const Eigen::Vector3d surface(-5.0 / std::tan(65.0 * M_PI / 180.0), 0.0, 75.0);
  const Eigen::Vector2d pixel = scanner.triangulator.camera.project(surface);
  CHECK(pixel.x() < 319.5);
  const auto back = scanner.triangulator.point_in_camera(pixel.x(), pixel.y());
  REQUIRE(back);
  CHECK(back->z() == Approx(75.0).margin(0.02));
}

TEST_CASE("in-situ: frame_points refuses frames of the wrong size and places rows in bed coordinates", "[in_situ]") {
  const InSituScanner scanner = InSituScanner::from_profile(ScannerProfile{});
  CHECK_THROWS_AS(frame_points(cv::Mat(), ScanPose{}, scanner), DataError);
  CHECK_THROWS_WITH(frame_points(cv::Mat(100, 100, CV_8UC3, cv::Scalar(0, 0, 0)), ScanPose{}, scanner),
                    Catch::Contains("100x100"));
  // A bright vertical stripe at the principal column: the bare bed under the camera, 80 mm below.
  cv::Mat frame(480, 640, CV_8UC3, cv::Scalar(4, 4, 6));
  for (int row = 0; row < 480; ++row) {
    for (int column = 314; column <= 325; ++column) {
      const double value = 6 + 220 * std::exp(-0.5 * std::pow((column - 319.5) / 1.6, 2));
      frame.at<cv::Vec3b>(row, column) =
          cv::Vec3b(static_cast<uchar>(value * 0.8), static_cast<uchar>(value * 0.8), static_cast<uchar>(value));
    }
  }
  const ScanPose pose{150.0, 100.0, 80.0};
  const FramePoints points = frame_points(frame, pose, scanner);
  CHECK(points.rows_with_line >= 470);
  REQUIRE(points.points_mm.size() >= 470);
  for (const auto& p : points.points_mm) {
    CHECK(p.x() == Approx(150.0).margin(0.02));
    CHECK(p.z() == Approx(0.0).margin(0.03));
  }
  // Rows run along -Y (camera_frame.h; they ran along +Y before, a mirror image): the first row, at the top of the
  // image, is at y = 100 + cy / f * 80.
  CHECK(points.points_mm.front().y() == Approx(100.0 + 239.5 * 80.0 / 850.216).margin(0.05));
  CHECK(points.points_mm.back().y() < points.points_mm.front().y());
}

TEST_CASE("in-situ: cells take the nearest profile along the scan, never an interpolation", "[in_situ]") {
  GridLattice lattice{0.2};
  int rows = 0, columns = 0;
  const GridGeometry grid = lattice.grid_for({95.0, 90.0}, {105.0, 110.0}, rows, columns);
  CHECK(grid.origin_mm.x() == Approx(95.0));
  SurfaceSampler sampler(grid, rows, columns, 1.0, layerscan::BedAxis::kX);
  sampler.add(profile_at(100.0, 1.0, 1.0, 0));
  sampler.add(profile_at(101.0, 1.6, 1.6, 0));
  const cv::Mat1f heights = sampler.heights();
  const cv::Mat2f samples = sampler.sample_positions();
  const auto column_of = [&](double x) { return static_cast<int>(std::lround((x - grid.origin_mm.x()) / 0.2)); };
  const int row = rows / 2;
  CHECK(heights(row, column_of(99.6)) == Approx(1.0));
  CHECK(heights(row, column_of(100.4)) == Approx(1.0));
  CHECK(heights(row, column_of(100.6)) == Approx(1.6));
  CHECK(samples(row, column_of(100.6))[0] == Approx(101.0));
  CHECK(heights(row, column_of(101.4)) == Approx(1.6));
  CHECK(std::isnan(heights(row, column_of(101.8))));  // more than half a step from any profile
  CHECK(std::isnan(heights(row, column_of(99.2))));
  // A step inside a profile keeps its edge: no sample mixes the two sides.
  SurfaceSampler step(grid, rows, columns, 1.0, layerscan::BedAxis::kX);
  step.add(profile_at(100.0, 0.0, 5.0, 100.0));
  const cv::Mat1f stepped = step.heights();
  int mixed = 0;
  for (int r = 0; r < rows; ++r) {
    const float value = stepped(r, column_of(100.0));
    if (std::isfinite(value) && value > 0.01f && value < 4.99f) ++mixed;
  }
  CHECK(mixed <= 1);  // only the cell that straddles y = 100 may average both sides
}

TEST_CASE("in-situ: cells on an edge between profiles, or on a wall seen side-on, stay unmeasured", "[in_situ]") {
  GridLattice lattice{0.2};
  int rows = 0, columns = 0;
  const GridGeometry grid = lattice.grid_for({95.0, 90.0}, {108.0, 110.0}, rows, columns);
  SurfaceSampler sampler(grid, rows, columns, 1.0, layerscan::BedAxis::kX);
  sampler.add(profile_at(99.0, 0.0, 0.0, 0));
  sampler.add(profile_at(100.0, 0.0, 0.0, 0));
  sampler.add(profile_at(101.0, 5.0, 5.0, 0));  // the top of a 5 mm step begins somewhere in 100..101
  // The sheet climbing the wall at x = 103: three snapshots light the same X at different heights.
  sampler.add(profile_at(103.0, 0.5, 0.5, 0));
  sampler.add(profile_at(103.01, 2.5, 2.5, 0));
  sampler.add(profile_at(103.02, 4.5, 4.5, 0));
  const cv::Mat1f heights = sampler.heights();
  const auto column_of = [&](double x) { return static_cast<int>(std::lround((x - grid.origin_mm.x()) / 0.2)); };
  const int row = rows / 2;
  CHECK(heights(row, column_of(99.4)) == Approx(0.0));  // both neighbours on the bed
  CHECK(std::isnan(heights(row, column_of(100.2))));    // between the bed and the top: unknowable
  CHECK(std::isnan(heights(row, column_of(100.8))));
  CHECK(std::isnan(heights(row, column_of(103.0))));  // the wall
  CHECK(sampler.edge_cells() > 0);
}

TEST_CASE("in-situ: the bed reference fits a tilted bed robustly and survives a JSON round trip", "[in_situ]") {
  std::mt19937 random(3);
  std::normal_distribution<double> noise(0.0, 0.02);
  std::vector<Eigen::Vector3d> points;
  for (double x = 60; x <= 160; x += 1.0) {
    for (double y = 80; y <= 120; y += 0.1) points.emplace_back(x, y, 0.1 + 0.002 * x - 0.001 * y + noise(random));
  }
  for (int i = 0; i < 300; ++i) points.emplace_back(100.0 + i * 0.01, 100.0, 4.0);  // dust: an outlier cluster
  const BedReference bed = BedReference::fit(points);
  REQUIRE(bed.valid());
  CHECK(bed.height_at(100, 100) == Approx(0.1 + 0.2 - 0.1).margin(0.01));
  CHECK(bed.height_at(150, 85) == Approx(0.1 + 0.3 - 0.085).margin(0.01));
  CHECK(bed.spread_mm() == Approx(0.02).margin(0.005));
  const BedReference copy = BedReference::from_json(bed.to_json(), "test");
  CHECK(copy.height_at(120, 110) == Approx(bed.height_at(120, 110)).margin(1e-4));
  CHECK_THROWS_WITH(BedReference::fit({{0, 0, 0}}), Catch::Contains("only 1 bed points"));
  CHECK_THROWS_WITH(BedReference::from_json(nlohmann::json{{"format", "x"}}, "ref.json"), Catch::Contains("ref.json"));
  std::vector<Eigen::Vector3d> rough;
  std::uniform_real_distribution<double> chaos(-5, 5);
  for (int i = 0; i < 1000; ++i) rough.emplace_back(i * 0.1, (i % 37) * 0.5, chaos(random));
  CHECK_THROWS_WITH(BedReference::fit(rough), Catch::Contains("do not lie on a plane"));
}

namespace {

// The box's layer at z as the toolpaths lay it: a perimeter loop, a lone sparse-infill line at x = 105, a solid
// band along y 100.65-102.5, and a brim line outside at y = 98 (z 0.2).
void add_box_layer_toolpaths(ToolpathRaster& raster, double z) {
  raster.add_segment({100.2, 100.2}, {109.8, 100.2}, z, 0.45);
  raster.add_segment({109.8, 100.2}, {109.8, 109.8}, z, 0.45);
  raster.add_segment({109.8, 109.8}, {100.2, 109.8}, z, 0.45);
  raster.add_segment({100.2, 109.8}, {100.2, 100.2}, z, 0.45);
  raster.add_segment({105, 100.2}, {105, 109.8}, z, 0.45);
  for (double y = 100.65; y <= 102.5; y += 0.45) raster.add_segment({100.2, y}, {109.8, y}, z, 0.45);  // solid band
  raster.add_segment({98, 98}, {112, 98}, 0.2, 0.45);
}

}  // namespace

TEST_CASE("in-situ: expected surface from model and toolpaths, sparse-infill gaps are not judged", "[in_situ]") {
  // The box printed up to z = 1.0.
  BoxScene scene = box_scene();
  const Model& placed = scene.model;
  const GridGeometry& grid = scene.grid;
  const int rows = scene.rows, columns = scene.columns;
  ToolpathRaster& raster = scene.raster;
  const double z = 1.0;
  add_box_layer_toolpaths(raster, z);
  CHECK(raster.top_at(105, 105) == Approx(1.0));
  CHECK(std::isnan(raster.top_at(103, 105)));

  const cv::Mat2f unsampled(rows, columns, cv::Vec2f(NAN, NAN));
  const ExpectedLayer expected = expected_for_layer(placed, raster, grid, unsampled, z, 0.2);
  const auto cell = [&](double x, double y) { return scene.cell(x, y); };
  CHECK(expected.footprint(cell(105, 105)) == 255);
  CHECK(expected.excess_only(cell(105, 105)) == 255);  // a lone infill line: too thin to judge missing material
  CHECK(expected.excess_only(cell(103, 105)) == 255);  // the gap beside it
  CHECK(expected.excess_only(cell(104, 101.5)) == 0);  // the solid band: judged against the layer's top
  CHECK(expected.not_judged(cell(104, 101.5)) == 0);
  CHECK(expected.expected_mm(cell(104, 101.5)) == Approx(1.0));
  CHECK(expected.not_judged(cell(100.1, 105)) == 255);       // on the outline: either side would be a false defect
  CHECK(expected.expected_mm(cell(98, 98)) == Approx(0.2));  // brim: material outside the model
  CHECK(expected.footprint(cell(98, 98)) == 0);
  CHECK(std::isnan(expected.expected_mm(cell(96, 112))));  // bare bed
  CHECK(expected.toolpath_only_cells > 0);

  // compare_layer skips the gaps: a measurement that is low in the gaps flags nothing.
  cv::Mat1f measured(rows, columns, 0.0f);
  for (int r = 0; r < rows; ++r) {
    for (int c = 0; c < columns; ++c) {
      if (expected.footprint(r, c))
        measured(r, c) = expected.excess_only(r, c) || expected.not_judged(r, c) ? 0.2f : 1.0f;
      else if (std::isfinite(expected.expected_mm(r, c)))
        measured(r, c) = expected.expected_mm(r, c);
    }
  }
  const LayerComparison clean = compare_layer(measured, expected.expected_mm, grid, DefectOptions{}, expected.footprint,
                                              expected.not_judged, expected.excess_only);
  CHECK(clean.defects.empty());
  CHECK(clean.coverage == Approx(1.0));
  // A blob over the sparse infill is excess wherever it sits.
  cv::Mat1f blob = measured.clone();
  for (double y = 105.0; y <= 107.0; y += 0.2) {
    for (double x = 102.0; x <= 104.0; x += 0.2) blob(cell(x, y)) = 2.5f;
  }
  const LayerComparison blobbed = compare_layer(blob, expected.expected_mm, grid, DefectOptions{}, expected.footprint,
                                                expected.not_judged, expected.excess_only);
  REQUIRE(blobbed.defects.size() == 1);
  CHECK(blobbed.defects[0].type == DefectType::kExcess);
  CHECK(blobbed.defects[0].centroid_mm.x() == Approx(103.0).margin(0.3));
  // The same low gaps judged against the model would be a defect.
  const LayerComparison strict =
      compare_layer(measured, expected.expected_mm, grid, DefectOptions{}, expected.footprint);
  CHECK_FALSE(strict.defects.empty());
}

// Issue 18: without a model (an upload with no STL) every laid cell was judged against the toolpaths' top, edges
// and lone infill lines included, and a clean hex nut read "missing material" at its hole's edge.
TEST_CASE("in-situ: without a model, the toolpaths' own top is judged by the same edge and width rules",
          "[in_situ][no_model]") {
  BoxScene scene = box_scene();
  const GridGeometry& grid = scene.grid;
  const int rows = scene.rows, columns = scene.columns;
  ToolpathRaster& raster = scene.raster;
  const double z = 1.0;
  add_box_layer_toolpaths(raster, z);

  const ExpectedLayer expected = expected_from_toolpaths(raster, grid, scene.centred_samples(), 0.2);
  const auto cell = [&](double x, double y) { return scene.cell(x, y); };
  CHECK(expected.footprint(cell(105, 105)) == 255);
  // A lone infill line is not judged for missing material: across the scan axis too thin, along it all edge.
  CHECK((expected.excess_only(cell(105, 105)) == 255 || expected.not_judged(cell(105, 105)) == 255));
  CHECK((expected.excess_only(cell(105, 106)) == 255 || expected.not_judged(cell(105, 106)) == 255));
  CHECK(expected.excess_only(cell(104, 101.5)) == 0);  // the solid band is judged, against its top
  CHECK(expected.not_judged(cell(104, 101.5)) == 0);
  CHECK(expected.expected_mm(cell(104, 101.5)) == Approx(1.0));
  CHECK(expected.not_judged(cell(100.1, 105)) == 255);       // on the outline, along the scan axis
  CHECK(expected.not_judged(cell(99.8, 105)) == 255);        // and just off it
  CHECK(expected.not_judged(cell(104, 100.4)) == 0);         // across the scan axis a sample is placed to a cell
  CHECK(expected.expected_mm(cell(98, 98)) == Approx(0.2));  // the brim is expected where it was laid
  CHECK(std::isnan(expected.expected_mm(cell(96, 112))));    // bare bed

  // The clean layer as a scan sees it: its tops where wide, anything between line tops and the layer below
  // elsewhere, and the bed; nothing is flagged. A missing patch in the solid band is.
  cv::Mat1f measured(rows, columns, 0.0f);
  for (int r = 0; r < rows; ++r) {
    for (int c = 0; c < columns; ++c) {
      const float top = expected.expected_mm(r, c);
      if (expected.footprint(r, c) != 0 && (expected.excess_only(r, c) || expected.not_judged(r, c))) {
        measured(r, c) = 0.2f;
      } else if (std::isfinite(top)) {
        measured(r, c) = top;
      }
    }
  }
  const LayerComparison clean = compare_layer(measured, expected.expected_mm, grid, DefectOptions{}, expected.footprint,
                                              expected.not_judged, expected.excess_only);
  CHECK(clean.defects.empty());
  cv::Mat1f missing = measured.clone();
  for (double y = 100.8; y <= 102.4; y += 0.2) {
    for (double x = 103.0; x <= 106.0; x += 0.2) missing(cell(x, y)) = 0.0f;
  }
  const LayerComparison found = compare_layer(missing, expected.expected_mm, grid, DefectOptions{}, expected.footprint,
                                              expected.not_judged, expected.excess_only);
  REQUIRE(found.defects.size() == 1);
  CHECK(found.defects[0].type == DefectType::kMissingMaterial);
  CHECK(found.defects[0].centroid_mm.x() == Approx(104.5).margin(0.5));
}

TEST_CASE("in-situ: samples on the model know its slope along the scan axis", "[in_situ]") {
  // A wedge over (100..110, 100..110): a ramp rising 0.5 mm per mm along X to 5 mm at x = 110.
  using layerscan::testing::StlVertex;
  const StlVertex a{0, 0, 0}, b{10, 0, 0}, c{10, 10, 0}, d{0, 10, 0}, e{10, 0, 5}, f{10, 10, 5};
  Model wedge =
      Model::parse_stl(layerscan::testing::ascii_stl(
                           {{a, d, c}, {a, c, b}, {b, c, f}, {b, f, e}, {a, e, f}, {a, f, d}, {a, b, e}, {d, f, c}}),
                       "wedge.stl");
  wedge.place(Eigen::Vector3d(105, 105, 0), 0.0);
  BoxScene scene = box_scene();
  cv::Mat2f samples = scene.centred_samples();
  samples(scene.cell(109.8, 105)) = cv::Vec2f(109.95f, 105.0f);  // 0.05 mm inside the outline
  const ExpectedLayer full = expected_for_layer(wedge, scene.raster, scene.grid, samples, 5.0, 0.2);
  CHECK(full.model_slope(scene.cell(103, 105)) == Approx(0.5).margin(0.01));
  CHECK(full.model_slope(scene.cell(109.6, 105)) == Approx(0.5).margin(0.01));
  CHECK(std::isnan(full.model_slope(scene.cell(109.8, 105))));  // the model ends within 0.1 mm
  CHECK(std::isnan(full.model_slope(scene.cell(98, 105))));     // off the model
  // Printed up to 2 mm: flat where the ramp is higher.
  const ExpectedLayer low = expected_for_layer(wedge, scene.raster, scene.grid, samples, 2.0, 0.2);
  CHECK(low.model_slope(scene.cell(102, 105)) == Approx(0.5).margin(0.01));
  CHECK(low.model_slope(scene.cell(108, 105)) == Approx(0.0).margin(0.01));
  ExpectedLayerOptions along_y;
  along_y.scan_axis = layerscan::BedAxis::kY;
  const ExpectedLayer by_y = expected_for_layer(wedge, scene.raster, scene.grid, samples, 5.0, 0.2, along_y);
  CHECK(by_y.model_slope(scene.cell(103, 105)) == Approx(0.0).margin(0.01));
}

TEST_CASE("in-situ: samples just off a wall along the scan axis know how far off they are", "[in_situ]") {
  // The box printed up to z = 1; X is the scan axis.
  const BoxScene scene = box_scene();
  const Model& placed = scene.model;
  const GridGeometry& grid = scene.grid;
  const ToolpathRaster& raster = scene.raster;
  const auto cell = [&](double x, double y) { return scene.cell(x, y); };
  // Samples (where the laser lit the surface) at the cells' centres, except three cells whose sample lies
  // elsewhere, as a cell takes the nearest profile's sample.
  cv::Mat2f samples = scene.centred_samples();
  samples(cell(99.6, 105)) = cv::Vec2f(99.73f, 105.0f);    // 0.27 mm off the -X wall
  samples(cell(110.2, 105)) = cv::Vec2f(110.41f, 105.0f);  // 0.41 mm off the +X wall
  samples(cell(99.8, 103)) = cv::Vec2f(100.3f, 103.0f);    // a cell off the model whose sample is on it
  const ExpectedLayer expected = expected_for_layer(placed, raster, grid, samples, 1.0, 0.2);
  CHECK(expected.beyond_wall_mm(cell(99.6, 105)) == Approx(-0.27).margin(0.01));
  CHECK(expected.beyond_wall_mm(cell(110.2, 105)) == Approx(0.41).margin(0.01));
  CHECK(expected.beyond_wall_mm(cell(97.2, 107)) == Approx(-2.8).margin(0.01));
  CHECK(std::isnan(expected.beyond_wall_mm(cell(99.8, 103))));  // on the model
  CHECK(std::isnan(expected.beyond_wall_mm(cell(105, 105))));
  CHECK(std::isnan(expected.beyond_wall_mm(cell(96.0, 105))));  // 4 mm off: beyond the search
  CHECK(std::isnan(expected.beyond_wall_mm(cell(105, 99.0))));  // off a wall across the scan axis
  // The box turned 30 degrees: off its wall facing 30 degrees from X a sample counts (0.3 mm off it is 0.35 mm off
  // along X); off the wall facing 120 degrees it does not (nearer across X than along it).
  const Model turned = box_scene(30.0).model;
  const auto off_wall = [&](double normal_deg, double distance) {
    const double a = normal_deg * M_PI / 180.0;
    return Eigen::Vector2d(105 + (5 + distance) * std::cos(a), 105 + (5 + distance) * std::sin(a));
  };
  cv::Mat2f turned_samples = samples.clone();
  const Eigen::Vector2d facing = off_wall(30, 0.3), sideways = off_wall(120, 0.3);
  turned_samples(cell(facing.x(), facing.y())) =
      cv::Vec2f(static_cast<float>(facing.x()), static_cast<float>(facing.y()));
  turned_samples(cell(sideways.x(), sideways.y())) =
      cv::Vec2f(static_cast<float>(sideways.x()), static_cast<float>(sideways.y()));
  const ExpectedLayer of_turned = expected_for_layer(turned, raster, grid, turned_samples, 1.0, 0.2);
  CHECK(of_turned.beyond_wall_mm(cell(facing.x(), facing.y())) == Approx(0.3 / std::cos(M_PI / 6)).margin(0.01));
  CHECK(std::isnan(of_turned.beyond_wall_mm(cell(sideways.x(), sideways.y()))));
  // Across the scan axis (Y here), off the walls facing it; the wall facing 120 degrees faces Y more than X.
  CHECK(expected.beyond_wall_across_mm(cell(105, 99.0)) == Approx(-1.0).margin(0.01));
  CHECK(expected.beyond_wall_across_mm(cell(105, 110.6)) == Approx(0.6).margin(0.01));
  CHECK(std::isnan(expected.beyond_wall_across_mm(cell(99.6, 105))));
  CHECK(std::isnan(expected.beyond_wall_across_mm(cell(105, 105))));
  CHECK(of_turned.beyond_wall_across_mm(cell(sideways.x(), sideways.y())) ==
        Approx(0.3 / std::cos(M_PI / 6)).margin(0.01));
  CHECK(std::isnan(of_turned.beyond_wall_across_mm(cell(facing.x(), facing.y()))));

  // When the head steps along Y the two swap.
  ExpectedLayerOptions along_y;
  along_y.scan_axis = layerscan::BedAxis::kY;
  const ExpectedLayer by_y = expected_for_layer(placed, raster, grid, samples, 1.0, 0.2, along_y);
  CHECK(by_y.beyond_wall_mm(cell(105, 99.0)) == Approx(-1.0).margin(0.01));
  CHECK(std::isnan(by_y.beyond_wall_mm(cell(99.6, 105))));
  CHECK(by_y.beyond_wall_across_mm(cell(99.6, 105)) == Approx(-0.27).margin(0.01));
  along_y.beyond_wall_mm = 0;  // off: NaN everywhere
  const ExpectedLayer none = expected_for_layer(placed, raster, grid, samples, 1.0, 0.2, along_y);
  CHECK(cv::countNonZero(none.beyond_wall_mm == none.beyond_wall_mm) == 0);
  CHECK(cv::countNonZero(none.beyond_wall_across_mm == none.beyond_wall_across_mm) == 0);
}

// Issue 15, case 11: a grid's size is checked before the narrowing to int and before allocating.
TEST_CASE("grid lattice: a grid beyond the cell cap is refused", "[in_situ][badarg]") {
  int rows = 0;
  int columns = 0;
  CHECK_THROWS_AS(GridLattice{0.02}.grid_for({0, 0}, {1e6, 1e6}, rows, columns), DataError);
  CHECK_THROWS_WITH(GridLattice{0.02}.grid_for({0, 0}, {1e6, 1e6}, rows, columns), Catch::Contains("cell_mm 0.02"));
  GridLattice{0.2}.grid_for({95, 95}, {115, 115}, rows, columns);
  CHECK(rows == 101);
  CHECK(columns == 101);
}
