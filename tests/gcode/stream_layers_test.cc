#include "layerscan/gcode/stream_layers.h"

#include <catch2/catch.hpp>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/gcode/toolpath.h"
#include "shared_corpus.h"

using namespace layerscan::gcode;

namespace {

struct Streamed {
  std::vector<LayerChange> changes;
  std::vector<std::size_t> detected_at;  // the line before which each change was reported
  std::optional<CompletedLayer> last;
};

Streamed stream(const std::string& text) {
  Streamed result;
  StreamLayerDetector detector{MachineProfile{}};
  LineSplitter splitter(text);
  std::string_view line;
  std::size_t number = 0;
  while (splitter.next(line, number)) {
    const StreamLayerDetector::Fed fed = detector.feed(line);
    if (fed.change) {
      result.changes.push_back(*fed.change);
      result.detected_at.push_back(number);
    }
  }
  result.last = detector.finish();
  return result;
}

void check_box(const BedBox& streamed, const BedBox& analysed) {
  CHECK(streamed.min_x == analysed.min_x);
  CHECK(streamed.min_y == analysed.min_y);
  CHECK(streamed.max_x == analysed.max_x);
  CHECK(streamed.max_y == analysed.max_y);
}

// Every layer the stream reports completed is analyze_print's layer of the same index: Z, height, start line,
// segment count, region and top so far, exactly.
void compare_with_analysis(const std::string& text) {
  AnalysisOptions options;
  options.layers.use_markers = false;
  options.keep_segments = false;
  const PrintAnalysis print = analyze_print(text, MachineProfile{}, options);
  const Streamed streamed = stream(text);
  REQUIRE(print.source == LayerSource::kGeometry);
  REQUIRE(!print.layers.empty());
  REQUIRE(streamed.changes.size() + 1 == print.layers.size());
  REQUIRE(streamed.last.has_value());
  std::vector<CompletedLayer> completed;
  for (const LayerChange& change : streamed.changes) completed.push_back(change.completed);
  completed.push_back(*streamed.last);
  for (std::size_t i = 0; i < print.layers.size(); ++i) {
    INFO("layer " << i);
    const Layer& layer = print.layers[i];
    const CompletedLayer& got = completed[i];
    CHECK(got.index == layer.index);
    CHECK(got.z_mm == layer.z_mm);
    CHECK(got.height_mm == Approx(layer.height_mm).margin(1e-12));
    CHECK(got.start_line == layer.start_line);
    CHECK(got.segment_count == layer.segment_count);
    check_box(got.bbox, layer.bbox);
    check_box(got.bbox_so_far, layer.bbox_so_far);
    CHECK(got.top_z_so_far_mm == layer.top_z_so_far_mm);
    if (i + 1 < print.layers.size()) {
      const LayerChange& change = streamed.changes[i];
      CHECK(change.next_index == static_cast<int>(i + 1));
      CHECK(change.next_start_line == print.layers[i + 1].start_line);
      CHECK(change.next_z_mm == print.layers[i + 1].z_mm);
      // Reported no later than the next layer's first extrusion, never before its start.
      CHECK(streamed.detected_at[i] >= print.layers[i + 1].start_line);
      CHECK(streamed.detected_at[i] <= print.layers[i + 1].start_line + 200);
    }
  }
}

}  // namespace

TEST_CASE("stream layers: a hand-made print with a prime line above the first layer", "[gcode][stream_layers]") {
  const std::string text =
      "G28\nG90\nM82\nG92 E0\n"
      "G1 Z0.28 F600\nG1 X5 Y5 E1 F1200\nG1 X60 Y5 E3\n"          // prime line at 0.28
      "G1 Z0.2\nG1 X10 Y10\nG1 X20 Y10 E4\nG1 X20 Y20 E5\n"       // layer 0 at 0.2
      "G1 E3 F2400\nG1 Z0.4\nG1 X10 Y10\nG1 E5\nG1 X21 Y10 E6\n"  // layer 1 at 0.4
      "G1 Z0.6\nG1 X12 Y12 E7\n"                                  // layer 2 at 0.6
      "M104 S0\n";
  const Streamed streamed = stream(text);
  REQUIRE(streamed.changes.size() == 2);
  const LayerChange& first = streamed.changes[0];
  CHECK(first.completed.index == 0);
  CHECK(first.completed.z_mm == 0.2);
  CHECK(first.completed.bbox_so_far == BedBox{10, 10, 20, 20});  // the prime line is not part of the print
  CHECK(first.completed.top_z_so_far_mm == 0.28);                // but it is material on the bed
  CHECK(first.next_z_mm == 0.4);
  CHECK(first.next_start_line == 12);    // right after layer 0's last extrusion (line 11)
  CHECK(streamed.detected_at[0] == 16);  // the first extrusion at 0.4
  CHECK(streamed.changes[1].completed.bbox_so_far == BedBox{10, 10, 21, 20});
  REQUIRE(streamed.last);
  CHECK(streamed.last->index == 2);
  compare_with_analysis(text);
}

TEST_CASE("stream layers: the state before the reporting line is where a block goes", "[gcode][stream_layers]") {
  StreamLayerDetector detector{MachineProfile{}};
  for (const char* line : {"G28", "G1 Z0.2 F600", "G1 X10 Y10 E1 F1200", "G1 Z0.4", "G1 X15 Y10"}) {
    CHECK_FALSE(detector.feed(line).change);
  }
  const StreamLayerDetector::Fed fed = detector.feed("G1 X20 Y10 E2");
  REQUIRE(fed.change);
  CHECK(detector.state_before_last_line().position[kX] == 15);
  CHECK(detector.state_before_last_line().position[kZ] == 0.4);
  CHECK(detector.state().position[kX] == 20);
}

TEST_CASE("stream layers: every shared file, comments stripped, gives analyze_print's layers",
          "[gcode][stream_layers][corpus]") {
  const auto files = testing::corpus_files();
  if (files.empty()) {
    WARN("shared G-code corpus not found at " << testing::corpus_directory() << ": skipped");
    return;
  }
  for (const auto& path : files) {
    INFO(path.filename().string());
    compare_with_analysis(strip_all_comments(layerscan::read_file(path)));
  }
}

TEST_CASE("stream layers: the demo print, comments stripped", "[gcode][stream_layers]") {
  const std::filesystem::path demo =
      std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "daemon" / "demo" / "demo_step.gcode";
  if (!std::filesystem::exists(demo)) {
    WARN(demo << " not found: skipped");
    return;
  }
  compare_with_analysis(strip_all_comments(layerscan::read_file(demo)));
}
