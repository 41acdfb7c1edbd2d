#include "layerscan/gcode/machine_state.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <numbers>
#include <string>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"

using namespace layerscan::gcode;

namespace {

// Runs lines through a machine; returns it for inspection.
struct Run {
  explicit Run(MachineProfile profile = {}) : machine(std::move(profile)) {}
  const Move& operator()(const std::string& text) {
    storage.push_back(text);
    parse_line(storage.back(), line);
    return machine.execute(line, ++number);
  }
  const MachineState& state() const { return machine.state(); }
  Machine machine;
  Line line;
  std::vector<std::string> storage;
  std::size_t number = 0;
};

}  // namespace

TEST_CASE("machine: G90/G91 absolute and relative XYZ", "[gcode][machine]") {
  Run run;
  run("G28");
  run("G1 X10 Y20 Z1");
  CHECK(run.state().position[kX] == 10.0);
  run("G91");
  run("G1 X5 Y-5 Z0.2");
  CHECK(run.state().position[kX] == 15.0);
  CHECK(run.state().position[kY] == 15.0);
  CHECK(run.state().position[kZ] == Approx(1.2));
  run("G90");
  run("G1 X1");
  CHECK(run.state().position[kX] == 1.0);
}

TEST_CASE("machine: Marlin rule, G90/G91 set E unless M82/M83 came later", "[gcode][machine]") {
  Run run;
  run("G28");
  CHECK_FALSE(run.state().e_relative(ExtruderModeRule::kMarlin));
  run("G91");  // E relative too
  run("G1 E1");
  run("G1 E1");
  CHECK(run.state().position[kE] == 2.0);
  run("M82");  // later M82 wins
  run("G1 E5");
  CHECK(run.state().position[kE] == 5.0);
  run("M83");
  run("G90");  // G90 cancels the M83
  run("G1 E7");
  CHECK(run.state().position[kE] == 7.0);

  MachineProfile independent;
  independent.e_mode_rule = ExtruderModeRule::kIndependent;
  Run other(independent);
  other("G28");
  other("M83");
  other("G90");  // does not touch E on this firmware
  other("G1 E1");
  other("G1 E1");
  CHECK(other.state().position[kE] == 2.0);
  other("G91");
  other("M82");
  other("G1 E3");
  CHECK(other.state().position[kE] == 3.0);

  MachineProfile klipper;
  klipper.e_mode_rule = ExtruderModeRule::kKlipper;
  Run k(klipper);
  k("G28");
  k("M82");
  k("G91");  // G91 makes E relative even after M82
  k("G1 E1");
  k("G1 E1");
  CHECK(k.state().position[kE] == 2.0);
}

TEST_CASE("machine: relative E with G92 resets, retraction tracking", "[gcode][machine]") {
  Run run;
  run("G28");
  run("M83");
  run("G92 E0");
  const Move& move = run("G1 X10 E0.5");
  CHECK(move.e_filament_mm == 0.5);
  run("G1 E-2");
  CHECK(run.state().retracted_mm == 2.0);
  run("G92 E0");  // resets the logical E, not the filament
  CHECK(run.state().position[kE] == 0.0);
  CHECK(run.state().retracted_mm == 2.0);
  run("G1 E1.5");
  CHECK(run.state().retracted_mm == Approx(0.5));
  run("G1 E1");
  CHECK(run.state().retracted_mm == 0.0);
  run("M82");
  run("G92 E100");
  const Move& absolute = run("G1 X20 E101.25");
  CHECK(absolute.e_filament_mm == Approx(1.25));
}

TEST_CASE("machine: G92 offsets, G20/G21, homing and unknown positions", "[gcode][machine]") {
  Run run;
  CHECK_FALSE(run.state().position_known[kX]);
  run("G1 X10");  // moved, but where the head really is is unknown before homing
  CHECK_FALSE(run.state().homed[0]);
  run("G28 X");
  CHECK(run.state().homed[0]);
  CHECK_FALSE(run.state().homed[1]);
  run("G28");
  CHECK(run.state().all_homed());
  run("G1 X50 Y50");
  run("G92 X0 Y0");
  CHECK(run.state().position[kX] == 0.0);
  CHECK(run.state().machine(kX) == 50.0);
  run("G1 X10");
  CHECK(run.state().machine(kX) == 60.0);
  run("G20");
  run("G1 X1 F10");
  CHECK(run.state().position[kX] == Approx(25.4));
  CHECK(run.state().feedrate_mm_min == Approx(254.0));
  run("G21");
  run("G28 X Y");  // clears the offsets of the homed axes
  CHECK(run.state().offset[kX] == 0.0);
  run("G1 Y{bad}");
  CHECK_FALSE(run.state().position_known[kY]);
  CHECK(run.machine.warnings().back().line == run.number);
  run("M84");
  CHECK_FALSE(run.state().homed[2]);
}

TEST_CASE("machine: feedrate is modal and shared by G0 and G1", "[gcode][machine]") {
  Run run;
  run("G28");
  run("G0 X10 F6000");
  const Move& move = run("G1 X20");
  CHECK(move.feedrate_mm_min == 6000.0);
  run("G1 F1200");
  CHECK(run.state().feedrate_mm_min == 1200.0);
}

TEST_CASE("machine: G2/G3 arcs with I/J and R are expanded on the circle", "[gcode][machine]") {
  Run run;
  run("G28");
  run("G1 X10 Y0");
  // Counter-clockwise quarter circle around (0,0) from (10,0) to (0,10).
  const Move& arc = run("G3 X0 Y10 I-10 J0 E1");
  REQUIRE(arc.kind == Move::Kind::kArc);
  CHECK(arc.sweep_rad == Approx(std::numbers::pi / 2));
  CHECK(arc.xyz_length_mm() == Approx(10 * std::numbers::pi / 2));
  int points = 0;
  double e = 0;
  for_each_move_point(arc, 1.0, [&](const std::array<double, 4>& p) {
    ++points;
    CHECK(std::hypot(p[kX], p[kY]) == Approx(10.0).margin(1e-9));
    CHECK(p[kE] >= e);
    e = p[kE];
  });
  CHECK(points == 16);  // 15.7 mm in chords of at most 1 mm
  CHECK(run.state().position[kX] == 0.0);
  CHECK(run.state().position[kY] == 10.0);
  // Clockwise with R: from (0,10) to (10,0) around (0,0) is a quarter turn clockwise.
  const Move& r_arc = run("G2 X10 Y0 R10");
  REQUIRE(r_arc.kind == Move::Kind::kArc);
  CHECK(r_arc.sweep_rad == Approx(-std::numbers::pi / 2));
  CHECK(r_arc.centre[0] == Approx(0.0).margin(1e-9));
  CHECK(r_arc.centre[1] == Approx(0.0).margin(1e-9));
  // Full circle: end point omitted.
  const Move& full = run("G2 I-5 J0");
  CHECK(full.sweep_rad == Approx(-2 * std::numbers::pi));
  CHECK(run("G2 X1 Y1 R1 I1").kind == Move::Kind::kNone);  // both forms: rejected with a warning
}

TEST_CASE("machine: firmware retraction G10/G11 with M207/M208", "[gcode][machine]") {
  Run run;
  run("G28");
  run("M207 S4.5 F3000 Z0.2");
  run("M208 S0.3 F1800");
  const Move& retract = run("G10");
  CHECK(retract.kind == Move::Kind::kFirmwareRetract);
  CHECK(retract.e_filament_mm == -4.5);
  CHECK(run.state().firmware_retracted);
  CHECK(run("G10").kind == Move::Kind::kNone);  // already retracted: ignored like the firmware does
  const Move& unretract = run("G11");
  CHECK(unretract.e_filament_mm == Approx(4.8));
  CHECK(unretract.feedrate_mm_min == 1800.0);
  CHECK_FALSE(run.state().firmware_retracted);
  CHECK(run.state().position[kE] == 0.0);  // the logical E does not move
  CHECK(run.machine.used_firmware_retraction());
}

TEST_CASE("machine: tools, fans, temperatures, M220/M221, volumetric E", "[gcode][machine]") {
  Run run;
  run("M104 S205");
  run("M109 T1 S210");
  run("M140 S60");
  run("M106 S127.5");
  run("M106 P1 S255");
  run("M107 P1");
  run("T1");
  run("M220 S150");
  run("M221 S95");
  CHECK(run.state().hotend_target_c[0] == 205.0);
  CHECK(run.state().hotend_target_c[1] == 210.0);
  CHECK(run.state().bed_target_c == 60.0);
  CHECK(run.state().fan_speed[0] == 127.5);
  CHECK(run.state().fan_speed[1] == 0.0);
  CHECK(run.state().tool == 1);
  CHECK(run.state().feedrate_percent == 150.0);
  CHECK(run.state().flow_percent == 95.0);
  run("G28");
  run("M83");
  run("M200 D1.75");
  const Move& move = run("G1 X10 E2.405");  // mm^3
  CHECK(move.e_filament_mm == Approx(2.405 / (std::numbers::pi * 0.875 * 0.875)));
}

TEST_CASE("machine: malformed lines are warned with their line number and not executed", "[gcode][machine]") {
  Run run;
  run("G28");
  run("G1 X10 Y10");
  run("G1 X1.2.3");
  REQUIRE(run.machine.warnings().size() == 1);
  CHECK(run.machine.warnings()[0].line == 3);
  CHECK(run.machine.warnings()[0].message.find("two dots") != std::string::npos);
  CHECK_FALSE(run.state().position_known[kX]);
  CHECK(run.state().position_known[kY]);
  run(std::string("\x01\x02\x03junk", 7));
  run("G1 XNaN");
  run("; caf\xe9");
  CHECK(run.machine.warnings().size() == 4);
  CHECK(run.machine.warnings()[3].line == 6);
  run("G1 X300");
  CHECK(run.machine.out_of_bounds_count() == 1);
}

TEST_CASE("machine: profile reads the machine section with field-naming errors", "[gcode][machine]") {
  const auto root = layerscan::parse_config(
      R"({"machine": {"bed_size_mm": [220, 220], "max_z_mm": 250, "firmware": {"g90_sets_e_mode": false},
          "max_feedrate_mm_s": {"x": 500, "y": 500, "z": 5, "e": 25}, "retraction": {"length_mm": 5}}})",
      "test.json");
  const MachineProfile profile = MachineProfile::from_config(root["machine"]);
  CHECK(profile.bed_max_mm[0] == 220.0);
  CHECK(profile.e_mode_rule == ExtruderModeRule::kIndependent);
  CHECK(profile.limits.max_feedrate_mm_s[kZ] == 5.0);
  const auto bad = layerscan::parse_config(R"({"machine": {"max_z_mm": -3}})", "bad.json");
  CHECK_THROWS_WITH(MachineProfile::from_config(bad["machine"]), Catch::Contains("bad.json: machine.max_z_mm"));
  // Issue 15, case 11: every grid over the bed is sized from it, so an absurd bed is refused by name.
  const auto huge = layerscan::parse_config(R"({"machine": {"bed_size_mm": [1e9, 220]}})", "huge.json");
  CHECK_THROWS_WITH(MachineProfile::from_config(huge["machine"]),
                    Catch::Contains("huge.json: machine.bed_size_mm: expected [x, y], each in (0, 10000]"));
}

// Issue 15, case 5: arcs are checked against the machine like straight moves, over their whole sweep.
TEST_CASE("machine: an arc bulging outside the machine is out of bounds though its end points are inside",
          "[gcode][machine][arc]") {
  Run run;
  run("G28");
  run("G1 X5 Y100 Z0.2");
  // Clockwise half circle around (5, 110) from (5, 100) to (5, 120): it passes X = -5, left of the bed.
  const Move& arc = run("G2 X5 Y120 I0 J10 E1");
  CHECK(arc.kind != Move::Kind::kNone);
  CHECK(run.machine.out_of_bounds_count() == 1);
  CHECK(run.machine.first_out_of_bounds_line() == 3);
  REQUIRE_FALSE(run.machine.warnings().empty());
  CHECK(run.machine.warnings().back().kind == Warning::Kind::kOutOfBounds);
  CHECK_THAT(run.machine.warnings().back().message, Catch::Contains("X=-5") && Catch::Contains("outside the machine"));
  // The same half circle the other way round stays on the bed (X up to 15).
  run("G1 X5 Y100");
  run("G3 X5 Y120 I0 J10 E2");
  CHECK(run.machine.out_of_bounds_count() == 1);
}

TEST_CASE("machine: a full circle is checked over its whole extent", "[gcode][machine][arc]") {
  Run run;
  run("G28");
  run("G1 X100 Y100 Z0.2");
  run("G2 I100000 J0 E1");  // end point omitted: a full circle of radius 100 m around (100100, 100)
  CHECK(run.machine.out_of_bounds_count() == 1);
  run("G1 X100 Y100");
  run("G2 X100 Y100 I10 J0 E2");  // a full circle of radius 10: inside
  CHECK(run.machine.out_of_bounds_count() == 1);
}

TEST_CASE("machine: an arc radius beyond the machine's limit is refused even when its sweep is tiny",
          "[gcode][machine][arc]") {
  Run run;
  run("G28");
  run("G1 X50 Y50 Z0.2");
  // 10 mm of a circle of radius 1 km: its bulge is 12.5 um, but no slicer or firmware means such an arc.
  const Move& arc = run("G2 X60 Y50 R1000000 E1");
  CHECK(arc.kind != Move::Kind::kArc);  // not expanded
  CHECK(run.machine.out_of_bounds_count() == 1);
  REQUIRE_FALSE(run.machine.warnings().empty());
  CHECK_THAT(run.machine.warnings().back().message, Catch::Contains("radius") && Catch::Contains("1000000"));
  // ArcWelder's largest radius (9999 mm) is accepted.
  run("G2 X70 Y50 R9999 E2");
  CHECK(run.machine.out_of_bounds_count() == 1);
}

TEST_CASE("machine: an arc needing more chords than the cap is refused, not silently coarsened",
          "[gcode][machine][arc]") {
  MachineProfile profile;
  profile.bed_max_mm = {2000, 2000};
  profile.travel_max_mm = {2000, 2000, 250};
  profile.arc_segment_mm = 0.01;  // the smallest the profile allows
  Run run(profile);
  run("G28");
  run("G1 X100 Y1000 Z0.2");
  // A full circle of radius 900 mm: 5655 mm of arc, 565487 chords of 0.01 mm.
  const Move& arc = run("G2 I900 J0 E1");
  CHECK(arc.kind != Move::Kind::kArc);
  CHECK(run.machine.out_of_bounds_count() == 1);
  REQUIRE_FALSE(run.machine.warnings().empty());
  CHECK_THAT(run.machine.warnings().back().message, Catch::Contains("chords"));
}

TEST_CASE("machine: a malformed G line forgets the axes it names, after a line number and before a comment",
          "[gcode][machine]") {
  Run run;
  run("G28");
  run("G92 E0");
  run("G1 X10 Y10 Z1 E1");
  run("N7 g1 y1.2.3 ; X Z E in the comment");
  CHECK(run.state().position_known[kX]);
  CHECK_FALSE(run.state().position_known[kY]);
  CHECK(run.state().position_known[kZ]);
  CHECK(run.state().position_known[kE]);
  CHECK(run.machine.warnings().back().message.find("; the axes it names are now unknown") != std::string::npos);
  run("M104 X1.2.3 Z");  // not a G command: nothing is forgotten
  CHECK(run.state().position_known[kX]);
  CHECK(run.state().position_known[kZ]);
  CHECK(run.machine.warnings().back().message.find("now unknown") == std::string::npos);
  run("G1 Z1.2.3 e1");
  CHECK(run.state().position_known[kX]);
  CHECK_FALSE(run.state().position_known[kZ]);
  CHECK_FALSE(run.state().position_known[kE]);
}
