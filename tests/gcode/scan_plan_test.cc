#include "layerscan/gcode/scan_plan.h"

#include <catch2/catch.hpp>
#include <string>

#include "homed_state.h"
#include "layerscan/common/config.h"
#include "layerscan/gcode/injector.h"

using namespace layerscan::gcode;
using layerscan::ScanLayer;
using layerscan::gcode::testing::homed_at;

namespace {

ScanRequest request_for(BedBox region, double top_z) {
  ScanRequest request;
  request.layer = ScanLayer::layer(4);
  request.layer_z_mm = top_z;
  request.region = region;
  request.top_z_mm = top_z;
  return request;
}

BedBox box(double min_x, double min_y, double max_x, double max_y) {
  BedBox result;
  result.add(min_x, min_y);
  result.add(max_x, max_y);
  return result;
}

// Injects into a tiny print whose start code puts the machine into the given modes, and verifies neutrality.
NeutralityReport inject_with_modes(const std::string& modes, const MachineProfile& profile = {}) {
  std::string text = "G28\n" + modes + "\n";
  // E values that extrude in absolute and in relative E mode alike.
  text += ";LAYER_CHANGE\n;Z:0.2\nG1 X100 Y100 F3000\nG1 Z0.2\nG92 E0\nG1 X110 Y100 E1\nG1 X110 Y110 E2\n";
  text += ";LAYER_CHANGE\n;Z:0.4\nG1 Z0.4\nG92 E0\nG1 X100 Y110 E1\nG1 X100 Y100 E2\n";
  const InjectionOptions options;
  const InjectionResult result = inject_scans(text, profile, options);
  return verify_injection(text, result.output, profile, options.plan);
}

}  // namespace

TEST_CASE("scan plan: lifts to top + clearance, never lower, and stays inside the bed", "[gcode][scan]") {
  const MachineProfile profile;
  const ScanPlanOptions options;
  const ScanBlock block =
      plan_scan_block(homed_at(50, 50, 1.2), request_for(box(100, 90, 120, 130), 1.0), profile, options, false);
  REQUIRE(block.valid);
  CHECK(block.scan_z_mm == Approx(6.0));
  // Laser 95..125 on the 1 mm grid; nozzle 40 mm behind it; cross axis centred on the part.
  REQUIRE(block.steps.size() == 31);
  CHECK(block.steps.front().laser_mm[0] == 95.0);
  CHECK(block.steps.front().nozzle_mm[0] == 55.0);
  CHECK(block.steps.back().laser_mm[0] == 125.0);
  CHECK(block.steps.front().nozzle_mm[1] == 110.0);
  CHECK_FALSE(block.clipped);
  // Head already higher than top + clearance (e.g. a travel lift): the block does not go down first.
  const ScanBlock high =
      plan_scan_block(homed_at(50, 50, 20), request_for(box(100, 90, 120, 130), 1.0), profile, options, false);
  REQUIRE(high.valid);
  CHECK(high.scan_z_mm == 20.0);
  // A part near the left edge: laser positions the nozzle cannot reach are dropped, never clamped into a lie.
  const ScanBlock edge =
      plan_scan_block(homed_at(50, 50, 1), request_for(box(5, 90, 60, 130), 0.6), profile, options, false);
  REQUIRE(edge.valid);
  CHECK(edge.clipped);
  CHECK(edge.steps.front().nozzle_mm[0] == 0.0);
  CHECK(edge.steps.front().laser_mm[0] == 40.0);
  for (const ScanStep& step : edge.steps) {
    CHECK(step.nozzle_mm[0] >= 0.0);
    CHECK(step.nozzle_mm[0] <= 220.0);
  }
}

TEST_CASE("scan plan: a region wider than one pass is scanned in passes side by side", "[gcode][scan]") {
  const MachineProfile profile;
  ScanPlanOptions options;
  options.pass_width_mm = 40.0;
  // 90 mm across the scan axis (Y): three passes centred at 45, 75 and 105, each 31 steps along X.
  const ScanBlock block =
      plan_scan_block(homed_at(50, 50, 1.2), request_for(box(100, 30, 120, 120), 1.0), profile, options, false);
  REQUIRE(block.valid);
  REQUIRE(block.steps.size() == 3 * 31);
  for (int pass = 0; pass < 3; ++pass) {
    const ScanStep& first = block.steps[static_cast<std::size_t>(pass * 31)];
    const ScanStep& last = block.steps[static_cast<std::size_t>(pass * 31 + 30)];
    CHECK(first.laser_mm[1] == Approx(45.0 + 30.0 * pass));
    CHECK(last.laser_mm[1] == Approx(45.0 + 30.0 * pass));
    // Alternating directions: no return travel between passes.
    CHECK(first.laser_mm[0] == (pass % 2 == 0 ? 95.0 : 125.0));
    CHECK(last.laser_mm[0] == (pass % 2 == 0 ? 125.0 : 95.0));
  }
  for (std::size_t i = 0; i < block.steps.size(); ++i) CHECK(block.steps[i].index == static_cast<int>(i));
  // A pass's first step is a travel move, the others step at the step feedrate.
  int travel_moves = 0;
  for (const std::string& line : block.lines)
    travel_moves += line.rfind("G1 X", 0) == 0 && line.find(" F9000") != std::string::npos;
  CHECK(travel_moves == 3 + 1);  // three pass starts and the return

  // One pass when the region fits, or when passes are off.
  CHECK(plan_scan_block(homed_at(50, 50, 1.2), request_for(box(100, 90, 120, 130), 1.0), profile, options, false)
            .steps.size() == 31);
  options.pass_width_mm = 0.0;
  CHECK(plan_scan_block(homed_at(50, 50, 1.2), request_for(box(100, 30, 120, 120), 1.0), profile, options, false)
            .steps.size() == 31);
}

TEST_CASE("scan plan: a fixed camera height above the bed, while the nozzle clears the print", "[gcode][scan]") {
  const MachineProfile profile;
  ScanPlanOptions options;
  options.fixed_camera_height_mm = 80.0;  // the study's camera distance; the camera rides 75 mm above the nozzle
  const ScanBlock low =
      plan_scan_block(homed_at(50, 50, 1.2), request_for(box(100, 90, 120, 130), 1.0), profile, options, false);
  REQUIRE(low.valid);
  CHECK(low.scan_z_mm == Approx(5.0));
  REQUIRE(!low.lines.empty());
  bool marker_has_height = false;
  for (const auto& line : low.lines) marker_has_height |= line.find("camera_height=80 ") != std::string::npos;
  CHECK(marker_has_height);
  // A print taller than 80 - 75 - min clearance: back to top + clearance rather than touching the part.
  const ScanBlock tall =
      plan_scan_block(homed_at(50, 50, 4.6), request_for(box(100, 90, 120, 130), 4.6), profile, options, false);
  REQUIRE(tall.valid);
  CHECK(tall.scan_z_mm == Approx(9.6));
}

TEST_CASE("scan plan: max Z, unknown position and unhomed axes refuse the block", "[gcode][scan]") {
  const MachineProfile profile;
  const ScanPlanOptions options;
  const ScanBlock near_top =
      plan_scan_block(homed_at(50, 50, 247), request_for(box(100, 100, 120, 120), 247.0), profile, options, false);
  REQUIRE(near_top.valid);
  CHECK(near_top.scan_z_mm == 250.0);  // clearance cut down to what max Z allows (still >= min clearance)
  const ScanBlock no_room =
      plan_scan_block(homed_at(50, 50, 249.5), request_for(box(100, 100, 120, 120), 249.5), profile, options, false);
  CHECK_FALSE(no_room.valid);
  MachineState unhomed = homed_at(50, 50, 1);
  unhomed.homed[2] = false;
  CHECK(plan_scan_block(unhomed, request_for(box(100, 100, 120, 120), 1), profile, options, false).problem ==
        "axes not homed");
  MachineState lost = homed_at(50, 50, 1);
  lost.position_known[kY] = false;
  CHECK(plan_scan_block(lost, request_for(box(100, 100, 120, 120), 1), profile, options, false).problem ==
        "head position unknown");
}

TEST_CASE("scan plan: retracts only what is not retracted, firmware retraction when the file uses it",
          "[gcode][scan]") {
  const MachineProfile profile;  // 5 mm retraction
  const ScanPlanOptions options;
  MachineState state = homed_at(50, 50, 1);
  state.retracted_mm = 3.5;
  const ScanBlock partial = plan_scan_block(state, request_for(box(100, 100, 120, 120), 1), profile, options, false);
  auto has = [](const ScanBlock& block, const std::string& text) {
    for (const std::string& line : block.lines) {
      if (line == text) return true;
    }
    return false;
  };
  CHECK(has(partial, "G1 E-1.5 F2700"));
  CHECK(has(partial, "G1 E1.5 F2700"));
  state.retracted_mm = 6.5;  // Cura's start retracts 6.5 mm before layer 0
  const ScanBlock none = plan_scan_block(state, request_for(box(100, 100, 120, 120), 1), profile, options, false);
  for (const std::string& line : none.lines) CHECK(line.find(" E") == std::string::npos);
  state.retracted_mm = 0;
  const ScanBlock firmware = plan_scan_block(state, request_for(box(100, 100, 120, 120), 1), profile, options, true);
  CHECK(has(firmware, "G10"));
  CHECK(has(firmware, "G11"));
  state.firmware_retracted = true;
  const ScanBlock already = plan_scan_block(state, request_for(box(100, 100, 120, 120), 1), profile, options, true);
  CHECK_FALSE(has(already, "G10"));
  CHECK_FALSE(has(already, "G11"));
}

TEST_CASE("scan plan: blocks are neutral in every mode combination", "[gcode][scan]") {
  const char* modes[] = {"G90\nM82",
                         "G90\nM83",
                         "G91\nG1 Z0\nG90\nM83",
                         "M83\nG91\nG1 X0\nG90",
                         "G92 X-10 Y-10\nG1 X90 Y90",
                         "G20\nG1 F100\nG21",
                         "G1 F1234.5678\nM83\nG1 E-0.7",
                         "G90\nM82\nG92 E1000.123456789"};
  for (const char* mode : modes) {
    INFO(mode);
    const NeutralityReport report = inject_with_modes(mode);
    for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
    CHECK(report.neutral);
    CHECK(report.block_count == 3);
  }
  MachineProfile independent;
  independent.e_mode_rule = ExtruderModeRule::kIndependent;
  CHECK(inject_with_modes("G91\nM83\nG90", independent).neutral);
  MachineProfile klipper;
  klipper.e_mode_rule = ExtruderModeRule::kKlipper;
  CHECK(inject_with_modes("M83", klipper).neutral);
}

TEST_CASE("scan plan: a print in inches resumes in inches", "[gcode][scan]") {
  std::string text = "G28\nG20\nM83\nG1 X4 Y4 Z0.008 F100\n";
  text += ";LAYER_CHANGE\n;Z:0.2\nG1 X4.4 E0.04\nG1 Y4.4 E0.04\n;LAYER_CHANGE\n;Z:0.4\nG1 Z0.016\nG1 X4 E0.04\n";
  const MachineProfile profile;
  const InjectionOptions options;
  const InjectionResult result = inject_scans(text, profile, options);
  const NeutralityReport report = verify_injection(text, result.output, profile, options.plan);
  for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
  CHECK(report.neutral);
  CHECK(report.block_count == 3);
  CHECK(result.output.find("G21\nG90\nM83\n") != std::string::npos);
  CHECK(result.output.find("G20\nG1 F100\n@layerscan end") != std::string::npos);
}

TEST_CASE("scan plan: a relative (G91) print resumes in G91 with the same position", "[gcode][scan]") {
  // The whole print in G91: the block switches to G90 and back.
  std::string text = "G28\nG1 X100 Y100 Z0.2 F3000\nG91\nM83\n";
  text += ";LAYER_CHANGE\n;Z:0.2\nG1 X10 E1\nG1 Y10 E1\n;LAYER_CHANGE\n;Z:0.4\nG1 Z0.2\nG1 X-10 E1\nG1 Y-10 E1\n";
  const MachineProfile profile;
  const InjectionOptions options;
  const InjectionResult result = inject_scans(text, profile, options);
  const NeutralityReport report = verify_injection(text, result.output, profile, options.plan);
  for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
  CHECK(report.neutral);
  CHECK(result.output.find("G91\nM83\nG1 F3000\n@layerscan end layer=0") != std::string::npos);
}

TEST_CASE("scan plan: schedules", "[gcode][scan]") {
  ScanSchedule every_third;
  every_third.every_n_layers = 3;
  every_third.include_last = false;
  CHECK(every_third.selects(0, 10, 0.2, 0));
  CHECK_FALSE(every_third.selects(1, 10, 0.4, 0.2));
  CHECK(every_third.selects(3, 10, 0.8, 0.2));
  ScanSchedule every_mm;
  every_mm.every_n_layers = 0;
  every_mm.every_mm = 1.0;
  every_mm.include_last = false;
  CHECK_FALSE(every_mm.selects(3, 50, 0.8, 0.0));
  CHECK(every_mm.selects(4, 50, 1.0, 0.0));
  CHECK_FALSE(every_mm.selects(5, 50, 1.2, 1.0));
  CHECK(every_mm.selects(9, 50, 2.0, 1.0));
  ScanSchedule listed;
  listed.every_n_layers = 0;
  listed.first_layers = 2;
  listed.layers = {7};
  CHECK(listed.selects(1, 10, 0, 0));
  CHECK_FALSE(listed.selects(2, 10, 0, 0));
  CHECK(listed.selects(7, 10, 0, 0));
  CHECK(listed.selects(9, 10, 0, 0));  // include_last
}

TEST_CASE("scan plan: successive layer scans step halfway between each other's steps", "[gcode][scan]") {
  const MachineProfile profile;
  ScanPlanOptions options;
  options.stagger_steps = true;  // off by default
  const auto lasers = [&](int layer_index, int scan_number) {
    ScanRequest request = request_for(box(100, 90, 120, 130), 1.0);
    request.layer = layer_index < 0 ? ScanLayer::reference() : ScanLayer::layer(layer_index);
    request.scan_number = scan_number;
    const ScanBlock block = plan_scan_block(homed_at(50, 50, 1.2), request, profile, options, false);
    REQUIRE(block.valid);
    std::vector<double> positions;
    for (const ScanStep& step : block.steps) positions.push_back(step.laser_mm[0]);
    return positions;
  };
  const std::vector<double> even = lasers(4, 0);
  const std::vector<double> odd = lasers(5, 1);
  REQUIRE(even.size() == 31);  // 95..125
  REQUIRE(odd.size() == 32);   // 94.5..125.5: still covers the region and its margins
  CHECK(odd.front() == 94.5);
  CHECK(odd.back() == 125.5);
  for (std::size_t i = 0; i < even.size(); ++i) CHECK(odd[i + 1] - even[i] == 0.5);
  CHECK(lasers(6, 2) == even);
  CHECK(lasers(-1, 1) == even);  // the reference bed scan is never staggered
  options.stagger_steps = false;
  CHECK(lasers(5, 1) == even);
  CHECK_FALSE(ScanPlanOptions{}.stagger_steps);
  const auto root = layerscan::parse_config(R"({"scan_plan": {"stagger_steps": true}})", "p.json");
  CHECK(ScanPlanOptions::from_config(root["scan_plan"]).stagger_steps);
}

TEST_CASE("scan plan: options from the profile, with field-naming errors", "[gcode][scan]") {
  const auto root = layerscan::parse_config(
      R"({"scan_plan": {"clearance_mm": 3, "step_mm": 0.5, "scan_axis": "y", "laser_offset_mm": [0, 35],
          "schedule": {"every_n_layers": 0, "every_mm": 2, "layers": [0, 4]}}})",
      "profile.json");
  const ScanPlanOptions options = ScanPlanOptions::from_config(root["scan_plan"]);
  CHECK(options.scan_axis == layerscan::BedAxis::kY);
  CHECK(options.step_mm == 0.5);
  CHECK(options.laser_offset_mm[1] == 35.0);
  CHECK(options.schedule.every_mm == 2.0);
  CHECK(options.schedule.layers.size() == 2);
  const auto bad = layerscan::parse_config(R"({"scan_plan": {"scan_axis": "z"}})", "bad.json");
  CHECK_THROWS_WITH(ScanPlanOptions::from_config(bad["scan_plan"]), Catch::Contains("bad.json: scan_plan.scan_axis"));
}
