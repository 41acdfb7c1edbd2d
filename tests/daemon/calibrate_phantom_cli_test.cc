// `layerscan calibrate phantom` and `replay --calibration` end to end on the study's real staircase.
#include <catch2/catch.hpp>

#include <nlohmann/json.hpp>

#include "layerscan/common/atomic_file.h"
#include "temp_folder.h"

using layerscan::testing::run_command;
using layerscan::testing::shell_quoted;
using layerscan::testing::TempFolder;

namespace {

const std::string kLayerscan = LAYERSCAN_BINARY_PATH;
}  // namespace

TEST_CASE("phantom calibration on the real staircase brings the levels within 0.03 mm", "[cli][phantom][real]") {
  const auto shared = layerscan::testing::shared_data_dir();
  if (shared.empty()) {
    WARN("skipped: ../shared/data is absent, the real phantom calibration was not run");
    return;
  }
  const auto scans = shared / "scans" / "seed-report-0508";
  const std::string folders = " --reference " + shell_quoted(scans / "05.08.24.Reference_Scan") + " --scan " +
                              shell_quoted(scans / "1mmscan_stairs") + " --config " + LAYERSCAN_SOURCE_DIR +
                              "/configs/seed-report.json";
  TempFolder work;
  std::string output;
  REQUIRE(run_command(kLayerscan + " calibrate phantom" + folders + " --levels 4.69,9.63,14.55 -o " +
                          shell_quoted(work / "calibration.json"),
                      output) == 0);
  INFO(output);
  const auto calibration = nlohmann::json::parse(layerscan::read_file(work / "calibration.json"));
  CHECK(calibration["format"] == "layerscan-calibration");
  const double camera_to_bed = calibration["reverse_geometry"]["camera_to_bed_mm"].get<double>();
  CHECK(camera_to_bed > 60.0);  // a plausible geometry near the nominal 80 mm, not a degenerate fit
  CHECK(camera_to_bed < 100.0);
  CHECK(calibration["provenance"]["levels"].size() == 3);
  // The uncertainty of a height at any level, growing where the three levels (up to 14.55 mm) are extrapolated.
  double at_10 = 0.0, at_20 = 0.0;
  for (const auto& row : calibration["provenance"]["height_uncertainty"]) {
    if (row["height_mm"] == 10.0) {
      CHECK(row["within_range"] == true);
      at_10 = row["two_sigma_mm"].get<double>();
    }
    if (row["height_mm"] == 20.0) {
      CHECK(row["within_range"] == false);
      at_20 = row["two_sigma_mm"].get<double>();
    }
  }
  CHECK(at_10 > 0.0);
  CHECK(at_20 > 1.5 * at_10);
  CHECK_THAT(output, Catch::Contains("beyond the calibrated levels: extrapolated"));

  REQUIRE(run_command(kLayerscan + " replay" + folders + " --calibration " + shell_quoted(work / "calibration.json") +
                          " --out " + shell_quoted(work / "replay"),
                      output) == 0);
  const auto summary = nlohmann::json::parse(layerscan::read_file(work / "replay" / "summary.json"));
  CHECK_THAT(summary["calibration"]["source"].get<std::string>(), Catch::Contains("calibration.json"));
  REQUIRE(summary["levels"].size() == 3);
  const double truth[] = {4.69, 9.63, 14.55};
  for (int i = 0; i < 3; ++i) {
    INFO("level " << i);
    CHECK(summary["levels"][i]["height_mm"].get<double>() == Approx(truth[i]).margin(0.03));
  }
  CHECK(std::abs(summary["bed"]["median_mm"].get<double>()) <= 0.05);
  CHECK(summary["bed"]["robust_spread_mm"].get<double>() <= 0.05);
}

TEST_CASE("phantom calibration refuses level lists the scan cannot support", "[cli][phantom][badarg]") {
  TempFolder work;
  std::string output;
  REQUIRE(run_command(kLayerscan + " sample --out " + shell_quoted(work / "sample"), output) == 0);
  const std::string folders = " --reference " + shell_quoted(work / "sample" / "reference") + " --scan " +
                              shell_quoted(work / "sample" / "scan");
  CHECK(
      run_command(kLayerscan + " calibrate phantom" + folders + " --levels 1,2,3,4 -o " + shell_quoted(work / "c.json"),
                  output) == 1);
  CHECK_THAT(output, Catch::Contains("shows 3 flat level(s)") && Catch::Contains("--levels names 4"));
  CHECK(run_command(
            kLayerscan + " calibrate phantom" + folders + " --levels 4.69,abc -o " + shell_quoted(work / "c.json"),
            output) == 1);
  CHECK_THAT(output, Catch::Contains("--levels: \"abc\""));
  CHECK_FALSE(std::filesystem::exists(work / "c.json"));

  // On the rendered sample (exact nominal geometry) the fit returns the nominal geometry.
  REQUIRE(run_command(kLayerscan + " calibrate phantom" + folders + " --levels 4.69,9.63,14.55 -o " +
                          shell_quoted(work / "c.json"),
                      output) == 0);
  const auto calibration = nlohmann::json::parse(layerscan::read_file(work / "c.json"));
  CHECK(calibration["reverse_geometry"]["camera_to_bed_mm"].get<double>() == Approx(80.0).margin(0.3));
  CHECK(calibration["reverse_geometry"]["baseline_mm"].get<double>() == Approx(37.3).margin(0.2));
}
