#include "layerscan/gcode/injector.h"

#include <algorithm>
#include <catch2/catch.hpp>
#include <cmath>
#include <sstream>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/gcode/time_estimate.h"
#include "shared_corpus.h"

using namespace layerscan::gcode;

namespace {

std::size_t count_lines_starting(const std::string& text, const std::string& prefix) {
  std::size_t count = 0;
  std::size_t position = 0;
  while ((position = text.find(prefix, position)) != std::string::npos) {
    if (position == 0 || text[position - 1] == '\n') ++count;
    position += prefix.size();
  }
  return count;
}

std::string layer_z(int layer) { return layer == 0 ? "0.2" : layer == 1 ? "0.4" : "0.6"; }

// A small print of our own: homing, prime, three 0.2 mm square layers with retraction and relative E.
std::string small_print(const std::string& e_mode, const std::string& extra_start = "") {
  std::string text = "G28\nG90\n" + e_mode + "\n" + extra_start + "G1 Z0.3 F600\nG92 E0\n";
  for (int layer = 0; layer < 3; ++layer) {
    const std::string z = layer_z(layer);
    text += ";LAYER_CHANGE\n;Z:" + z + "\n;HEIGHT:0.2\nG1 Z" + z + " F600\nG1 X100 Y100 F6000\n";
    const bool relative = e_mode == "M83";
    double e = 0;
    auto extrude = [&](const char* xy) {
      e += 1.0;
      text +=
          std::string("G1 ") + xy + " E" + (relative ? std::string("1") : std::to_string(layer * 4 + e)) + " F1200\n";
    };
    extrude("X120 Y100");
    extrude("X120 Y120");
    extrude("X100 Y120");
    extrude("X100 Y100");
    text += relative ? "G1 E-2 F2400\n" : "G1 E" + std::to_string(layer * 4 + e - 2) + " F2400\n";
    text += relative ? "G1 E2\n" : "G1 E" + std::to_string(layer * 4 + e) + "\n";
  }
  text += "M104 S0\n";
  return text;
}

}  // namespace

TEST_CASE("injector: a small print gets neutral blocks with markers", "[gcode][injector]") {
  for (const std::string e_mode : {"M82", "M83"}) {
    INFO(e_mode);
    const std::string text = small_print(e_mode);
    const MachineProfile profile;
    InjectionOptions options;
    const InjectionResult result = inject_scans(text, profile, options);
    REQUIRE(result.scans.size() == 4);  // reference + 3 layers
    CHECK(result.scans[0].layer.is_reference());
    const NeutralityReport report = verify_injection(text, result.output, profile, options.plan);
    for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
    CHECK(report.neutral);
    CHECK(report.scanned_layer_count == 3);
    CHECK(report.lowest_clearance_mm >= options.plan.min_clearance_mm);
    CHECK(count_lines_starting(result.output, "@layerscan snapshot layer=2 ") == result.scans[3].step_count);
    // Region 100..120 + 5 mm margins on a 1 mm grid: 31 laser positions, nozzle 40 mm behind.
    CHECK(result.scans[1].step_count == 31);
    CHECK(result.output.find("@layerscan snapshot layer=0 step=0 x=55 y=110 z=5.2 laser_x=95 laser_y=110") !=
          std::string::npos);
    CHECK(result.scans[2].step_count == 31);  // not staggered unless asked
    // Staggered: the next layer's scan steps halfway between, 94.5..125.5; the one after it on the grid again.
    options.plan.stagger_steps = true;
    const InjectionResult staggered = inject_scans(text, profile, options);
    REQUIRE(staggered.scans.size() == 4);
    CHECK(staggered.scans[1].step_count == 31);
    CHECK(staggered.scans[2].step_count == 32);
    CHECK(staggered.output.find("@layerscan snapshot layer=1 step=0 x=54.5 y=110 ") != std::string::npos);
    CHECK(staggered.scans[3].step_count == 31);
    CHECK(verify_injection(text, staggered.output, profile, options.plan).neutral);
  }
}

TEST_CASE("injector: each planned scan carries its block, as inserted before its line", "[gcode][injector]") {
  const std::string text = small_print("M83");
  const MachineProfile profile;
  const InjectionResult result = inject_scans(text, profile, InjectionOptions{});
  REQUIRE(result.scans.size() == 4);
  // The original file's lines, and the output's: each block's lines come right before its before_line.
  const auto split = [](const std::string& all) {
    std::vector<std::string> lines;
    std::istringstream in(all);
    for (std::string line; std::getline(in, line);) lines.push_back(line);
    return lines;
  };
  const std::vector<std::string> original = split(text);
  const std::vector<std::string> output = split(result.output);
  std::size_t inserted = 0;  // block lines before the current scan's
  for (const PlannedScan& scan : result.scans) {
    INFO(scan.layer.label());
    REQUIRE(scan.block.valid);
    CHECK(scan.block.steps.size() == scan.step_count);
    CHECK(scan.block.scan_z_mm == scan.scan_z_mm);
    const std::size_t first = scan.before_line - 1 + inserted;  // 0-based index of the block's first line
    REQUIRE(first + scan.block.lines.size() <= output.size());
    for (std::size_t i = 0; i < scan.block.lines.size(); ++i) CHECK(output[first + i] == scan.block.lines[i]);
    if (scan.before_line <= original.size()) {
      CHECK(output[first + scan.block.lines.size()] == original[scan.before_line - 1]);
    }
    inserted += scan.block.lines.size();
  }
  CHECK(output.size() == original.size() + inserted);
}

TEST_CASE("injector: a tampered block is caught by the neutrality check", "[gcode][injector]") {
  const std::string text = small_print("M83");
  const MachineProfile profile;
  const InjectionOptions options;
  const InjectionResult result = inject_scans(text, profile, options);
  std::string broken = result.output;
  // Drop the feedrate restore of the first block: the state at resume differs.
  const std::size_t restore = broken.find("G1 F");
  REQUIRE(restore != std::string::npos);
  broken.erase(restore, broken.find('\n', restore) - restore + 1);
  CHECK_FALSE(verify_injection(text, broken, profile, options.plan).neutral);
  // A block that moves low over the part.
  std::string low = result.output;
  const std::size_t lift = low.find("G1 Z5.2");
  REQUIRE(lift != std::string::npos);
  low.replace(lift, 7, "G1 Z0.5");
  CHECK_FALSE(verify_injection(text, low, profile, options.plan).neutral);
}

TEST_CASE("injector: a sweep lifts on its way out and descends on its way back, ramps the check accepts",
          "[gcode][injector][sweep]") {
  const std::string text = small_print("M83");
  const MachineProfile profile;
  InjectionOptions options;
  options.plan.method = ScanMethod::kSweep;
  const InjectionResult result = inject_scans(text, profile, options);
  REQUIRE(!result.scans.empty());
  const PlannedScan& scan = result.scans.back();  // layer 2, printed at Z 0.6 from (100, 100)
  REQUIRE(scan.layer == layerscan::ScanLayer::layer(2));
  // No move of Z alone: the first travel carries the lift, the return the descent onto the resume point.
  std::vector<std::string> moves;
  for (const std::string& line : scan.block.lines) {
    if (line.rfind("G1 ", 0) == 0 && line.find(" E") == std::string::npos && line.find('X') != std::string::npos)
      moves.push_back(line);
    CHECK(line.rfind("G1 Z", 0) == std::string::npos);
  }
  REQUIRE(moves.size() >= 3);
  CHECK_THAT(moves.front(), Catch::Contains(" Z2.6 "));  // the scan height: 2 mm above the top
  CHECK_THAT(moves.back(), Catch::StartsWith("G1 X100 Y100 Z0.6 "));
  // At most the profile's Z speed: the feed leaves 2 mm of Z at least 2 / z_feedrate_mm_s seconds.
  const double feed = std::stod(moves.front().substr(moves.front().find(" F") + 2)) / 60.0;
  const double x = std::stod(moves.front().substr(moves.front().find('X') + 1));
  const double y = std::stod(moves.front().substr(moves.front().find('Y') + 1));
  const double length = std::sqrt((x - 100) * (x - 100) + (y - 100) * (y - 100) + 4.0);
  CHECK(length / feed >= 2.0 / options.plan.z_feedrate_mm_s - 1e-6);
  const NeutralityReport report = verify_injection(text, result.output, profile, options.plan);
  for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
  CHECK(report.neutral);
  CHECK(report.lowest_clearance_mm >= options.plan.min_clearance_mm);
  // A ramp that does not start where the print left the head drags the nozzle low over the part: refused.
  std::string off = result.output;
  const std::size_t first = off.rfind(moves.front());
  REQUIRE(first != std::string::npos);
  off.insert(first, "G1 X101 Y101 F6000\n");
  const NeutralityReport refused = verify_injection(text, off, profile, options.plan);
  CHECK_FALSE(refused.neutral);
  bool named = false;
  for (const std::string& problem : refused.problems) named |= problem.find("above the print") != std::string::npos;
  CHECK(named);
}

TEST_CASE("injector: a sweep covers its layer across the passes and the whole print so far along them",
          "[gcode][injector][sweep]") {
  // Layer 0 is 20 mm square at X 100..120; layers 1 and 2 are 10 x 8 mm at X 110..120, Y 110..118.
  std::string text = "G28\nG90\nM83\nG1 Z0.3 F600\nG92 E0\n";
  for (int layer = 0; layer < 3; ++layer) {
    const std::string z = layer_z(layer);
    const bool base = layer == 0;
    text += ";LAYER_CHANGE\n;Z:" + z + "\n;HEIGHT:0.2\nG1 Z" + z + " F600\n";
    text += base ? "G1 X100 Y100 F6000\nG1 X120 Y100 E1 F1200\nG1 X120 Y120 E1\nG1 X100 Y120 E1\nG1 X100 Y100 E1\n"
                 : "G1 X110 Y110 F6000\nG1 X120 Y110 E1 F1200\nG1 X120 Y118 E1\nG1 X110 Y118 E1\nG1 X110 Y110 E1\n";
  }
  const MachineProfile profile;
  InjectionOptions options;
  options.plan.method = ScanMethod::kSweep;
  const InjectionResult result = inject_scans(text, profile, options);
  const auto scan = std::find_if(result.scans.begin(), result.scans.end(),
                                 [](const PlannedScan& s) { return s.layer == layerscan::ScanLayer::layer(2); });
  REQUIRE(scan != result.scans.end());
  REQUIRE(scan->block.passes.size() == 1);
  const ScanPass& pass = scan->block.passes.front();
  // Along X (the passes): the base's walls at 100 and 120, where a shift of the head shows against old material.
  CHECK(pass.laser_low_mm == Approx(100.0 - options.plan.margin_mm));
  CHECK(pass.laser_high_mm == Approx(120.0 + options.plan.margin_mm));
  // Across: the layer's own strip, centred on its 110..118 (the print so far spans 100..120).
  CHECK(pass.from_mm[1] == Approx(114.0));
  // A stepped scan covers the whole print so far, across as well.
  InjectionOptions stepped;
  const InjectionResult steps = inject_scans(text, profile, stepped);
  CHECK(steps.scans.back().block.steps.size() > scan->block.passes.size());
}

TEST_CASE("injector: refuses files it cannot reason about", "[gcode][injector]") {
  const MachineProfile profile;
  const InjectionOptions options;
  std::string no_home = small_print("M83");
  no_home.erase(0, 4);  // drop "G28\n"
  CHECK_THROWS_WITH(inject_scans(no_home, profile, options), Catch::Contains("not homed"));
  std::string outside = small_print("M83");
  outside.insert(outside.find(";LAYER_CHANGE"), "G1 X300 Y10\n");
  CHECK_THROWS_WITH(inject_scans(outside, profile, options), Catch::Contains("outside the machine"));
  std::string unknown = small_print("M83");
  unknown.insert(unknown.find(";LAYER_CHANGE"), "G1 X{machine_depth}\n");
  CHECK_THROWS_WITH(inject_scans(unknown, profile, options), Catch::Contains("position is unknown"));
  const InjectionResult once = inject_scans(small_print("M83"), profile, options);
  CHECK_THROWS_WITH(inject_scans(once.output, profile, options), Catch::Contains("already contains"));
}

TEST_CASE("injector: every shared file injects neutrally inside the bed", "[gcode][injector][corpus]") {
  const auto files = testing::corpus_files();
  if (files.empty()) {
    WARN("shared G-code corpus not found at " << testing::corpus_directory() << ": skipped");
    return;
  }
  const MachineProfile profile;
  const InjectionOptions options;
  for (const auto& path : files) {
    INFO(path.filename().string());
    const std::string text = layerscan::read_file(path);
    const InjectionResult result = inject_scans(text, profile, options);
    const NeutralityReport report = verify_injection(text, result.output, profile, options.plan);
    for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
    CHECK(report.neutral);
    CHECK(report.layer_count == result.analysis.layers.size());
    // Every layer that printed something is scanned (the schedule is every layer) and has its markers.
    std::size_t printed_layers = 0;
    for (const Layer& layer : result.analysis.layers) printed_layers += layer.segment_count > 0 ? 1 : 0;
    CHECK(report.scanned_layer_count == printed_layers);
    CHECK(report.block_count == printed_layers + 1);
    CHECK(report.lowest_clearance_mm >= options.plan.min_clearance_mm);
    for (const Layer& layer : result.analysis.layers) {
      if (layer.segment_count == 0) continue;
      const std::string marker = "@layerscan snapshot layer=" + std::to_string(layer.index) + " step=0 ";
      CHECK(result.output.find(marker) != std::string::npos);
    }
    const TimeEstimate original = estimate_print_time(text, profile, options.plan.snapshot_time_s);
    const TimeEstimate injected = estimate_print_time(result.output, profile, options.plan.snapshot_time_s);
    CHECK(original.scan_s == 0.0);
    CHECK(injected.print_s == Approx(original.total_s).epsilon(0.01));
    CHECK(injected.scan_s > 0.0);
  }
}

TEST_CASE("injector: with comments stripped (geometric layers) injection is still neutral",
          "[gcode][injector][corpus]") {
  const auto files = testing::corpus_files();
  if (files.empty()) {
    WARN("shared G-code corpus not found at " << testing::corpus_directory() << ": skipped");
    return;
  }
  const MachineProfile profile;
  InjectionOptions options;
  options.plan.schedule.every_n_layers = 5;
  for (const auto& path : files) {
    INFO(path.filename().string());
    const std::string text = strip_all_comments(layerscan::read_file(path));
    const InjectionResult result = inject_scans(text, profile, options);
    CHECK(result.analysis.source == LayerSource::kGeometry);
    const NeutralityReport report = verify_injection(text, result.output, profile, options.plan);
    for (const std::string& problem : report.problems) UNSCOPED_INFO(problem);
    CHECK(report.neutral);
    // Layers 0, 5, 10, ... and the last, plus the reference scan.
    const std::size_t layers = result.analysis.layers.size();
    const std::size_t expected = (layers + 4) / 5 + ((layers - 1) % 5 != 0 ? 1 : 0) + 1;
    CHECK(report.block_count == expected);
    CHECK(report.lowest_clearance_mm >= options.plan.min_clearance_mm);
  }
}

// Issue 15, case 5: one arc line must not make a huge block (or minutes of work); the error names the line.
TEST_CASE("injector: refuses an arc whose sweep leaves the machine, naming its line", "[gcode][injector][arc]") {
  const MachineProfile profile;
  const InjectionOptions options;
  for (const std::string arc : {"G3 X50 Y55 I1000000 J0 E1", "G2 X100 Y100 I100000 J0 E1", "G2 I150 J0 E1"}) {
    INFO(arc);
    std::string text = small_print("M83");
    const std::size_t at = text.find("G1 X120 Y100");  // the first extrusion of layer 0
    text.insert(text.find('\n', at) + 1, arc + "\n");
    const std::size_t arc_line =
        static_cast<std::size_t>(std::count(text.begin(), text.begin() + text.find(arc), '\n')) + 1;
    CHECK_THROWS_WITH(
        inject_scans(text, profile, options),
        Catch::StartsWith("line " + std::to_string(arc_line) + ": ") && Catch::Contains("refusing to inject"));
  }
}

// Issue 15, case 12: a firmware reads `Xnan` as a number (strtod does); such a file is refused, naming the line.
TEST_CASE("injector: refuses a non-finite number, naming its line", "[gcode][injector][nan]") {
  const MachineProfile profile;
  const InjectionOptions options;
  // Alone after homing: before, this said "no layers found".
  CHECK_THROWS_WITH(inject_scans("G28\nG1 Z0.2 F600\nG1 Xnan Y10 E1\n", profile, options),
                    Catch::StartsWith("line 3: ") && Catch::Contains("not a finite number") && Catch::Contains("Xnan"));
  // Inside a print whose next move makes the position known again: before, this was injected silently.
  std::string text = small_print("M83");
  text.insert(text.find("G1 X120 Y120"), "G1 X110 Y-inf E1\n");
  const std::size_t line =
      static_cast<std::size_t>(std::count(text.begin(), text.begin() + text.find("Y-inf"), '\n')) + 1;
  CHECK_THROWS_WITH(inject_scans(text, profile, options),
                    Catch::StartsWith("line " + std::to_string(line) + ": ") && Catch::Contains("Y-inf"));
}

// Issue 15, case 12: a file with CR-only line endings is one 60 kB line to us (and to most hosts): say so.
TEST_CASE("injector: a file with CR-only line endings is refused as such", "[gcode][injector][line_endings]") {
  const MachineProfile profile;
  const InjectionOptions options;
  std::string text = small_print("M83");
  std::replace(text.begin(), text.end(), '\n', '\r');
  CHECK_THROWS_WITH(inject_scans(text, profile, options), Catch::Contains("CR line endings"));
  // CRLF stays accepted, and the output keeps it.
  std::string crlf;
  for (const char c : small_print("M83")) crlf += c == '\n' ? std::string("\r\n") : std::string(1, c);
  const InjectionResult result = inject_scans(crlf, profile, options);
  CHECK(result.scans.size() == 4);
  CHECK(result.output.find("\r\n@layerscan begin") != std::string::npos);
}

// Issue 15, case 5: a 20 MB line was warned about and then copied into the output for the firmware to choke on.
TEST_CASE("injector: refuses an over-long line, naming it and its length", "[gcode][injector][line_length]") {
  const MachineProfile profile;
  const InjectionOptions options;
  std::string text = small_print("M83");
  const std::size_t at = text.find(";LAYER_CHANGE");
  text.insert(at, "G1 X100 ;" + std::string(100000, 'a') + "\n");
  const std::size_t line = static_cast<std::size_t>(std::count(text.begin(), text.begin() + at, '\n')) + 1;
  CHECK_THROWS_WITH(inject_scans(text, profile, options), Catch::StartsWith("line " + std::to_string(line) + ": ") &&
                                                              Catch::Contains("100009 bytes") &&
                                                              Catch::Contains("4096"));
}
