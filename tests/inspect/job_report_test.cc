// The job folder: per-layer pictures, raw maps and numbers, report.json / report.html, the surface PLY.
#include <catch2/catch.hpp>

#include <cmath>
#include <cstring>
#include <limits>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/inspect/job_report.h"
#include "temp_folder.h"

using namespace layerscan::inspect;
using layerscan::ScanLayer;
using layerscan::testing::TempFolder;

namespace {

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

// A 50 x 40 mm grid at 0.25 mm from (100, 100); a 30 x 20 mm block printed to z = 2 mm in the middle.
GridGeometry test_grid() {
  GridGeometry grid;
  grid.origin_mm = {100.0, 100.0};
  grid.cell_mm = 0.25;
  return grid;
}

cv::Mat1f block_heights(const GridGeometry& grid, double z_mm) {
  cv::Mat1f expected(160, 200, kNaN);
  for (int row = 0; row < expected.rows; ++row) {
    for (int column = 0; column < expected.cols; ++column) {
      const Eigen::Vector2d at = grid.centre_of(row, column);
      if (at.x() > 110 && at.x() < 140 && at.y() > 110 && at.y() < 130)
        expected(row, column) = static_cast<float>(z_mm);
    }
  }
  return expected;
}

// The block with a 4 x 4 mm hole 1 mm deep at x 120..124, y 114..118, and a band of unmeasured cells.
LayerResult layer_with_hole(int index) {
  LayerResult layer;
  layer.id = ScanLayer::layer(index);
  layer.z_mm = 2.0;
  layer.scanned = true;
  layer.frames = 51;
  layer.scan_seconds = 12.5;
  layer.grid = test_grid();
  layer.expected_mm = block_heights(layer.grid, 2.0);
  layer.measured_mm = cv::Mat1f(layer.expected_mm.size(), 0.0f);
  for (int row = 0; row < layer.measured_mm.rows; ++row) {
    for (int column = 0; column < layer.measured_mm.cols; ++column) {
      const Eigen::Vector2d at = layer.grid.centre_of(row, column);
      const float expected = layer.expected_mm(row, column);
      float value = std::isfinite(expected) ? expected : 0.0f;
      if (at.x() > 120 && at.x() < 124 && at.y() > 114 && at.y() < 118) value -= 1.0f;
      if (at.x() > 136 && at.x() < 137) value = kNaN;  // a laser shadow
      layer.measured_mm(row, column) = value;
    }
  }
  layer.comparison = compare_layer(layer.measured_mm, layer.expected_mm, layer.grid, DefectOptions{});
  layer.notes.push_back("synthetic <layer> & notes");
  return layer;
}

JobInfo test_info() {
  JobInfo info;
  info.job = "block <b>&\"test\"";
  info.gcode_file = "block.gcode";
  info.model_file = "block.stl";
  info.model_summary = "12 triangles, closed";
  info.model_placement_mm = {125.0, 120.0, 0.0};
  info.placement_source = "explicit";
  info.profile = "seed-report";
  info.camera = "virtual 640x480";
  info.printer = "virtual";
  info.started_at = "2024-08-05T10:00:00";
  info.layer_count = 10;
  return info;
}

nlohmann::json read_json(const std::filesystem::path& path) {
  return nlohmann::json::parse(layerscan::read_file(path));
}

// The vertex count in a PLY header.
long long ply_vertices(const std::string& ply) {
  const auto at = ply.find("element vertex ");
  if (at == std::string::npos) return -1;
  return std::stoll(ply.substr(at + 15));
}

std::size_t count_of(const std::string& text, const std::string& part) {
  std::size_t count = 0;
  for (std::size_t at = text.find(part); at != std::string::npos; at = text.find(part, at + 1)) ++count;
  return count;
}

}  // namespace

TEST_CASE("a layer with a known defect: files, numbers, pictures, report", "[report]") {
  TempFolder folder;
  const LayerResult layer = layer_with_hole(3);
  REQUIRE(layer.comparison.defects.size() == 1);  // the premise: the comparison finds the hole

  JobReportWriter writer(folder / "job", test_info());
  writer.add_layer(layer);
  JobSummary summary;
  summary.state = "finished";
  summary.print_time_s = 600.0;
  summary.scan_overhead_s = 12.5;
  summary.layers_printed = 10;
  writer.finish(summary);

  const auto layer_folder = folder / "job" / "layers" / "0003";
  CHECK(writer.layer_folder(ScanLayer::layer(3)) == layer_folder);
  CHECK(writer.layer_folder(ScanLayer::reference()) == folder / "job" / "layers" / "reference");
  for (const char* name : {"measured.png", "expected.png", "deviation.png", "measured.tiff", "expected.tiff",
                           "deviation.tiff", "layer.json"}) {
    INFO(name);
    CHECK(std::filesystem::is_regular_file(layer_folder / name));
  }
  for (const char* name : {"report.json", "report.html", "points.ply"}) {
    INFO(name);
    CHECK(std::filesystem::is_regular_file(folder / "job" / name));
  }
  // No temp files are left behind.
  for (const auto& entry : std::filesystem::recursive_directory_iterator(folder / "job")) {
    CHECK(entry.path().filename().string().find(".tmp") == std::string::npos);
  }

  // Raw maps: float32, the grid's size, NaN kept.
  const cv::Mat measured = cv::imread((layer_folder / "measured.tiff").string(), cv::IMREAD_UNCHANGED);
  REQUIRE(measured.type() == CV_32F);
  REQUIRE(measured.size() == layer.measured_mm.size());
  CHECK(measured.at<float>(80, 100) == Approx(2.0));
  CHECK(std::isnan(measured.at<float>(80, 145)));  // x = 136.25: the shadow
  const cv::Mat deviation = cv::imread((layer_folder / "deviation.tiff").string(), cv::IMREAD_UNCHANGED);
  REQUIRE(deviation.type() == CV_32F);
  CHECK(deviation.at<float>(64, 88) == Approx(-1.0));  // (122, 116): in the hole

  // Pictures: a 50 mm wide grid is drawn a few hundred pixels wide; the hole is blue, sound material white,
  // cells outside the checked area dark.
  const cv::Mat picture = cv::imread((layer_folder / "deviation.png").string(), cv::IMREAD_COLOR);
  REQUIRE(!picture.empty());
  CHECK(picture.cols >= 400);
  const int zoom = 2;  // 480 px / 200 cells
  const auto pixel = [&](double x_mm, double y_mm) {
    const int column = static_cast<int>((x_mm - 100.0 + 0.125) / 0.25);
    const int row = static_cast<int>((y_mm - 100.0 + 0.125) / 0.25);
    return picture.at<cv::Vec3b>(28 + row * zoom + zoom / 2, 10 + column * zoom + zoom / 2);
  };
  const cv::Vec3b hole = pixel(122.0, 116.0);
  CHECK(hole[0] > hole[2] + 60);  // blue over red (BGR)
  const cv::Vec3b sound = pixel(130.0, 125.0);
  CHECK(sound[0] > 220);
  CHECK(sound[1] > 220);
  CHECK(sound[2] > 220);
  const cv::Vec3b unchecked = pixel(101.0, 101.0);
  CHECK(unchecked[0] < 80);
  CHECK(unchecked[2] < 80);
  CHECK(cv::imread((layer_folder / "measured.png").string()).cols >= 400);

  // layer.json
  const auto layer_json = read_json(layer_folder / "layer.json");
  CHECK(layer_json["index"] == 3);
  CHECK(layer_json["z_mm"].get<double>() == Approx(2.0));
  CHECK(layer_json["scanned"] == true);
  CHECK(layer_json["frames"] == 51);
  CHECK(layer_json["grid"]["rows"] == 160);
  CHECK(layer_json["grid"]["cols"] == 200);
  CHECK(layer_json["grid"]["cell_mm"].get<double>() == Approx(0.25));
  CHECK(layer_json["coverage"].get<double>() == Approx(layer.comparison.coverage));
  CHECK(layer_json["coverage"].get<double>() < 1.0);  // the shadow
  CHECK(layer_json["images"]["deviation"] == "deviation.png");
  REQUIRE(layer_json["defects"].size() == 1);
  const auto& hole_json = layer_json["defects"][0];
  CHECK(hole_json["type"] == "missing_material");
  CHECK(hole_json["bbox_mm"][0].get<double>() == Approx(120.0).margin(0.3));
  CHECK(hole_json["bbox_mm"][1].get<double>() == Approx(114.0).margin(0.3));
  CHECK(hole_json["bbox_mm"][2].get<double>() == Approx(124.0).margin(0.3));
  CHECK(hole_json["bbox_mm"][3].get<double>() == Approx(118.0).margin(0.3));
  CHECK(hole_json["area_mm2"].get<double>() == Approx(15 * 15 * 0.0625).margin(1e-6));  // cell centres inside
  CHECK(hole_json["max_deviation_mm"].get<double>() == Approx(-1.0).margin(1e-4));
  CHECK(hole_json["centroid_mm"][0].get<double>() == Approx(122.0).margin(0.2));

  // report.json
  const auto report = read_json(folder / "job" / "report.json");
  CHECK(report["job"] == test_info().job);
  CHECK(report["model"]["file"] == "block.stl");
  CHECK(report["state"] == "finished");
  CHECK(report["print_time_s"].get<double>() == Approx(600.0));
  CHECK(report["scan_overhead_s"].get<double>() == Approx(12.5));
  CHECK(report["profile"] == "seed-report");
  CHECK(report["camera"] == "virtual 640x480");
  CHECK(report["printer"] == "virtual");
  CHECK(report["started_at"] == "2024-08-05T10:00:00");
  CHECK(report["layer_count"] == 10);
  CHECK(report["defect_count"] == 1);
  CHECK(report["defects_by_type"]["missing_material"] == 1);
  CHECK(report["defects_by_type"]["excess"] == 0);
  REQUIRE(report["layers"].size() == 1);
  const auto& entry = report["layers"][0];
  CHECK(entry["index"] == 3);
  CHECK(entry["z_mm"].get<double>() == Approx(2.0));
  CHECK(entry["coverage"].get<double>() == Approx(layer.comparison.coverage));
  REQUIRE(entry["defects"].size() == 1);
  CHECK(entry["defects"][0]["type"] == "missing_material");
  CHECK(entry["defects"][0]["bbox_mm"].size() == 4);
  CHECK(entry["defects"][0]["area_mm2"].get<double>() == Approx(15 * 15 * 0.0625).margin(1e-6));
  CHECK(entry["defects"][0]["max_deviation_mm"].get<double>() == Approx(-1.0).margin(1e-4));

  // report.html: the layer's section with its pictures, the defect row with its thumbnail, escaped inputs.
  const std::string html = layerscan::read_file(folder / "job" / "report.html");
  CHECK_THAT(html, Catch::Contains("id=\"layer-3\""));
  CHECK_THAT(html, Catch::Contains("src=\"layers/0003/measured.png\""));
  CHECK_THAT(html, Catch::Contains("src=\"layers/0003/expected.png\""));
  // The defect once, as a physical object: its number, type, layers and where.
  CHECK_THAT(html, Catch::Contains("<tr class=\"defect\"><td class=\"num\">1</td><td>missing_material</td>"
                                   "<td class=\"num\"><a href=\"#layer-3\">3</a> (z "));
  CHECK_THAT(html, Catch::Contains("<td class=\"num\">122.0, 116.0</td>"));
  CHECK_THAT(html, Catch::Contains("<img class=\"thumb\" src=\"layers/0003/deviation.png\""));
  CHECK_THAT(html, Catch::Contains("<svg"));
  CHECK_THAT(html, Catch::Contains("class=\"defect-layer\""));
  CHECK_THAT(html, Catch::Contains("block &lt;b&gt;&amp;&quot;test&quot;"));
  CHECK_THAT(html, Catch::Contains("synthetic &lt;layer&gt; &amp; notes"));
  CHECK_THAT(html, !Catch::Contains("<b>&"));
  CHECK_THAT(html, !Catch::Contains("http"));  // self-contained: nothing fetched from elsewhere

  // points.ply: one vertex per measured cell.
  const std::string ply = layerscan::read_file(folder / "job" / "points.ply");
  CHECK(ply.rfind("ply\nformat binary_little_endian 1.0\n", 0) == 0);
  const int measured_cells = cv::countNonZero(layer.measured_mm == layer.measured_mm);
  CHECK(ply_vertices(ply) == measured_cells);
  const auto header_end = ply.find("end_header\n") + 11;
  CHECK(ply.size() - header_end == static_cast<std::size_t>(measured_cells) * 15);
}

TEST_CASE("layers added later keep the earlier ones, a rescan replaces its layer", "[report]") {
  TempFolder folder;
  JobReportWriter writer(folder.path(), test_info());
  writer.add_layer(layer_with_hole(0));
  const std::string first_layer_json = layerscan::read_file(folder / "layers/0000/layer.json");
  const std::string first_picture = layerscan::read_file(folder / "layers/0000/deviation.png");

  LayerResult skipped;
  skipped.id = ScanLayer::layer(1);
  skipped.z_mm = 2.2;
  skipped.unscanned_reason = "camera <failed>";
  writer.add_layer(skipped);
  writer.add_layer(layer_with_hole(2));

  auto report = read_json(folder / "report.json");
  REQUIRE(report["layers"].size() == 3);
  CHECK(report["layers"][0]["index"] == 0);
  CHECK(report["layers"][1]["index"] == 1);
  CHECK(report["layers"][1]["scanned"] == false);
  CHECK(report["layers"][1]["unscanned_reason"] == "camera <failed>");
  CHECK(report["layers"][2]["index"] == 2);
  CHECK(report["state"] == "running");
  CHECK(report["defect_count"] == 2);
  // The same hole on layers 0 and 2 is one physical defect: listed once, with the layers it was seen on.
  REQUIRE(report["defect_tracks"].size() == 1);
  CHECK(report["defect_tracks"][0]["id"] == 1);
  CHECK(report["defect_tracks"][0]["seen_on"] == nlohmann::json::array({0, 2}));
  CHECK(report["defect_tracks"][0]["first_layer"] == 0);
  CHECK(report["defect_tracks"][0]["last_layer"] == 2);
  CHECK(report["defect_tracks"][0]["extent_mm"].size() == 4);
  CHECK(layerscan::read_file(folder / "layers/0000/layer.json") == first_layer_json);
  CHECK(layerscan::read_file(folder / "layers/0000/deviation.png") == first_picture);
  CHECK_FALSE(std::filesystem::exists(folder / "layers/0001/deviation.png"));
  const std::string html = layerscan::read_file(folder / "report.html");
  CHECK_THAT(html, Catch::Contains("id=\"layer-0\"") && Catch::Contains("id=\"layer-2\""));
  CHECK_THAT(html, Catch::Contains("not scanned: camera &lt;failed&gt;"));
  CHECK_THAT(html, Catch::Contains("<th>defects</th><td>1 (2 sightings over the layers)</td>"));
  CHECK(count_of(html, "<tr class=\"defect\">") == 1);
  // Only the numbers are kept in memory.
  REQUIRE(writer.layers().size() == 3);
  CHECK(writer.layers()[0].measured_mm.empty());
  CHECK(writer.layers()[0].map_size() == cv::Size(200, 160));

  // Layer 1 scanned after all: its entry is replaced, not duplicated.
  writer.add_layer(layer_with_hole(1));
  report = read_json(folder / "report.json");
  REQUIRE(report["layers"].size() == 3);
  CHECK(report["layers"][1]["scanned"] == true);
  CHECK(report["defect_count"] == 3);
  REQUIRE(report["defect_tracks"].size() == 1);
  CHECK(report["defect_tracks"][0]["seen_on"] == nlohmann::json::array({0, 1, 2}));

  JobSummary paused;
  paused.state = "paused";
  paused.message = "filament runout";
  writer.update(paused);
  report = read_json(folder / "report.json");
  CHECK(report["state"] == "paused");
  CHECK(report["message"] == "filament runout");
}

TEST_CASE("a layer that cannot be written leaves the earlier files intact", "[report][badarg]") {
  TempFolder folder;
  JobReportWriter writer(folder.path(), test_info());
  writer.add_layer(layer_with_hole(0));
  const std::string report_before = layerscan::read_file(folder / "report.json");
  const std::string html_before = layerscan::read_file(folder / "report.html");

  LayerResult broken = layer_with_hole(1);
  broken.expected_mm = cv::Mat1f(10, 10, 1.0f);
  CHECK_THROWS_AS(writer.add_layer(broken), layerscan::DataError);
  CHECK(layerscan::read_file(folder / "report.json") == report_before);
  CHECK(layerscan::read_file(folder / "report.html") == html_before);
  CHECK(writer.layers().size() == 1);

  // The layer's folder cannot be created (a file is in the way): FileError naming it, reports unchanged.
  layerscan::write_file_atomically(folder / "layers" / "0002", "in the way");
  try {
    writer.add_layer(layer_with_hole(2));
    FAIL("no exception");
  } catch (const layerscan::FileError& error) {
    CHECK_THAT(error.what(), Catch::Contains((folder / "layers" / "0002").string()));
  }
  CHECK(layerscan::read_file(folder / "report.json") == report_before);
  CHECK(read_json(folder / "report.json")["layers"].size() == 1);
}

TEST_CASE("a job folder that cannot be created is a FileError naming it", "[report][badarg]") {
  TempFolder folder;
  layerscan::write_file_atomically(folder / "plain-file", "not a folder");
  const auto job = folder / "plain-file" / "job";
  try {
    JobReportWriter writer(job, test_info());
    FAIL("no exception");
  } catch (const layerscan::FileError& error) {
    CHECK_THAT(error.what(), Catch::Contains(job.string()));
  }
  JobReportOptions bad;
  bad.flush_every = 0;
  CHECK_THROWS_AS(JobReportWriter(folder / "job", test_info(), bad), layerscan::ConfigError);
}

TEST_CASE("the cumulative surface unites the layers' grids, later layers on top", "[report]") {
  TempFolder folder;
  JobReportOptions options;
  options.flush_every = 100;
  JobReportWriter writer(folder.path(), test_info(), options);
  GridGeometry grid;
  grid.origin_mm = {50.0, 60.0};
  grid.cell_mm = 0.5;
  LayerResult first;
  first.id = ScanLayer::layer(0);
  first.scanned = true;
  first.z_mm = 0.2;
  first.grid = grid;
  first.measured_mm = cv::Mat1f(10, 10, 0.2f);
  first.expected_mm = cv::Mat1f(10, 10, 0.2f);
  first.comparison = compare_layer(first.measured_mm, first.expected_mm, grid, DefectOptions{});
  writer.add_layer(first);
  // The first layer writes the PLY at once; later ones only every flush_every layers or on finish.
  CHECK(ply_vertices(layerscan::read_file(folder / "points.ply")) == 100);

  LayerResult second = first;
  second.id = ScanLayer::layer(1);
  second.z_mm = 0.4;
  second.grid.origin_mm = {52.5, 58.0};  // 5 cells right, 4 cells up
  second.measured_mm = cv::Mat1f(10, 10, 0.4f);
  second.measured_mm(0, 0) = kNaN;
  second.expected_mm = cv::Mat1f(10, 10, 0.4f);
  second.comparison = compare_layer(second.measured_mm, second.expected_mm, second.grid, DefectOptions{});
  writer.add_layer(second);
  CHECK(ply_vertices(layerscan::read_file(folder / "points.ply")) == 100);
  writer.finish(JobSummary{});

  const std::string ply = layerscan::read_file(folder / "points.ply");
  // Union of two 10 x 10 grids overlapping in 5 x 6 cells: 170 cells, one of them unmeasured.
  REQUIRE(ply_vertices(ply) == 169);
  const auto header_end = ply.find("end_header\n") + 11;
  REQUIRE(ply.size() - header_end == 169u * 15u);
  int high = 0;
  float min_x = 1e9f, max_x = -1e9f, min_y = 1e9f, max_y = -1e9f;
  for (std::size_t i = 0; i < 169; ++i) {
    float xyz[3];
    std::memcpy(xyz, ply.data() + header_end + i * 15, 12);
    if (xyz[2] > 0.3f) ++high;
    min_x = std::min(min_x, xyz[0]);
    max_x = std::max(max_x, xyz[0]);
    min_y = std::min(min_y, xyz[1]);
    max_y = std::max(max_y, xyz[1]);
  }
  CHECK(high == 99);  // the second layer wins where both measured
  CHECK(min_x == Approx(50.0));
  CHECK(max_x == Approx(57.0));
  CHECK(min_y == Approx(58.0));
  CHECK(max_y == Approx(64.5));
}

TEST_CASE("unscanned layers are grouped by their reason, whatever numbers it carries", "[report]") {
  std::vector<LayerResult> layers(4);
  layers[0].id = ScanLayer::layer(3);
  layers[0].scanned = true;
  layers[1].id = ScanLayer::layer(9);
  layers[1].unscanned_reason =
      "the head was not at the planned snapshot position (M114 45.20, 110.00, 4.40, planned 46)";
  layers[2].id = ScanLayer::layer(12);
  layers[2].unscanned_reason = "camera failed: select() timeout";
  layers[3].id = ScanLayer::layer(14);
  layers[3].unscanned_reason =
      "the head was not at the planned snapshot position (M114 45.30, 110.00, 5.40, planned 46)";
  const std::vector<UnscannedGroup> groups = unscanned_by_reason(layers);
  REQUIRE(groups.size() == 2);
  CHECK(groups[0].reason == "the head was not at the planned snapshot position");
  CHECK(groups[0].layers == std::vector<ScanLayer>{ScanLayer::layer(9), ScanLayer::layer(14)});
  CHECK(groups[0].describe() == "layers 9, 14: " + layers[1].unscanned_reason);
  CHECK(groups[1].describe() == "layer 12: camera failed: select() timeout");
}
