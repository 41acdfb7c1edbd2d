// `layerscan replay --model`: a rendered scan of box.stl checked against the model, end to end through the binary.
#include <catch2/catch.hpp>

#include <cmath>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "layerscan/common/atomic_file.h"
#include "layerscan/inspect/model.h"
#include "layerscan/inspect/scanner_profile.h"
#include "layerscan/sim/laser_scene.h"
#include "stl_builder.h"
#include "temp_folder.h"

using layerscan::testing::run_command;
using layerscan::testing::shell_quoted;
using layerscan::testing::TempFolder;

namespace {

const std::string kLayerscan = LAYERSCAN_BINARY_PATH;

// Where the box stands in the rendered scene (its bounding-box centre), and the blob on its top.
constexpr double kBoxX = 30.0, kBoxY = 3.0;
constexpr double kBlobX0 = 33.0, kBlobX1 = 39.0, kBlobY0 = 6.0, kBlobY1 = 12.0, kBlobHeight = 2.0;
// The head steps from 12 to 56 mm (1 mm, the default step): bare bed on both sides of the box and its shadow.
// The replay counts the scan from its first frame, so the scan's x is the bed's minus kScanStart_mm.
constexpr int kSteps = 45;
constexpr double kScanStart_mm = 12.0;

nlohmann::json read_json(const std::filesystem::path& path) {
  return nlohmann::json::parse(layerscan::read_file(path));
}

std::filesystem::path box_stl() {
  const auto data = layerscan::testing::shared_data_dir();
  if (data.empty() || !std::filesystem::is_regular_file(data / "models" / "box.stl")) return {};
  return data / "models" / "box.stl";
}

// The placed model's heights on a 0.1 mm grid, looked up nearest (Model::top_at per renderer query is slow).
struct ModelSurface {
  cv::Mat1f heights;
  Eigen::Vector2d origin_mm;
  double cell_mm = 0.1;
  bool blob = false;

  double operator()(double x_mm, double y_mm) const {
    double height = 0.0;
    const int column = static_cast<int>(std::lround((x_mm - origin_mm.x()) / cell_mm));
    const int row = static_cast<int>(std::lround((y_mm - origin_mm.y()) / cell_mm));
    if (column >= 0 && row >= 0 && column < heights.cols && row < heights.rows && std::isfinite(heights(row, column))) {
      height = heights(row, column);
    }
    if (blob && x_mm >= kBlobX0 && x_mm <= kBlobX1 && y_mm >= kBlobY0 && y_mm <= kBlobY1) height += kBlobHeight;
    return height;
  }
};

// reference/ (bare bed), good/ (the box) and blob/ (the box with a blob on top), rendered once per run the way
// `layerscan sample` renders its frames, with the default profile's geometry.
const std::filesystem::path& rendered_scans() {
  static TempFolder folder("layerscan-model-scan");
  static bool made = false;
  if (made) return folder.path();
  layerscan::inspect::Model model = layerscan::inspect::Model::load_stl(box_stl());
  model.place({kBoxX, kBoxY, 0.0}, 0.0);
  ModelSurface surface;
  surface.origin_mm = model.placed_min_mm().head<2>() - Eigen::Vector2d(1.0, 1.0);
  const int columns = static_cast<int>((model.placed_max_mm().x() - model.placed_min_mm().x() + 2.0) / surface.cell_mm);
  const int rows = static_cast<int>((model.placed_max_mm().y() - model.placed_min_mm().y() + 2.0) / surface.cell_mm);
  surface.heights = model.expected_heights(surface.origin_mm, surface.cell_mm, columns, rows, 1e9);
  ModelSurface with_blob = surface;
  with_blob.blob = true;
  const double top = model.placed_max_mm().z() + kBlobHeight;

  const layerscan::inspect::ScannerProfile profile;
  layerscan::sim::LaserCamera camera;
  camera.width_px = profile.camera.width_px;
  camera.height_px = profile.camera.height_px;
  camera.focal_length_px = profile.geometry.pixels_per_mm * profile.geometry.camera_to_bed_mm;
  camera.cx_px = profile.camera.cx_px;
  camera.cy_px = profile.camera.cy_px;
  camera.mount = profile.mount;
  camera.baseline_mm = profile.geometry.baseline_mm;
  camera.sheet_angle_deg = std::atan(profile.geometry.camera_to_bed_mm / profile.geometry.baseline_mm) * 180.0 / M_PI;
  layerscan::sim::LaserAppearance appearance;
  const layerscan::sim::HeightField bare{[](double, double) { return 0.0; }, 0.0};
  const layerscan::sim::HeightField good{surface, top};
  const layerscan::sim::HeightField blob{with_blob, top};
  for (const char* name : {"reference", "good", "blob"}) std::filesystem::create_directories(folder / name);
  for (int step = 0; step < kSteps; ++step) {
    layerscan::sim::CameraPose pose;
    pose.x_mm = kScanStart_mm + step * profile.step_mm;
    pose.height_mm = profile.geometry.camera_to_bed_mm;
    char name[32];
    std::snprintf(name, sizeof(name), "frame%04d.png", step);
    const auto write = [&](const char* scan, const layerscan::sim::HeightField& field, unsigned seed) {
      const cv::Mat frame = layerscan::sim::render_laser_frame(field, pose, camera, appearance, seed);
      REQUIRE(cv::imwrite((folder.path() / scan / name).string(), frame, {cv::IMWRITE_PNG_COMPRESSION, 1}));
    };
    write("reference", bare, 1000 + step);
    write("good", good, 2000 + step);
    write("blob", blob, 3000 + step);
  }
  made = true;
  return folder.path();
}

std::string replay(const std::string& scan, const std::filesystem::path& out, const std::string& extra) {
  std::string command = kLayerscan;
  command += " replay --reference ";
  command += shell_quoted(rendered_scans() / "reference");
  command += " --scan ";
  command += shell_quoted(rendered_scans() / scan);
  command += " --out ";
  command += shell_quoted(out);
  command += " --model ";
  command += shell_quoted(box_stl());
  command += " ";
  command += extra;
  return command;
}

}  // namespace

TEST_CASE("replay --model: a sound box has no defects, and the model is found where it stands",
          "[cli][replay][model]") {
  if (box_stl().empty()) {
    WARN("skipped: ../shared/data/models/box.stl is absent");
    return;
  }
  TempFolder out;
  std::string output;
  const int status = run_command(replay("good", out.path(), ""), output);
  INFO(output);
  REQUIRE(status == 0);
  CHECK_THAT(output, Catch::Contains("0 defect(s)"));
  for (const char* file : {"report.json", "report.html", "surface.ply", "points.ply", "summary.json",
                           "layers/0000/layer.json", "layers/0000/deviation.png", "layers/0000/measured.tiff"}) {
    INFO(file);
    CHECK(std::filesystem::is_regular_file(out / file));
  }
  const auto report = read_json(out / "report.json");
  CHECK(report["state"] == "finished");
  CHECK(report["model"]["placement_source"] == "registered to the scan");
  // Along the scan the surface is sampled once per 1 mm step, so an edge is only known to within a step.
  CHECK(report["model"]["placement_mm"][0].get<double>() == Approx(kBoxX - kScanStart_mm).margin(0.5));
  CHECK(report["model"]["placement_mm"][1].get<double>() == Approx(kBoxY).margin(0.2));
  REQUIRE(report["layers"].size() == 1);
  const auto& layer = report["layers"][0];
  CHECK(layer["z_mm"].get<double>() == Approx(25.0).margin(0.01));
  CHECK(layer["coverage"].get<double>() > 0.7);
  CHECK(std::abs(layer["median_deviation_mm"].get<double>()) < 0.1);
  CHECK(layer["defects"].empty());
  CHECK(report["defect_count"] == 0);
  // The replay's own point cloud is left alone by the report.
  const auto summary = read_json(out / "summary.json");
  std::string vertices = "element vertex ";
  vertices += std::to_string(summary["points"].get<int>());
  CHECK_THAT(layerscan::read_file(out / "points.ply"), Catch::Contains(vertices));
}

TEST_CASE("replay --model: a blob on the box is reported where it is", "[cli][replay][model]") {
  if (box_stl().empty()) {
    WARN("skipped: ../shared/data/models/box.stl is absent");
    return;
  }
  TempFolder out;
  std::string output;
  std::string placement = "--placement ";
  placement += std::to_string(kBoxX - kScanStart_mm);
  placement += ",";
  placement += std::to_string(kBoxY);
  placement += ",0";
  const int status = run_command(replay("blob", out.path(), placement), output);
  INFO(output);
  REQUIRE(status == 0);
  const auto report = read_json(out / "report.json");
  CHECK(report["model"]["placement_source"] == "explicit");
  REQUIRE(report["layers"].size() == 1);
  const auto& defects = report["layers"][0]["defects"];
  REQUIRE(defects.size() == 1);
  const auto& blob = defects[0];
  CHECK(blob["type"] == "excess");
  CHECK(blob["centroid_mm"][0].get<double>() == Approx((kBlobX0 + kBlobX1) / 2 - kScanStart_mm).margin(1.5));
  CHECK(blob["centroid_mm"][1].get<double>() == Approx((kBlobY0 + kBlobY1) / 2).margin(1.5));
  CHECK(blob["bbox_mm"][0].get<double>() == Approx(kBlobX0 - kScanStart_mm).margin(2.0));
  CHECK(blob["bbox_mm"][2].get<double>() == Approx(kBlobX1 - kScanStart_mm).margin(2.0));
  CHECK(blob["area_mm2"].get<double>() == Approx(36.0).margin(15.0));
  CHECK(blob["max_deviation_mm"].get<double>() == Approx(kBlobHeight).margin(0.3));
  CHECK(report["defects_by_type"]["excess"] == 1);
  const std::string html = layerscan::read_file(out / "report.html");
  CHECK_THAT(html, Catch::Contains("<td>excess</td>"));
  CHECK_THAT(html, Catch::Contains("src=\"layers/0000/deviation.png\""));
}

TEST_CASE("replay --model refuses bad options with what was wrong", "[cli][replay][model][badarg]") {
  if (box_stl().empty()) {
    WARN("skipped: ../shared/data/models/box.stl is absent");
    return;
  }
  TempFolder work;
  std::string output;
  SECTION("placement") {
    CHECK(run_command(replay("good", work / "out", "--placement 30,abc"), output) == 1);
    CHECK_THAT(output, Catch::Contains("--placement 30,abc: expected X,Y[,ROT]"));
  }
  SECTION("defect thresholds") {
    layerscan::write_file_atomically(work / "defects.json", R"({"defects": {"min_depth_mm": 0.5, "min_aera_mm2": 3}})");
    std::string option = "--defects-config ";
    option += shell_quoted(work / "defects.json");
    CHECK(run_command(replay("good", work / "out", option), output) == 1);
    CHECK_THAT(output, Catch::Contains("defects.json: defects.min_aera_mm2: unknown field"));
  }
  SECTION("model file") {
    layerscan::write_file_atomically(work / "broken.stl", "solid nothing\nendsolid\n");
    std::string command = kLayerscan;
    command += " replay --reference ";
    command += shell_quoted(rendered_scans() / "reference");
    command += " --scan ";
    command += shell_quoted(rendered_scans() / "good");
    command += " --out ";
    command += shell_quoted(work / "out");
    command += " --model ";
    command += shell_quoted(work / "broken.stl");
    CHECK(run_command(command, output) == 1);
    CHECK_THAT(output, Catch::Contains("broken.stl"));
  }
  INFO(output);
  // Bad input is refused before the replay runs: nothing is written.
  CHECK_FALSE(std::filesystem::exists(work / "out" / "summary.json"));
  CHECK_FALSE(std::filesystem::exists(work / "out" / "report.json"));
}

// Issue 15, case 11: a model check that fails after the replay left the replay's five files behind (and a model
// scaled x1e6 failed as "internal error" in OpenCV). Every input is checked, and every result computed, first.
TEST_CASE("replay --model that fails writes nothing, whatever stage fails", "[cli][replay][model][badarg]") {
  if (box_stl().empty()) {
    WARN("skipped: ../shared/data/models/box.stl is absent");
    return;
  }
  TempFolder work;
  std::string output;
  const auto run = [&](const std::string& model) {
    std::string command = kLayerscan;
    command += " replay --reference " + shell_quoted(rendered_scans() / "reference") + " --scan " +
               shell_quoted(rendered_scans() / "good") + " --out " + shell_quoted(work / "out") + " --model " +
               shell_quoted(work / model);
    return run_command(command, output);
  };
  SECTION("a model scaled x1e6") {
    layerscan::write_file_atomically(work / "huge.stl", layerscan::testing::binary_stl(layerscan::testing::box_facets(
                                                            {0, 0, 0}, {20e6, 10e6, 5e6})));
    CHECK(run("huge.stl") == 1);
    CHECK_THAT(output, Catch::Contains("huge.stl") && Catch::Contains("larger than"));
  }
  SECTION("a model the registration cannot place (it fails after the replay)") {
    // 10 um tall: no cell of it stands out of the bed, so there is nothing to register.
    layerscan::write_file_atomically(
        work / "flat.stl", layerscan::testing::binary_stl(layerscan::testing::box_facets({0, 0, 0}, {10, 10, 0.01})));
    CHECK(run("flat.stl") == 1);
    CHECK_THAT(output, Catch::Contains("flat.stl: cannot place the model"));
  }
  INFO(output);
  CHECK_THAT(output, !Catch::Contains("internal error"));
  for (const char* file : {"heights.csv", "heightmap.png", "heightmap_bed.tiff", "points.ply", "summary.json",
                           "report.json", "report.html"}) {
    INFO(file);
    CHECK_FALSE(std::filesystem::exists(work / "out" / file));
  }
}

namespace {

// The shared real staircase replayed against tests/data/stairs.stl (its treads from the scan's footprint, its
// heights the caliper's); the report, or an empty object when the shared data is absent.
nlohmann::json replay_real_stairs(const std::filesystem::path& model, const std::filesystem::path& out,
                                  const std::string& extra = "") {
  const auto shared = layerscan::testing::shared_data_dir();
  if (shared.empty()) return {};
  const auto scans = shared / "scans" / "seed-report-0508";
  std::string output;
  REQUIRE(run_command(kLayerscan + " replay --reference " + shell_quoted(scans / "05.08.24.Reference_Scan") +
                          " --scan " + shell_quoted(scans / "1mmscan_stairs") + " --config " + LAYERSCAN_SOURCE_DIR +
                          "/configs/seed-report.json --model " + shell_quoted(model) + " --out " + shell_quoted(out) +
                          extra,
                      output) == 0);
  INFO(output);
  return nlohmann::json::parse(layerscan::read_file(out / "report.json"));
}

const std::filesystem::path kStairsStl = std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "tests" / "data" / "stairs.stl";

}  // namespace

TEST_CASE("replay --model: the real staircase against its model has no defect", "[cli][replay][model][real]") {
  TempFolder work;
  const nlohmann::json report = replay_real_stairs(kStairsStl, work / "replay");
  if (report.empty()) {
    WARN("skipped: ../shared/data is absent, the real staircase was not replayed against its model");
    return;
  }
  INFO(report.dump(1));
  CHECK(report["model"]["placement_source"] == "registered to the scan");
  REQUIRE(report["layers"].size() == 1);
  const auto& layer = report["layers"][0];
  CHECK(layer["defects"].empty());
  CHECK(report["defect_count"] == 0);
  // The printed tops read their real texture (pillowing, bead ridges), within a few hundredths of the model.
  CHECK(std::abs(layer["surface_median_deviation_mm"].get<double>()) < 0.06);
  CHECK(layer["coverage"].get<double>() > 0.9);
}

TEST_CASE("replay --model: the real staircase against a model with its middle tread 1 mm higher shows it missing",
          "[cli][replay][model][real]") {
  TempFolder work;
  std::string text = layerscan::read_file(kStairsStl);
  for (std::size_t at = text.find(" 9.63"); at != std::string::npos; at = text.find(" 9.63", at + 1)) {
    text.replace(at, 5, " 10.63");
  }
  layerscan::write_file_atomically(work / "taller.stl", text);
  const nlohmann::json report = replay_real_stairs(work / "taller.stl", work / "replay", " --placement 31.15,-3.20");
  if (report.empty()) {
    WARN("skipped: ../shared/data is absent, the real staircase was not replayed against a wrong model");
    return;
  }
  bool middle_missing = false;
  for (const auto& defect : report["layers"][0]["defects"]) {
    const double x = defect["centroid_mm"][0].get<double>();
    if (defect["type"] == "missing_material" && x > 24.0 && x < 38.5 && defect["area_mm2"].get<double>() > 100.0)
      middle_missing = true;
  }
  INFO(report["layers"][0]["defects"].dump(1));
  CHECK(middle_missing);
}
