#include <catch2/catch.hpp>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/inspect/scanner_profile.h"

using layerscan::parse_config;
using layerscan::inspect::load_scanner_profile;
using layerscan::inspect::scanner_profile_from_config;

TEST_CASE("the seed-report profile holds the study's geometry", "[profile]") {
  const auto profile = load_scanner_profile(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "configs/seed-report.json");
  CHECK(profile.name == "seed-report");
  CHECK(profile.camera.width_px == 640);
  CHECK(profile.camera.height_px == 480);
  CHECK(profile.geometry.camera_to_bed_mm == 80.0);
  CHECK(profile.geometry.baseline_mm == 37.3);
  CHECK(profile.geometry.pixels_per_mm == 10.6277);
  CHECK(profile.laser_angle_deg == 65.0);
  CHECK(profile.step_mm == 1.0);
  CHECK(profile.extraction.method == layerscan::inspect::LineMethod::kSeed);
  CHECK(profile.extraction.min_gradient == 30.0);
  CHECK(profile.extraction.max_edge_separation_px == 30.0);
}

TEST_CASE("the baseline follows from the laser angle when not given", "[profile]") {
  const auto profile =
      scanner_profile_from_config(parse_config(R"({"scanner": {"camera_to_bed_mm": 80, "laser_angle_deg": 65}})", "p"));
  CHECK(profile.geometry.baseline_mm == Approx(37.30).margin(0.01));
}

TEST_CASE("profile errors name the file and the field", "[profile]") {
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(R"({"extraction": {"method": "magic"}})", "p.json")),
                    Catch::Contains("p.json: extraction.method: unknown method \"magic\""));
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(R"({"scanner": {"camera_to_bed_mm": -3}})", "p.json")),
                    Catch::Contains("p.json: scanner.camera_to_bed_mm"));
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(R"({"camera": {"distortion": [1, 2]}})", "p.json")),
                    Catch::Contains("p.json: camera.distortion: expected 5 numbers"));
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(R"({"heightmap": {"cell_mm": 0}})", "p.json")),
                    Catch::Contains("p.json: heightmap.cell_mm"));
  // Issue 15, case 11: integers were cast to int before the range check, so 2^32 + 640 read as 640.
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(R"({"camera": {"width_px": 4294967936}})", "p.json")),
                    Catch::Contains("p.json: camera.width_px: value 4294967936 is outside [8, 20000]"));
  CHECK_THROWS_WITH(
      scanner_profile_from_config(parse_config(R"({"filter": {"scan_median_rows": 18446744073709551615}})", "p.json")),
      Catch::Contains("p.json: filter.scan_median_rows: value 18446744073709551615 is outside"));
  // Issue 15, case 11: 1e-6 mm cells asked OpenCV for 23 PB ("internal error").
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(R"({"heightmap": {"cell_mm": 1e-6}})", "p.json")),
                    Catch::Contains("p.json: heightmap.cell_mm") && Catch::Contains("0.01"));
  CHECK_THROWS_AS(load_scanner_profile("/nonexistent.json"), layerscan::ConfigError);
}

// Issue 15, case 12: laser_colour was not read at all, so "purple" (or "rde") passed silently.
TEST_CASE("profile: laser_colour must be one of the allowed values, which the error lists", "[profile][badarg]") {
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(R"({"scanner": {"laser_colour": "purple"}})", "p.json")),
                    Catch::Contains("p.json: scanner.laser_colour: \"purple\" is not one of: red, green, blue"));
  CHECK(scanner_profile_from_config(parse_config(R"({"scanner": {"laser_colour": "green"}})", "p.json")).laser_colour ==
        "green");
  // The red channels only see a red laser.
  CHECK_THROWS_WITH(scanner_profile_from_config(parse_config(
                        R"({"scanner": {"laser_colour": "green"}, "extraction": {"channel": "red"}})", "p.json")),
                    Catch::Contains("p.json: extraction.channel") && Catch::Contains("green"));
}

// Issue 15, case 12: a misspelt key ("baseline" for "baseline_mm") silently kept the default.
TEST_CASE("profile: unknown keys in its sections are warned about by name", "[profile]") {
  const auto profile = scanner_profile_from_config(parse_config(
      R"({"scanner": {"baseline": 40, "step_mm": 1}, "heightmap": {"cell": 0.5}, "machine": {"anything": 1}})",
      "p.json"));
  REQUIRE(profile.warnings.size() == 2);
  CHECK_THAT(profile.warnings[0], Catch::StartsWith("p.json: scanner.baseline: unknown key, ignored"));
  CHECK_THAT(profile.warnings[1],
             Catch::StartsWith("p.json: heightmap.cell: unknown key, ignored") && Catch::Contains("cell_mm"));
  for (const char* shipped : {"configs/seed-report.json", "configs/ender3-virtual.json"}) {
    INFO(shipped);
    CHECK(load_scanner_profile(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / shipped).warnings.empty());
  }
}

TEST_CASE("profile: the camera's mount (rotation, mirror) is read from camera.mount", "[profile]") {
  const auto profile = scanner_profile_from_config(
      layerscan::parse_config(R"({"camera": {"mount": {"rotation_deg": 90, "mirrored": true}}})", "m.json"));
  CHECK(profile.mount.rotation_deg == 90);
  CHECK(profile.mount.mirrored);
  CHECK(profile.warnings.empty());
  CHECK(scanner_profile_from_config(layerscan::parse_config("{}", "d.json")).mount.rotation_deg == 0);
  CHECK_THROWS_WITH(scanner_profile_from_config(
                        layerscan::parse_config(R"({"camera": {"mount": {"rotation_deg": 45}}})", "bad.json")),
                    Catch::Contains("bad.json: camera.mount.rotation_deg: must be 0, 90, 180 or 270"));
}
