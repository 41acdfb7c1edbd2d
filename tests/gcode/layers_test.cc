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
