// The `layerscan` executable end to end: sample -> replay, and the errors a user sees for bad folders.
#include <catch2/catch.hpp>

#include <algorithm>
#include <fstream>
#include <nlohmann/json.hpp>

#include "layerscan/common/atomic_file.h"
#include "temp_folder.h"

using layerscan::testing::run_command;
using layerscan::testing::shell_quoted;
using layerscan::testing::TempFolder;

namespace {

const std::string kLayerscan = LAYERSCAN_BINARY_PATH;

nlohmann::json read_json(const std::filesystem::path& path) {
  return nlohmann::json::parse(layerscan::read_file(path));
}

// One rendered sample per test run (rendering 130 frames takes a few seconds).
const std::filesystem::path& sample_folder() {
  static TempFolder folder("layerscan-sample");
  static bool made = false;
  if (!made) {
    std::string output;
    REQUIRE(run_command(kLayerscan + " sample --out " + shell_quoted(folder.path()), output) == 0);
    made = true;
  }
  return folder.path();
}

}  // namespace

TEST_CASE("replay of the rendered sample recovers the staircase through drift", "[cli][replay]") {
  TempFolder out;
  std::string output;
  const int status =
      run_command(kLayerscan + " replay --config " + LAYERSCAN_SOURCE_DIR + "/configs/seed-report.json --reference " +
                      shell_quoted(sample_folder() / "reference") + " --scan " +
                      shell_quoted(sample_folder() / "scan") + " --out " + shell_quoted(out.path()),
                  output);
  INFO(output);
  REQUIRE(status == 0);
  for (const char* file : {"heights.csv", "heightmap.png", "heightmap_bed.tiff", "points.ply", "summary.json"}) {
    CHECK(std::filesystem::is_regular_file(out / file));
  }
  const auto truth = read_json(sample_folder() / "truth.json");
  const auto summary = read_json(out / "summary.json");
  CHECK(summary["frames"] == 65);
  CHECK(std::abs(summary["bed"]["median_mm"].get<double>()) < 0.03);
  CHECK(summary["bed"]["robust_spread_mm"].get<double>() < 0.05);
  const auto& levels = summary["levels"];
  REQUIRE(levels.size() == 3);
  for (int i = 0; i < 3; ++i) {
    INFO("level " << i);
    CHECK(levels[i]["height_mm"].get<double>() == Approx(truth["levels_mm"][i].get<double>()).margin(0.05));
    // Each tread is 12 x 24 mm; the lit part of it is most of that.
    CHECK(levels[i]["area_mm2"].get<double>() > 150.0);
    CHECK(levels[i]["area_mm2"].get<double>() < 12.0 * 24.0 * 1.1);
  }

  // heights.csv: 65 lines of 480 fields, empty where unmeasured.
  std::ifstream csv(out / "heights.csv");
  std::string line;
  int lines = 0;
  while (std::getline(csv, line)) {
    ++lines;
    CHECK(std::count(line.begin(), line.end(), ',') == 479);
  }
  CHECK(lines == 65);
  const std::string ply = layerscan::read_file(out / "points.ply");
  CHECK(ply.rfind("ply\nformat ascii 1.0\n", 0) == 0);
  CHECK_THAT(ply, Catch::Contains("element vertex " + std::to_string(summary["points"].get<int>())));
}

TEST_CASE("replay refuses bad folders with the file's name and writes nothing", "[cli][replay][badarg]") {
  TempFolder work;
  std::filesystem::copy(sample_folder() / "reference", work / "reference");
  std::filesystem::copy(sample_folder() / "scan", work / "scan");
  const auto replay = [&](const std::string& scan, std::string& output) {
    return run_command(kLayerscan + " replay --reference " + shell_quoted(work / "reference") + " --scan " +
                           shell_quoted(scan) + " --out " + shell_quoted(work / "out"),
                       output);
  };
  std::string output;

  SECTION("missing folder") {
    CHECK(replay((work / "nowhere").string(), output) == 1);
    CHECK_THAT(output, Catch::Contains("nowhere") && Catch::Contains("not a directory"));
  }
  SECTION("truncated frame") {
    const auto victim = work / "scan" / "frame0030.jpg";
    const std::string bytes = layerscan::read_file(victim);
    layerscan::write_file_atomically(victim, bytes.substr(0, bytes.size() * 2 / 3));
    CHECK(replay((work / "scan").string(), output) == 1);
    CHECK_THAT(output, Catch::Contains("frame0030.jpg: truncated JPEG"));
  }
  SECTION("frame of another size") {
    std::filesystem::remove(work / "scan" / "frame0010.jpg");
    std::filesystem::copy(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "tests/data/small.png",
                          work / "scan" / "frame0010.png");
    CHECK(replay((work / "scan").string(), output) == 1);
    CHECK_THAT(output, Catch::Contains("frame0010.png: frame is 32x24, expected 640x480"));
  }
  SECTION("count mismatch") {
    std::filesystem::remove(work / "scan" / "frame0064.jpg");
    CHECK(replay((work / "scan").string(), output) == 1);
    CHECK_THAT(output, Catch::Contains("has 65 frames") && Catch::Contains("has 64"));
  }
  SECTION("a folder without a laser line") {
    std::filesystem::create_directories(work / "dark");
    for (int i = 0; i < 65; ++i) {
      char name[32];
      std::snprintf(name, sizeof(name), "frame%04d.png", i);
      std::filesystem::copy(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "tests/data/dark640x480.png",
                            work / "dark" / name);
    }
    CHECK(replay((work / "dark").string(), output) == 1);
    CHECK_THAT(output, Catch::Contains("no laser line"));
  }
  INFO(output);
  CHECK_FALSE(std::filesystem::exists(work / "out" / "summary.json"));
  CHECK_FALSE(std::filesystem::exists(work / "out" / "heights.csv"));
}

TEST_CASE("a bad profile is reported with file and field", "[cli][badarg]") {
  TempFolder work;
  layerscan::write_file_atomically(work / "bad.json", R"({"scanner": {"baseline_mm": "long"}})");
  std::string output;
  CHECK(run_command(kLayerscan + " replay --config " + shell_quoted(work / "bad.json") + " --reference " +
                        shell_quoted(sample_folder() / "reference") + " --scan " +
                        shell_quoted(sample_folder() / "scan") + " --out " + shell_quoted(work / "out"),
                    output) == 1);
  CHECK_THAT(output, Catch::Contains("bad.json: scanner.baseline_mm: expected a number"));
}

// Issue 15, case 12: a misspelt key kept its default silently, and laser_colour was never checked.
TEST_CASE("replay warns about a profile's unknown keys and refuses an unknown laser_colour", "[cli][badarg]") {
  TempFolder work;
  const std::string folders = " --reference " + shell_quoted(sample_folder() / "reference") + " --scan " +
                              shell_quoted(sample_folder() / "scan") + " --out " + shell_quoted(work / "out");
  layerscan::write_file_atomically(work / "typo.json", R"({"scanner": {"baseline": 37.3, "step_mm": 1.0}})");
  std::string output;
  CHECK(run_command(kLayerscan + " replay --config " + shell_quoted(work / "typo.json") + folders, output) == 0);
  CHECK_THAT(output, Catch::Contains("[warning]") && Catch::Contains("typo.json: scanner.baseline: unknown key"));

  layerscan::write_file_atomically(work / "colour.json", R"({"scanner": {"laser_colour": "purple"}})");
  CHECK(run_command(kLayerscan + " replay --config " + shell_quoted(work / "colour.json") + folders, output) == 1);
  CHECK_THAT(output, Catch::Contains("colour.json: scanner.laser_colour: \"purple\" is not one of: red, green, blue"));
}
