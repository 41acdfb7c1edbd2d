// The deposition model fed by the virtual firmware: real slicer output lands at its layer heights, each print
// defect changes the surface where (and only where) it should, and arcs deposit along the arc.
#include <catch2/catch.hpp>

#include <chrono>
#include <cmath>
#include <cstring>
#include <fstream>
#include <sstream>

#include "layerscan/common/error.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/printer/marlin_reply.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/virtual_printer.h"
#include "temp_folder.h"

using namespace layerscan::printer;
using namespace layerscan::sim;

namespace {

constexpr double kPi = 3.14159265358979323846;

// A host sending one numbered, checksummed line at a time and waiting for its ok; simulated time jumps to the
// firmware's next event.
class Host {
 public:
  explicit Host(VirtualFirmware& firmware) : firmware_(firmware) { send("M110 N0", 0); }

  void send_all(const std::vector<std::string>& lines) {
    for (const std::string& line : lines) {
      const std::string command = strip_gcode_comment(line);
      if (!command.empty()) send(command, ++number_);
    }
  }

 private:
  void send(const std::string& command, long long number) {
    firmware_.receive(frame_marlin_line(number, command) + "\n");
    for (int guard = 0; guard < 1000000; ++guard) {
      firmware_.advance(now_);
      for (const std::string& reply : splitter_.feed(firmware_.take_output())) {
        if (reply.rfind("Error", 0) == 0) FAIL("firmware: " << reply << " for " << command);
        if (reply == "ok") return;
      }
      const double next = firmware_.next_event_s();
      now_ = std::isfinite(next) ? std::max(now_, next) : now_ + 0.01;
    }
    FAIL("no ok for " << command);
  }

  VirtualFirmware& firmware_;
  LineSplitter splitter_;
  double now_ = 0.0;
  long long number_ = 0;
};

std::vector<std::string> read_lines(const std::filesystem::path& path) {
  std::ifstream input(path);
  std::vector<std::string> lines;
  for (std::string line; std::getline(input, line);) lines.push_back(line);
  return lines;
}

std::string fixed(double value) {
  char text[32];
  std::snprintf(text, sizeof text, "%.4f", value);
  return text;
}

// A 20 x 20 mm square (x, y in [100, 120]) of `layers` layers of 0.2 mm: rectilinear lines along X, 49 per layer,
// their E sized like a slicer's (cross-section = layer height x line spacing), travel between lines.
std::vector<std::string> square_gcode(int layers, double left_mm = 100.0, double bottom_mm = 100.0) {
  const double layer_mm = 0.2;
  const double spacing_mm = 20.0 / 49.0;
  const double e_per_mm = layer_mm * spacing_mm / (kPi * 1.75 * 1.75 / 4.0);
  std::vector<std::string> lines{"G28", "G90", "M82", "G92 E0", "G1 F3000"};
  double e = 0.0;
  for (int layer = 1; layer <= layers; ++layer) {
    lines.push_back("G1 Z" + fixed(layer * layer_mm));
    for (int i = 0; i < 49; ++i) {
      const double y = bottom_mm + (i + 0.5) * spacing_mm;
      const bool forward = i % 2 == 0;
      const double x0 = forward ? left_mm : left_mm + 20.0;
      const double x1 = forward ? left_mm + 20.0 : left_mm;
      lines.push_back("G0 X" + fixed(x0) + " Y" + fixed(y));
      e += 20.0 * e_per_mm;
      lines.push_back("G1 X" + fixed(x1) + " Y" + fixed(y) + " E" + fixed(e));
    }
  }
  lines.push_back("G0 Z" + fixed(layers * layer_mm + 5.0));
  return lines;
}

// Prints `lines` on a fresh virtual firmware with the given observer.
void print(FirmwareObserver& observer, const std::vector<std::string>& lines) {
  VirtualFirmware firmware(VirtualFirmware::Options{});
  firmware.set_observer(&observer);
  Host host(firmware);
  host.send_all(lines);
}

struct Bounds {
  double min_x = 1e9, min_y = 1e9, max_x = -1e9, max_y = -1e9;
};

// XY bounding box of a binary or ASCII STL's vertices.
Bounds stl_bounds(const std::filesystem::path& path) {
  std::ifstream input(path, std::ios::binary);
  std::string data((std::istreambuf_iterator<char>(input)), std::istreambuf_iterator<char>());
  Bounds bounds;
  auto add = [&](double x, double y) {
    bounds.min_x = std::min(bounds.min_x, x);
    bounds.max_x = std::max(bounds.max_x, x);
    bounds.min_y = std::min(bounds.min_y, y);
    bounds.max_y = std::max(bounds.max_y, y);
  };
  if (data.rfind("solid", 0) == 0 && data.find("facet") != std::string::npos) {
    std::istringstream text(data);
    for (std::string word; text >> word;) {
      if (word != "vertex") continue;
      double x, y, z;
      text >> x >> y >> z;
      add(x, y);
    }
    return bounds;
  }
  REQUIRE(data.size() >= 84);
  std::uint32_t triangles = 0;
  std::memcpy(&triangles, data.data() + 80, 4);
  REQUIRE(data.size() >= 84 + 50ull * triangles);
  for (std::uint32_t t = 0; t < triangles; ++t) {
    for (int v = 0; v < 3; ++v) {
      float xyz[3];
      std::memcpy(xyz, data.data() + 84 + 50ull * t + 12 + 12 * v, sizeof xyz);
      add(xyz[0], xyz[1]);
    }
  }
  return bounds;
}

// Cells (r, c) of the field whose centre lies in the box.
template <typename F>
void for_cells_in(const cv::Mat1f& field, double cell, double x0, double y0, double x1, double y1, F&& f) {
  for (int r = std::max(0, static_cast<int>(y0 / cell)); r < field.rows && (r + 0.5) * cell <= y1; ++r) {
    for (int c = std::max(0, static_cast<int>(x0 / cell)); c < field.cols && (c + 0.5) * cell <= x1; ++c) {
      const double x = (c + 0.5) * cell, y = (r + 0.5) * cell;
      if (x >= x0 && y >= y0) f(r, c, x, y);
    }
  }
}

// Where two fields differ by more than `tolerance`: the bounding box of those cells (empty: max < min).
Bounds difference_bounds(const cv::Mat1f& a, const cv::Mat1f& b, double cell, double tolerance) {
  Bounds bounds;
  for (int r = 0; r < a.rows; ++r) {
    for (int c = 0; c < a.cols; ++c) {
      if (std::abs(a(r, c) - b(r, c)) <= tolerance) continue;
      bounds.min_x = std::min(bounds.min_x, (c + 0.5) * cell);
      bounds.max_x = std::max(bounds.max_x, (c + 0.5) * cell);
      bounds.min_y = std::min(bounds.min_y, (r + 0.5) * cell);
      bounds.max_y = std::max(bounds.max_y, (r + 0.5) * cell);
    }
  }
  return bounds;
}

// A clean twin and a model with defects, printed from the same firmware stream.
struct Twins {
  explicit Twins(const std::string& defects)
      : clean(DepositionOptions{}), faulty(DepositionOptions{}, parse_print_defects(defects)) {
    fanout.add(&clean);
    fanout.add(&faulty);
  }
  DepositionModel clean;
  DepositionModel faulty;
  FanoutObserver fanout;
};

}  // namespace

TEST_CASE("a shared PrusaSlicer file deposits to its last layer height over the model's footprint",
          "[printer][deposition]") {
  const auto data = layerscan::testing::shared_data_dir();
  if (data.empty()) {
    WARN("skipped: ../shared/data is absent");
    return;
  }
  DepositionModel model(DepositionOptions{});
  const auto started = std::chrono::steady_clock::now();
  print(model, read_lines(data / "gcode/hexnut_prusa_absE.gcode"));
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
  const cv::Mat1f heights = model.heights();
  double low = 0.0, high = 0.0;
  cv::minMaxLoc(heights, &low, &high);
  INFO("printed in " << seconds << " s; max " << high);
  CHECK(model.max_height_mm() == Approx(high).margin(1e-6));
  CHECK(high == Approx(1.8).margin(0.02));  // the last layer, ;Z:1.8
  CHECK(low >= 0.0);
  CHECK(model.statistics().fallen_volume_mm3 == 0.0);

  // The part (above the 0.2 mm skirt) around the bed centre where the slicer placed it.
  const double cell = model.options().cell_mm;
  Bounds part;
  int top_cells = 0, exact_top_cells = 0;
  for_cells_in(heights, cell, 90, 90, 130, 130, [&](int r, int c, double x, double y) {
    if (heights(r, c) < 1.0) return;
    part.min_x = std::min(part.min_x, x - cell / 2);
    part.max_x = std::max(part.max_x, x + cell / 2);
    part.min_y = std::min(part.min_y, y - cell / 2);
    part.max_y = std::max(part.max_y, y + cell / 2);
    if (heights(r, c) > 1.7) {
      ++top_cells;
      if (std::abs(heights(r, c) - 1.8) <= 0.01) ++exact_top_cells;
    }
  });
  const Bounds model_bounds = stl_bounds(data / "models/M3_hex_nut.stl");
  INFO("part " << part.min_x << ".." << part.max_x << " x " << part.min_y << ".." << part.max_y);
  CHECK(part.max_x - part.min_x == Approx(model_bounds.max_x - model_bounds.min_x).margin(1.0));
  CHECK(part.max_y - part.min_y == Approx(model_bounds.max_y - model_bounds.min_y).margin(1.0));
  CHECK((part.min_x + part.max_x) / 2 == Approx(110.0).margin(0.5));  // PrusaSlicer centres it on the bed
  CHECK((part.min_y + part.max_y) / 2 == Approx(110.0).margin(0.5));
  // The top surface is flat at the layer height: most of it within 0.01 mm, the rest where the slicer overlaps
  // perimeters and infill in the nut's narrow wall, ironed to at most max_pile_mm proud.
  CHECK(top_cells > 1000);
  CHECK(exact_top_cells >= 0.85 * top_cells);
}

TEST_CASE("a clean square prints flat to its top layer, and only inside its outline", "[printer][deposition]") {
  DepositionModel model(DepositionOptions{});
  print(model, square_gcode(10));
  const cv::Mat1f heights = model.heights();
  const double cell = model.options().cell_mm;
  double worst_inside = 0.0;
  for_cells_in(heights, cell, 100.3, 100.3, 119.7, 119.7, [&](int r, int c, double, double) {
    worst_inside = std::max(worst_inside, std::abs(heights(r, c) - 2.0));
  });
  CHECK(worst_inside <= 0.01);
  CHECK(model.max_height_mm() <= 2.0 + 0.01);
  // Nothing outside the outline grown by a bead's reach.
  const Bounds printed = difference_bounds(heights, cv::Mat1f::zeros(heights.size()), cell, 1e-6);
  CHECK(printed.min_x >= 100.0 - 0.5);
  CHECK(printed.max_x <= 120.0 + 0.5);
  CHECK(printed.min_y >= 100.0 - 0.5);
  CHECK(printed.max_y <= 120.0 + 0.5);
  // Volume conservation, to the cell discretisation of the beads.
  CHECK(cv::sum(heights)[0] * cell * cell == Approx(model.statistics().extruded_volume_mm3).epsilon(0.01));
  CHECK(model.statistics().extruded_volume_mm3 == Approx(20.0 * 20.0 * 2.0).epsilon(1e-3));
}

TEST_CASE("skipped extrusion leaves a pit in its box and layer range only", "[printer][deposition][defects]") {
  Twins twins("skip:z=1.4-2.0,box=105/105/110/110");
  print(twins.fanout, square_gcode(10));
  const cv::Mat1f clean = twins.clean.heights(), faulty = twins.faulty.heights();
  const double cell = 0.1;
  for_cells_in(faulty, cell, 105.5, 105.5, 109.5, 109.5,
               [&](int r, int c, double, double) { REQUIRE(faulty(r, c) == Approx(1.2).margin(0.01)); });
  const Bounds changed = difference_bounds(clean, faulty, cell, 0.005);
  CHECK(changed.min_x >= 105.0 - 0.5);
  CHECK(changed.max_x <= 110.0 + 0.5);
  CHECK(changed.min_y >= 105.0 - 0.5);
  CHECK(changed.max_y <= 110.0 + 0.5);
}

TEST_CASE("an extrusion factor thins or thickens the layers in its box only", "[printer][deposition][defects]") {
  const double factor = GENERATE(0.7, 1.3);
  INFO("factor " << factor);
  Twins twins("factor:factor=" + std::to_string(factor) + ",z=1.4-2.0,box=105/105/110/110");
  print(twins.fanout, square_gcode(10));
  const cv::Mat1f clean = twins.clean.heights(), faulty = twins.faulty.heights();
  const double cell = 0.1;
  double sum = 0.0;
  int cells = 0;
  for_cells_in(faulty, cell, 105.5, 105.5, 109.5, 109.5, [&](int r, int c, double, double) {
    sum += faulty(r, c);
    ++cells;
  });
  const double mean = sum / cells;
  // Under-extrusion leaves gaps between thinner lines; over-extrusion piles up on them.
  if (factor < 1.0) {
    CHECK(mean < 2.0 - 0.05);
    CHECK(mean > 1.2);
  } else {
    // The nozzle irons the surplus: the top stands at most max_pile_mm proud, the rest is wiped off.
    CHECK(mean > 2.0 + 0.01);
    CHECK(twins.faulty.max_height_mm() <= 2.0 + twins.faulty.options().max_pile_mm + 1e-5);
    CHECK(twins.faulty.statistics().wiped_volume_mm3 > 10 * twins.clean.statistics().wiped_volume_mm3);
  }
  // Wider beads push into the next lines a little: the change stays within a few lines of the box.
  const double margin = factor < 1.0 ? 0.5 : 1.5;
  const Bounds changed = difference_bounds(clean, faulty, cell, 0.005);
  CHECK(changed.min_x >= 105.0 - margin);
  CHECK(changed.max_x <= 110.0 + margin);
  CHECK(changed.min_y >= 105.0 - margin);
  CHECK(changed.max_y <= 110.0 + margin);
}

TEST_CASE("a layer shift moves the layers above it and the head with them", "[printer][deposition][defects]") {
  Twins twins("shift:z=1.0,dx=0.5,dy=0");
  print(twins.fanout, square_gcode(10));
  CHECK(twins.faulty.head_offset_mm() == std::array<double, 2>{0.5, 0.0});
  const AxesPosition clean_head = twins.clean.head_position();
  const AxesPosition shifted_head = twins.faulty.head_position();
  CHECK(shifted_head.x_mm == Approx(clean_head.x_mm + 0.5));
  CHECK(shifted_head.y_mm == Approx(clean_head.y_mm));
  CHECK(twins.faulty.statistics().defects_fired == std::vector<PrintDefectType>{PrintDefectType::kLayerShift});
  // Layers 1.0 .. 2.0 stand 0.5 mm further along +X: a ledge of the lower 0.8 mm on the left, an overhang on the
  // right; the middle is unchanged.
  CHECK(twins.faulty.height_at(100.25, 110.0) == Approx(0.8).margin(0.01));
  CHECK(twins.faulty.height_at(120.25, 110.0) == Approx(2.0).margin(0.01));
  CHECK(twins.clean.height_at(120.25, 110.0) == Approx(0.0).margin(0.01));
  CHECK(twins.faulty.height_at(110.0, 110.0) == Approx(2.0).margin(0.01));
  const Bounds changed = difference_bounds(twins.clean.heights(), twins.faulty.heights(), 0.1, 0.005);
  CHECK(changed.min_x >= 100.0 - 0.5);
  CHECK(changed.max_x <= 120.5 + 0.5);
  // With a range, a move above it (a scan, a travel lift) does not fire it; the first move within it does.
  DepositionModel ranged(DepositionOptions{}, parse_print_defects("shift:z=1.0-1.1,dx=0.5"));
  print(ranged, {"G28", "G1 Z5 F600", "G1 X10 Y10"});
  CHECK(ranged.head_offset_mm() == std::array<double, 2>{0.0, 0.0});
  print(ranged, {"G1 Z1.05", "G1 X20"});
  CHECK(ranged.head_offset_mm() == std::array<double, 2>{0.5, 0.0});
  // A G28 finds the true position again.
  DepositionModel homed(DepositionOptions{}, parse_print_defects("shift:z=1.0,dy=-1"));
  print(homed, {"G28", "G1 Z2 F600", "G28"});
  CHECK(homed.head_offset_mm() == std::array<double, 2>{0.0, 0.0});
}

TEST_CASE("a blob is a dome on the surface it lands on", "[printer][deposition][defects]") {
  Twins twins("blob:z=2.0,at=110/110,d=1,h=1");
  print(twins.fanout, square_gcode(10));
  // It lands when the top layer starts, on the 1.8 mm surface below it.
  CHECK(twins.faulty.height_at(110.05, 110.05) == Approx(2.8).margin(0.03));
  CHECK(twins.faulty.max_height_mm() == Approx(2.8).margin(0.03));
  const Bounds changed = difference_bounds(twins.clean.heights(), twins.faulty.heights(), 0.1, 0.005);
  CHECK(changed.min_x >= 110.0 - 0.5 - 0.5);
  CHECK(changed.max_x <= 110.0 + 0.5 + 0.5);
  CHECK(changed.min_y >= 110.0 - 0.5 - 0.5);
  CHECK(changed.max_y <= 110.0 + 0.5 + 0.5);
}

TEST_CASE("a detached part is gone and what is printed after it falls to the bed", "[printer][deposition][defects]") {
  Twins twins("detach:z=1.6,box=95/95/125/125");
  print(twins.fanout, square_gcode(10));
  const auto statistics = twins.faulty.statistics();
  CHECK(statistics.defects_fired == std::vector<PrintDefectType>{PrintDefectType::kDetachedPart});
  // Three layers (1.6, 1.8, 2.0) of spaghetti: all of their plastic fell.
  CHECK(statistics.fallen_volume_mm3 == Approx(3 * 20.0 * 20.0 * 0.2).epsilon(1e-3));
  // It lies on the bed in a tangle about 0.6 mm deep on average (3 x 0.2 mm of volume), nowhere near 2 mm.
  const cv::Mat1f faulty = twins.faulty.heights();
  double inside_mm3 = 0.0;
  for_cells_in(faulty, 0.1, 95, 95, 125, 125, [&](int r, int c, double, double) { inside_mm3 += faulty(r, c) * 0.01; });
  CHECK(inside_mm3 == Approx(statistics.fallen_volume_mm3).epsilon(1e-3));
  CHECK(twins.faulty.max_height_mm() < 1.5);
  CHECK(twins.faulty.max_height_mm() > 0.3);
  CHECK(twins.clean.max_height_mm() == Approx(2.0).margin(0.01));
  const Bounds changed = difference_bounds(twins.clean.heights(), twins.faulty.heights(), 0.1, 0.005);
  CHECK(changed.min_x >= 95.0);
  CHECK(changed.max_x <= 125.0);
}

TEST_CASE("a G2 quarter circle deposits along the arc, in chords no longer than arc_segment_mm",
          "[printer][deposition][arc]") {
  struct MoveCounter : FirmwareObserver {
    void on_move(const PlannedMove& move) override {
      if (move.to.e_mm > move.from.e_mm) {
        ++extruding;
        longest_mm = std::max(longest_mm, std::hypot(move.to.x_mm - move.from.x_mm, move.to.y_mm - move.from.y_mm));
      }
    }
    int extruding = 0;
    double longest_mm = 0.0;
  } counter;
  DepositionModel model(DepositionOptions{});
  FanoutObserver fanout;
  fanout.add(&model);
  fanout.add(&counter);
  // Clockwise from (100, 110) around (110, 110) to (110, 120): 15.7 mm of arc.
  const double e = 15.708 * 0.2 * 0.45 / (kPi * 1.75 * 1.75 / 4.0);
  print(fanout, {"G28", "G90", "M83", "G1 Z0.2 F3000", "G1 X100 Y110", "G2 X110 Y120 I10 J0 E" + fixed(e) + " F1200"});
  CHECK(counter.extruding == 16);
  CHECK(counter.longest_mm <= 1.0);
  for (const double degrees : {175.0, 160.0, 135.0, 110.0, 95.0}) {
    const double angle = degrees * kPi / 180.0;
    INFO("at " << degrees << " degrees");
    CHECK(model.height_at(110.0 + 10.0 * std::cos(angle), 110.0 + 10.0 * std::sin(angle)) == Approx(0.2).margin(0.02));
  }
  CHECK(model.height_at(105.0, 115.0) == 0.0);  // the chord's midpoint, 2.9 mm inside the arc
  CHECK(model.statistics().extruded_volume_mm3 == Approx(e * kPi * 1.75 * 1.75 / 4.0).epsilon(1e-3));
}

TEST_CASE("M109/M190 S waits only while heating, R also while cooling", "[printer][firmware]") {
  VirtualFirmware firmware(VirtualFirmware::Options{});
  Host host(firmware);
  host.send_all({"M109 S60"});
  CHECK(firmware.hotend_c() >= 59.0);
  host.send_all({"M109 S40"});  // already above: no wait
  CHECK(firmware.hotend_c() > 55.0);
  host.send_all({"M109 R40"});  // waits for the cooling
  CHECK(firmware.hotend_c() == Approx(40.0).margin(1.0));
}

TEST_CASE("print defect specs are parsed and checked", "[printer][deposition][badarg]") {
  const auto defects = parse_print_defects(
      "skip:z=2.0-2.6,box=100/100/104/104; factor:factor=0.7,z=1-3 ;shift:z=3,dx=0.5,dy=0;blob:z=2.4,at=110/110,d=1,"
      "h=1;detach:z=4,box=90/90/130/130");
  REQUIRE(defects.size() == 5);
  CHECK(defects[0].type == PrintDefectType::kSkippedExtrusion);
  CHECK(defects[0].from_z_mm == 2.0);
  CHECK(defects[0].to_z_mm == 2.6);
  CHECK(defects[0].region_mm == std::array<double, 4>{100, 100, 104, 104});
  CHECK(defects[1].factor == 0.7);
  CHECK(defects[1].to_z_mm == 3.0);
  CHECK(defects[2].shift_mm == std::array<double, 2>{0.5, 0.0});
  CHECK(defects[2].to_z_mm == 1e9);
  CHECK(defects[3].centre_mm == std::array<double, 2>{110, 110});
  CHECK(defects[4].type == PrintDefectType::kDetachedPart);
  CHECK(parse_print_defects("").empty());
  using Catch::Contains;
  CHECK_THROWS_WITH(parse_print_defects("skip:z=1;melt:z=2"),
                    Contains("entry 2 \"melt:z=2\"") && Contains("unknown defect \"melt\""));
  CHECK_THROWS_WITH(parse_print_defects("factor:z=1"), Contains("factor needs factor=F"));
  CHECK_THROWS_WITH(parse_print_defects("skip:z=3-1"), Contains("z: the range's end is below its start"));
  CHECK_THROWS_WITH(parse_print_defects("skip:box=1/2/3"), Contains("box: expected 4 numbers"));
  CHECK_THROWS_WITH(parse_print_defects("skip:box=5/5/1/1"), Contains("min < max"));
  CHECK_THROWS_WITH(parse_print_defects("blob:z=1,at=1/x"), Contains("at: \"x\" is not a number"));
  CHECK_THROWS_WITH(parse_print_defects("shift:z=1,factor=2"), Contains("\"factor\" does not apply to shift"));
  CHECK_THROWS_WITH(parse_print_defects("shift:z=1,dz=2"), Contains("unknown field \"dz\""));
  CHECK_THROWS_WITH(parse_print_defects("detach:z=1"), Contains("detach needs z=A and box="));
  CHECK_THROWS_WITH(parse_print_defects("skip:z"), Contains("\"z\": expected key=value"));
  CHECK_THROWS_AS(parse_print_defects("factor:factor=-1"), layerscan::ConfigError);
}

TEST_CASE("deposition options come from the profile", "[printer][deposition][config]") {
  const auto profile = layerscan::load_config(std::string(LAYERSCAN_SOURCE_DIR) + "/configs/ender3-virtual.json");
  const DepositionOptions options = DepositionOptions::from_config(profile);
  CHECK(options.bed_size_mm == std::array<double, 2>{220.0, 220.0});
  CHECK(options.filament_diameter_mm == 1.75);
  CHECK(options.cell_mm == 0.1);
  CHECK(options.bead_width_mm == 0.45);
  const auto bad = layerscan::parse_config(R"({"virtual_printer": {"deposition": {"cell_mm": 0.5}}})", "bad.json");
  CHECK_THROWS_WITH(DepositionOptions::from_config(bad),
                    Catch::Contains("bad.json: virtual_printer.deposition.cell_mm"));
  DepositionOptions wrong;
  wrong.spread_factor = 0.5;
  CHECK_THROWS_WITH(DepositionModel(wrong), Catch::Contains("spread_factor"));
}

TEST_CASE("a tilted bed starts the field at its own height", "[printer][deposition]") {
  DepositionOptions options;
  options.bed_tilt_mm = {0.2, 0.0};
  const DepositionModel model(options);
  CHECK(model.height_at(110.0, 50.0) == Approx(0.0).margin(1e-3));
  CHECK(model.height_at(219.9, 50.0) == Approx(0.1).margin(1e-3));
  CHECK(model.height_at(-1.0, 50.0) == 0.0);  // off the bed
}

TEST_CASE("surface texture: the scanner sees a relief of the asked spread on the plastic, the truth stays flat",
          "[printer][deposition][texture]") {
  DepositionOptions options;
  options.surface_texture_mm = 0.05;
  DepositionModel model(options);
  print(model, square_gcode(10));
  std::vector<double> seen, again, bed;
  std::vector<double> truth;  // height_at locks the model: read before with_surface does
  for (double y = 101.0; y <= 119.0; y += 0.25) {
    for (double x = 101.0; x <= 119.0; x += 0.25) truth.push_back(model.height_at(x, y));
  }
  model.with_surface([&](const HeightField& surface) {
    std::size_t i = 0;
    for (double y = 101.0; y <= 119.0; y += 0.25) {
      for (double x = 101.0; x <= 119.0; x += 0.25) seen.push_back(surface.height_mm(x, y) - truth[i++]);
    }
    for (double x = 60.0; x <= 90.0; x += 0.5) bed.push_back(surface.height_mm(x, 60.0));
    for (double x = 101.0; x <= 119.0; x += 0.25) again.push_back(surface.height_mm(x, 110.0));
  });
  std::vector<double> sorted = seen;
  std::sort(sorted.begin(), sorted.end());
  const double median = sorted[sorted.size() / 2];
  for (double& value : sorted) value = std::abs(value - median);
  std::sort(sorted.begin(), sorted.end());
  const double spread = 1.4826 * sorted[sorted.size() / 2];
  CHECK(spread == Approx(0.05).margin(0.015));
  CHECK(std::abs(median) < 0.02);
  for (double height : bed) CHECK(height == 0.0);  // the bare bed is the reference's: smooth
  // The same relief every time it is looked at (every layer, print and run).
  model.with_surface([&](const HeightField& surface) {
    for (std::size_t i = 0; i < again.size(); ++i) CHECK(surface.height_mm(101.0 + 0.25 * i, 110.0) == again[i]);
  });
  CHECK(model.height_at(110.0, 110.0) == Approx(2.0).margin(0.01));  // the truth the benchmarks compare with
}
