// The readers shared by the job commands: defect thresholds from a profile or a --defects-config file, camera
// options, the profile check and the scan method a camera allows.
#include "layerscan/daemon/job_setup.h"

#include <catch2/catch.hpp>

#include <cstring>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"

using namespace layerscan;
using namespace layerscan::daemon;

namespace {

inspect::DefectOptions read(const std::string& text) {
  return defect_options_from_config(parse_config(text, "profile.json")["defects"]);
}

}  // namespace

TEST_CASE("defect thresholds: every field is read, the rest keep their defaults", "[job_setup]") {
  const inspect::DefectOptions defaults;
  const inspect::DefectOptions none = read(R"({"scanner": {}})");
  CHECK(none.min_depth_mm == defaults.min_depth_mm);
  CHECK(none.under_extrusion_mm == defaults.under_extrusion_mm);

  const inspect::DefectOptions options = read(R"({"defects": {
      "min_depth_mm": 0.5, "min_excess_mm": 0.6, "min_area_mm2": 3, "outside_margin_mm": 2, "max_shift_mm": 4,
      "min_shift_mm": 0.4, "max_slope_step_mm": 0.7, "step_clearance_mm": 0.3, "drift_threshold_mm": 0.3,
      "detached_fraction": 0.5, "bed_level_mm": 0.2, "under_extrusion_mm": 0.08, "under_extrusion_window_mm": 3,
      "min_under_extrusion_area_mm2": 12, "min_thin_depth_mm": 0.7, "min_thin_area_mm2": 5, "thin_window_mm": 0.6,
      "thin_join_mm": 2.5, "min_thin_laid_mm2": 1.5}})");
  CHECK(options.min_depth_mm == 0.5);
  CHECK(options.min_excess_mm == 0.6);
  CHECK(options.min_area_mm2 == 3);
  CHECK(options.outside_margin_mm == 2);
  CHECK(options.max_shift_mm == 4);
  CHECK(options.min_shift_mm == 0.4);
  CHECK(options.max_slope_step_mm == 0.7);
  CHECK(options.step_clearance_mm == 0.3);
  CHECK(options.drift_threshold_mm == 0.3);
  CHECK(options.detached_fraction == 0.5);
  CHECK(options.bed_level_mm == 0.2);
  CHECK(options.under_extrusion_mm == 0.08);
  CHECK(options.under_extrusion_window_mm == 3);
  CHECK(options.min_under_extrusion_area_mm2 == 12);
  CHECK(options.min_thin_depth_mm == 0.7);
  CHECK(options.min_thin_area_mm2 == 5);
  CHECK(options.thin_window_mm == 0.6);
  CHECK(options.thin_join_mm == 2.5);
  CHECK(options.min_thin_laid_mm2 == 1.5);
}

TEST_CASE("defect thresholds: bad fields are named", "[job_setup][badarg]") {
  CHECK_THROWS_WITH(read(R"({"defects": {"min_aera_mm2": 3}})"),
                    Catch::Contains("profile.json: defects.min_aera_mm2: unknown field"));
  CHECK_THROWS_WITH(read(R"({"defects": {"under_extrusion_mm": -1}})"), Catch::Contains("defects.under_extrusion_mm"));
  CHECK_THROWS_WITH(read(R"({"defects": {"min_depth_mm": "deep"}})"), Catch::Contains("defects.min_depth_mm"));
  CHECK_THROWS_AS(read(R"({"defects": {"detached_fraction": 2}})"), ConfigError);
}

TEST_CASE("profile check: the shipped profiles have no unknown keys", "[job_setup]") {
  for (const char* name : {"ender3-virtual.json", "seed-report.json"}) {
    const ConfigNode root = load_config(data_dir() / "configs" / name);
    const std::vector<std::string> warnings = check_profile(root);
    INFO(name);
    for (const std::string& warning : warnings) UNSCOPED_INFO(warning);
    CHECK(warnings.empty());
  }
}

TEST_CASE("profile check: a misspelt key in any section is named, with its file and field", "[job_setup][badarg]") {
  std::string text = read_file(data_dir() / "configs" / "ender3-virtual.json");
  // One typo in each section the product reads, including those the scanner profile does not own.
  const std::pair<const char*, const char*> typos[] = {
      {"\"max_z_mm\"", "\"max_z\""},
      {"\"clearance_mm\"", "\"clearence_mm\""},
      {"\"every_n_layers\"", "\"every_n_layer\""},
      {"\"command_buffer_size\"", "\"command_buffer\""},
      {"\"bead_width_mm\"", "\"bead_width\""},
      {"\"noise_sigma\"", "\"noise\""},
      {"\"baud\"", "\"baudrate\""},
      {"\"baseline_mm\"", "\"baseline\""},
  };
  for (const auto& [from, to] : typos) {
    const std::size_t at = text.find(from);
    REQUIRE(at != std::string::npos);
    text.replace(at, std::strlen(from), to);
  }
  text.insert(text.rfind('}'), ", \"sanner\": {}");
  const std::vector<std::string> warnings = check_profile(parse_config(text, "typo.json"));
  std::string all;
  for (const std::string& warning : warnings) all += warning + "\n";
  INFO(all);
  for (const char* field : {"machine.max_z", "scan_plan.clearence_mm", "scan_plan.schedule.every_n_layer",
                            "virtual_printer.command_buffer", "virtual_printer.deposition.bead_width",
                            "virtual_printer.scanner.noise", "serial.baudrate", "scanner.baseline", "sanner"}) {
    CHECK_THAT(all, Catch::Contains(std::string("typo.json: ") + field + ": unknown key, ignored"));
  }
  CHECK(warnings.size() == 9);  // each once
}

TEST_CASE("profile check: a bad value in a section only the virtual printer reads fails at once",
          "[job_setup][badarg]") {
  const ConfigNode root = parse_config(R"({"virtual_printer": {"deposition": {"bead_width_mm": -1}}})", "bad.json");
  CHECK_THROWS_WITH(check_profile(root), Catch::Contains("bad.json: virtual_printer.deposition.bead_width_mm"));
}

TEST_CASE("scan schedules: every, N, Hmm, a list and the time budget, bad specs named", "[job_setup][budget]") {
  gcode::ScanSchedule schedule;
  apply_scan_schedule("budget", schedule);
  CHECK(schedule.overhead_budget == Approx(0.05));
  apply_scan_schedule("budget:8%", schedule);
  CHECK(schedule.overhead_budget == Approx(0.08));
  apply_scan_schedule("budget:12.5", schedule);
  CHECK(schedule.overhead_budget == Approx(0.125));
  apply_scan_schedule("every", schedule);
  CHECK(schedule.overhead_budget == 0.0);
  CHECK(schedule.every_n_layers == 1);
  apply_scan_schedule("2mm", schedule);
  CHECK(schedule.every_mm == Approx(2.0));
  apply_scan_schedule("0,5,9", schedule);
  CHECK(schedule.layers == std::vector<int>{0, 5, 9});
  gcode::ScanSchedule kept;
  kept.every_n_layers = 3;
  apply_scan_schedule("profile", kept);
  CHECK(kept.every_n_layers == 3);
  for (const char* bad : {"budget:0", "budget:x%", "budget:5%%", "budget:2000"}) {
    INFO(bad);
    CHECK_THROWS_WITH(apply_scan_schedule(bad, schedule, "--scan"),
                      Catch::Contains(std::string("--scan ") + bad) && Catch::Contains("budget[:P%]"));
  }
  // The profile's key, read with the rest of the scan plan.
  const gcode::ScanPlanOptions plan = gcode::ScanPlanOptions::from_config(
      parse_config(R"({"scan_plan": {"schedule": {"overhead_budget": 0.05}}})", "p.json")["scan_plan"]);
  CHECK(plan.schedule.overhead_budget == Approx(0.05));
  CHECK_THROWS_WITH(gcode::ScanPlanOptions::from_config(
                        parse_config(R"({"scan_plan": {"schedule": {"overhead_budget": -1}}})", "p.json")["scan_plan"]),
                    Catch::Contains("p.json: scan_plan.schedule.overhead_budget"));
}

TEST_CASE("camera options: size and stream timing from the profile's camera section, bad values named",
          "[job_setup][camera]") {
  const printer::CameraOptions defaults = camera_options_from_profile(parse_config(R"({})", "empty.json"));
  CHECK(defaults.stream_latency == std::chrono::milliseconds(40));
  CHECK(defaults.exposure_ms == 0.0);
  CHECK(defaults.frame_rate_hz == 0.0);
  const ConfigNode root = parse_config(R"({"camera": {"width_px": 1280, "height_px": 720, "frame_rate_hz": 25,
      "exposure_ms": 8, "stream_latency_ms": 55, "source": "http://cam:8080/?action=stream"}})",
                                       "stream.json");
  const printer::CameraOptions options = camera_options_from_profile(root);
  CHECK(options.width_px == 1280);
  CHECK(options.height_px == 720);
  CHECK(options.frame_rate_hz == 25.0);
  CHECK(options.exposure_ms == 8.0);
  CHECK(options.stream_latency == std::chrono::milliseconds(55));
  for (const auto& [text, field] : std::vector<std::pair<std::string, std::string>>{
           {R"({"camera": {"stream_latency_ms": -5}})", "camera.stream_latency_ms"},
           {R"({"camera": {"exposure_ms": "long"}})", "camera.exposure_ms"},
           {R"({"camera": {"frame_rate_hz": 5000}})", "camera.frame_rate_hz"}}) {
    INFO(text);
    CHECK_THROWS_WITH(camera_options_from_profile(parse_config(text, "bad.json")),
                      Catch::Contains("bad.json: " + field));
  }
  // The stream keys belong to the camera section: check_profile knows them.
  std::string text = read_file(data_dir() / "configs" / "ender3-virtual.json");
  text.insert(text.find("\"width_px\""), "\"stream_latency_ms\": 30, \"exposure_ms\": 5, \"frame_rate_hz\": 30, ");
  CHECK(check_profile(parse_config(text, "stream.json")).empty());
}

TEST_CASE("sweeps: an HTTP snapshot camera falls back to stepped, a stream URL keeps the sweep",
          "[job_setup][camera]") {
  gcode::ScanPlanOptions plan;
  plan.method = gcode::ScanMethod::kSweep;
  const auto snapshots = printer::open_camera("http://127.0.0.1:9/?action=snapshot", printer::CameraOptions{});
  CHECK_THAT(settle_scan_method(plan, *snapshots),
             Catch::Contains("takes snapshots and does not stream: scanning stepped instead of sweeping"));
  CHECK(plan.method == gcode::ScanMethod::kStepped);

  plan.method = gcode::ScanMethod::kSweep;
  const auto stream = printer::open_camera("http://127.0.0.1:9/?action=stream", printer::CameraOptions{});
  CHECK(settle_scan_method(plan, *stream).empty());
  CHECK(plan.method == gcode::ScanMethod::kSweep);
}
