#include "layerscan/gcode/layers.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/gcode/toolpath.h"
#include "shared_corpus.h"

using namespace layerscan::gcode;

namespace {

// The slicer's own record, read from the text independently of the parser: every layer-start marker, and the
// `;Z:` that follows PrusaSlicer's.
struct SlicerRecord {
  std::vector<double> prusa_z;
  std::vector<long long> cura_numbers;
};

SlicerRecord read_markers(const std::string& text) {
  SlicerRecord record;
  std::size_t position = 0;
  bool expect_z = false;
  while (position < text.size()) {
    std::size_t end = text.find('\n', position);
    if (end == std::string::npos) end = text.size();
    const std::string line = text.substr(position, end - position);
    position = end + 1;
    if (line == ";LAYER_CHANGE") expect_z = true;
    if (expect_z && line.rfind(";Z:", 0) == 0) {
      record.prusa_z.push_back(std::stod(line.substr(3)));
      expect_z = false;
    }
    if (line.rfind(";LAYER:", 0) == 0) record.cura_numbers.push_back(std::stoll(line.substr(7)));
  }
  return record;
}

}  // namespace

TEST_CASE("layers: markers of every shared file give the slicer's layers and Z", "[gcode][layers][corpus]") {
  const auto files = testing::corpus_files();
  if (files.empty()) {
    WARN("shared G-code corpus not found at " << testing::corpus_directory() << ": skipped");
    return;
  }
  for (const auto& path : files) {
    INFO(path.filename().string());
    const std::string text = layerscan::read_file(path);
    const SlicerRecord record = read_markers(text);
    const PrintAnalysis print = analyze_print(text, MachineProfile{});
    REQUIRE(print.source == LayerSource::kMarkers);
    if (!record.prusa_z.empty()) {
      CHECK(print.dialect == MarkerDialect::kPrusaSlicer);
      REQUIRE(print.layers.size() == record.prusa_z.size());
      for (std::size_t i = 0; i < print.layers.size(); ++i) {
        INFO("layer " << i);
        CHECK(print.layers[i].z_mm == record.prusa_z[i]);
        // The extrusion of each layer happens at the Z the marker announces.
        CHECK(print.layers[i].extrusion_z_mm == Approx(record.prusa_z[i]).margin(1e-6));
        CHECK(print.layers[i].segment_count > 0);
      }
    } else {
      CHECK(print.dialect == MarkerDialect::kCura);
      REQUIRE(print.layers.size() == record.cura_numbers.size());
      for (std::size_t i = 0; i < print.layers.size(); ++i) {
        INFO("layer " << i);
        CHECK(print.layers[i].slicer_number == record.cura_numbers[i]);
        // Cura's Ender-3 profile: 0.3 mm first layer, then 0.1 mm layers ("Layer height: 0.1" in the header).
        CHECK(print.layers[i].z_mm == Approx(0.3 + 0.1 * static_cast<double>(i)).margin(1e-6));
      }
      REQUIRE(print.declared_layer_count.has_value());
      CHECK(*print.declared_layer_count >= static_cast<long long>(print.layers.size()));
    }
    for (std::size_t i = 1; i < print.layers.size(); ++i) {
      CHECK(print.layers[i].z_mm > print.layers[i - 1].z_mm);
      CHECK(print.layers[i].height_mm > 0.0);
    }
  }
}

TEST_CASE("layers: with comments stripped, geometry finds the same layers", "[gcode][layers][corpus]") {
  const auto files = testing::corpus_files();
  if (files.empty()) {
    WARN("shared G-code corpus not found at " << testing::corpus_directory() << ": skipped");
    return;
  }
  for (const auto& path : files) {
    INFO(path.filename().string());
    const std::string text = layerscan::read_file(path);
    const PrintAnalysis with_markers = analyze_print(text, MachineProfile{});
    const std::string stripped = strip_all_comments(text);
    const PrintAnalysis geometric = analyze_print(stripped, MachineProfile{});
    REQUIRE(geometric.source == LayerSource::kGeometry);
    REQUIRE(geometric.layers.size() == with_markers.layers.size());
    for (std::size_t i = 0; i < geometric.layers.size(); ++i) {
      INFO("layer " << i);
      CHECK(geometric.layers[i].z_mm == Approx(with_markers.layers[i].z_mm).margin(1e-6));
      // Same extrusion per layer. Documented difference: none beyond the prime line, which both detectors put
      // before layer 0 (markers: it precedes the first marker; geometry: it lies above, or before a lift).
      CHECK(geometric.layers[i].segment_count == with_markers.layers[i].segment_count);
      CHECK(geometric.layers[i].extruded_mm == Approx(with_markers.layers[i].extruded_mm).epsilon(1e-9));
    }
    CHECK(geometric.prime_segment_count == with_markers.prime_segment_count);
    CHECK(geometric.print_bbox.min_x == Approx(with_markers.print_bbox.min_x));
    CHECK(geometric.print_bbox.max_y == Approx(with_markers.print_bbox.max_y));
  }
}

namespace {
// Relative E throughout, so that every `E1` below extrudes 1 mm.
PrintAnalysis analyse(const std::string& text, bool markers = true) {
  AnalysisOptions options;
  options.layers.use_markers = markers;
  return analyze_print("M83\n" + text, MachineProfile{}, options);
}
}  // namespace

TEST_CASE("layers: each slicer dialect is recognised", "[gcode][layers]") {
  const std::string moves0 = "G1 Z0.2\nG1 X10 Y10 E1\n";
  const std::string moves1 = "G1 Z0.4\nG1 X20 Y10 E1\n";
  SECTION("Simplify3D") {
    const PrintAnalysis print = analyse("G28\n; layer 1, Z = 0.200\n" + moves0 + "; layer 2, Z = 0.400\n" + moves1);
    CHECK(print.dialect == MarkerDialect::kSimplify3d);
    REQUIRE(print.layers.size() == 2);
    CHECK(print.layers[1].z_mm == 0.4);
    CHECK(print.layers[1].slicer_number == 2);
  }
  SECTION("Bambu / Orca-BBL") {
    const PrintAnalysis print = analyse("G28\n; CHANGE_LAYER\n; Z_HEIGHT: 0.2\n; LAYER_HEIGHT: 0.2\n" + moves0 +
                                        "; CHANGE_LAYER\n; Z_HEIGHT: 0.4\n; LAYER_HEIGHT: 0.2\n" + moves1);
    CHECK(print.dialect == MarkerDialect::kBambu);
    REQUIRE(print.layers.size() == 2);
    CHECK(print.layers[1].z_mm == 0.4);
    CHECK(print.layers[1].height_mm == 0.2);
  }
  SECTION("Klipper SET_PRINT_STATS_INFO, with a PrusaSlicer file using it in its layer-change code") {
    const PrintAnalysis print =
        analyse("G28\nSET_PRINT_STATS_INFO TOTAL_LAYER=2\nSET_PRINT_STATS_INFO CURRENT_LAYER=1\n" + moves0 +
                "SET_PRINT_STATS_INFO CURRENT_LAYER=2\n" + moves1);
    CHECK(print.dialect == MarkerDialect::kKlipper);
    REQUIRE(print.layers.size() == 2);
    CHECK(print.declared_layer_count == 2);
    CHECK(print.layers[0].z_mm == 0.2);
    const PrintAnalysis both = analyse("G28\n;LAYER_CHANGE\n;Z:0.2\nSET_PRINT_STATS_INFO CURRENT_LAYER=1\n" + moves0 +
                                       ";LAYER_CHANGE\n;Z:0.4\nSET_PRINT_STATS_INFO CURRENT_LAYER=2\n" + moves1);
    CHECK(both.dialect == MarkerDialect::kPrusaSlicer);
    CHECK(both.layers.size() == 2);  // not counted twice
  }
  SECTION("Cura with negative raft layers") {
    const PrintAnalysis print = analyse("G28\n;LAYER_COUNT:4\n;LAYER:-2\n" + moves0 + ";LAYER:-1\n" + moves1 +
                                        ";LAYER:0\nG1 Z0.6\nG1 X30 Y10 E1\n;LAYER:1\nG1 Z0.8\nG1 X40 Y10 E1\n");
    REQUIRE(print.layers.size() == 4);
    CHECK(print.layers[0].slicer_number == -2);
    CHECK(print.layers[2].slicer_number == 0);
    CHECK(print.layers[2].z_mm == Approx(0.6));
  }
  SECTION("a marker inside a command's comment is not a layer") {
    const PrintAnalysis print = analyse("G28\n;LAYER:0\n" + moves0 + "M117 x ;LAYER:1\n" + moves1);
    CHECK(print.layers.size() == 1);
  }
}

TEST_CASE("layers: geometry ignores z-hops and travel lifts, handles spiral mode", "[gcode][layers]") {
  // Layer 0 at 0.2 with a 0.6 mm z-hop travel; layer 1 at 0.4 reached by a travel lift to 5 mm first.
  const std::string hops =
      "G28\nG1 Z0.2 F600\nG1 X10 Y10 E1\nG1 Z0.8\nG1 X50 Y50\nG1 Z0.2\nG1 X60 Y50 E1\n"
      "G1 Z5\nG1 X10 Y10\nG1 Z0.4\nG1 X20 Y10 E1\n";
  const PrintAnalysis print = analyse(hops, false);
  REQUIRE(print.layers.size() == 2);
  CHECK(print.layers[0].z_mm == 0.2);
  CHECK(print.layers[0].segment_count == 2);
  CHECK(print.layers[1].z_mm == 0.4);
  // Vase: two flat layers of 0.2, then a spiral climbing 0.2 mm per square (4 moves of 0.05).
  std::string vase = "G28\nG1 Z0.2\nG1 X10 Y10 E1\nG1 X20 Y10 E1\nG1 Z0.4\nG1 X10 Y10 E1\nG1 X20 Y10 E1\n";
  double z = 0.4;
  for (int turn = 0; turn < 5; ++turn) {
    const char* corners[] = {"X20 Y20", "X10 Y20", "X10 Y10", "X20 Y10"};
    for (const char* corner : corners) {
      z += 0.05;
      vase += std::string("G1 ") + corner + " Z" + std::to_string(z) + " E1\n";
    }
  }
  const PrintAnalysis spiral = analyse(vase, false);
  CHECK(spiral.layers.size() == 2 + 5);  // one layer per 0.2 mm of climb
  // Priming: a line at 0.28 before a 0.2 mm first layer is not a layer.
  const PrintAnalysis primed = analyse(
      "G28\nG1 Z0.28\nG1 X2 Y10\nG1 Y140 E10\nG1 Z0.2\nG1 X100 Y100\n"
      "G1 X110 Y100 E1\nG1 Z0.4\nG1 X100 Y100 E1\n",
      false);
  REQUIRE(primed.layers.size() == 2);
  CHECK(primed.layers[0].z_mm == 0.2);
  CHECK(primed.prime_segment_count == 1);
  CHECK(primed.print_bbox.min_x == 100.0);
}

TEST_CASE("toolpath: widths from WIDTH: or from E, features from TYPE:", "[gcode][layers]") {
  const PrintAnalysis print = analyse(
      "G28\nM83\n;LAYER_CHANGE\n;Z:0.2\n;HEIGHT:0.2\nG1 Z0.2\n;TYPE:Perimeter\n;WIDTH:0.45\nG1 X10 E0.5\n"
      ";LAYER:1\n");
  REQUIRE(print.segments.size() == 1);
  CHECK(print.segments[0].width_mm == 0.45);
  CHECK(print.feature_names[print.segments[0].feature] == "Perimeter");
  // 10 mm carrying E such that the bead is 0.45 x 0.2: (0.45 - 0.2) 0.2 + pi 0.01 = 0.081416 mm^2.
  const double area = (0.45 - 0.2) * 0.2 + 3.14159265358979 * 0.2 * 0.2 / 4;
  const double e = area * 10 / (3.14159265358979 * 1.75 * 1.75 / 4);
  CHECK(bead_width_mm(e, 10, 0.2, 1.75) == Approx(0.45));
}
