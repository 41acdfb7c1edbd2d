// The monitoring job end to end: the bundled part printed on the virtual printer (firmware behind a real pty,
// deposition, rendered scanner frames), scanned, compared with its STL, reported.
#include "layerscan/daemon/print_job.h"

#include <atomic>
#include <catch2/catch.hpp>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <set>
#include <sstream>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/sim/virtual_rig.h"
#include "layerscan/sim/virtual_stream_camera.h"
#include "stl_builder.h"
#include "temp_folder.h"

using namespace layerscan;
using namespace layerscan::daemon;
using namespace layerscan::sim;
using layerscan::testing::TempFolder;

namespace {

const std::filesystem::path kSource = LAYERSCAN_SOURCE_DIR;
const std::filesystem::path kDemoGcode = kSource / "daemon/demo/demo_step.gcode";
const std::filesystem::path kDemoModel = kSource / "daemon/demo/demo_step.stl";

ConfigNode virtual_profile() { return load_config(kSource / "configs/ender3-virtual.json"); }

PrintJobSettings demo_settings(const std::filesystem::path& out, std::vector<int> layers) {
  PrintJobSettings settings = PrintJobSettings::from_config(virtual_profile());
  settings.gcode_file = kDemoGcode;
  settings.model_file = kDemoModel;
  settings.out_folder = out;
  gcode::ScanSchedule schedule;
  schedule.every_n_layers = 0;
  schedule.include_last = false;
  schedule.layers = std::move(layers);
  settings.injection.plan.schedule = schedule;
  // The study's stop-and-go steps (what the host paths run); the "[sweep]" tests ask for sweeps.
  settings.injection.plan.method = gcode::ScanMethod::kStepped;
  return settings;
}

VirtualRigOptions fast_rig(const std::string& defects = {}) {
  VirtualRigOptions options;
  options.defects = sim::parse_print_defects(defects);
  options.speedup = 2000.0;
  return options;
}

// A camera that fails while a window of captures is under way (a USB camera unplugged and plugged back in).
class FlakyCamera : public printer::Camera {
 public:
  FlakyCamera(printer::Camera& inner, std::uint64_t first_failure, std::uint64_t last_failure)
      : inner_(inner), first_(first_failure), last_(last_failure) {}
  printer::Snapshot capture() override {
    ++count_;
    if (count_ >= first_ && count_ <= last_) throw CameraError("v4l2:/dev/video0: select() timeout");
    return inner_.capture();
  }
  std::string describe() const override { return "flaky " + inner_.describe(); }

 private:
  printer::Camera& inner_;
  std::uint64_t first_, last_, count_ = 0;
};

nlohmann::json read_json(const std::filesystem::path& path) { return nlohmann::json::parse(read_file(path)); }

// A printer whose coordinates moved where the job cannot see it (as G92 or M206 from a host macro would move
// them): while `moved`, its M114 answers read X `by_mm` higher. In Marlin, M114 reports the logical position
// (gcode/host/M114.cpp, report_current_position -> LOGICAL_X_POSITION, native position plus the workspace offset
// that G92 and M206 set: gcode/geometry/G92.cpp, M206_M428.cpp), so such an offset shifts every reading by the same
// amount. The virtual firmware applies every offset the file sets, as the job does, so only a port between them can
// make the two disagree.
class MovedOriginPort : public printer::SerialPort {
 public:
  MovedOriginPort(printer::SerialPort& inner, double by_mm) : inner_(inner), by_mm_(by_mm) {}
  std::string read(std::size_t max_bytes, std::chrono::milliseconds timeout) override {
    pending_ += inner_.read(max_bytes, timeout);
    const std::size_t end = pending_.rfind('\n');
    if (end == std::string::npos) return {};
    std::string lines = pending_.substr(0, end + 1);
    pending_.erase(0, end + 1);
    if (!moved) return lines;
    std::string out;
    for (std::size_t start = 0; start < lines.size();) {
      const std::size_t stop = lines.find('\n', start);
      std::string line = lines.substr(start, stop - start + 1);
      if (line.rfind("X:", 0) == 0 && line.find(" Count ") != std::string::npos) {
        const std::size_t value_end = line.find(' ');
        line =
            "X:" + gcode::format_fixed(std::stod(line.substr(2, value_end - 2)) + by_mm_, 2) + line.substr(value_end);
      }
      out += line;
      start = stop + 1;
    }
    return out;
  }
  void write(std::string_view bytes) override { inner_.write(bytes); }
  void close() override { inner_.close(); }
  const std::string& name() const override { return inner_.name(); }
  std::atomic<bool> moved{false};

 private:
  printer::SerialPort& inner_;
  double by_mm_;
  std::string pending_;
};

}  // namespace

TEST_CASE("print job: a clean print is scanned, matches its model and reports every scanned layer", "[job]") {
  TempFolder work;
  VirtualRigOptions rig_options = fast_rig();
  rig_options.capture_log = work / "captures.jsonl";
  VirtualRig rig(virtual_profile(), rig_options);
  PrintJob job(demo_settings(work / "job", {0, 9, 19}), {});
  // The model registers onto the G-code's first layers where slic3r put it (--print-center 110,110).
  CHECK(job.placement().x() == Approx(110.0).margin(0.2));
  CHECK(job.placement().y() == Approx(110.0).margin(0.2));
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  INFO(result.summary.message);
  REQUIRE(result.summary.state == "finished");
  CHECK(result.layers_scanned == 3);
  CHECK(result.defects == 0);
  for (const auto& line : result.defect_lines) WARN(line);

  const nlohmann::json report = read_json(work / "job/report.json");
  REQUIRE(report["layers"].size() == 3);
  double estimated_s = 0.0;
  for (const auto& layer : report["layers"]) {
    CHECK(layer["coverage"].get<double>() > 0.8);
    CHECK(layer["defects"].empty());
    // What the block costs a real Ender (the kinematic estimate): tens of seconds for 1 mm stop-and-go steps.
    CHECK(layer["estimated_scan_seconds"].get<double>() > 5.0);
    estimated_s += layer["estimated_scan_seconds"].get<double>();
  }
  CHECK(report["layer_estimated_scan_seconds"].get<double>() == Approx(estimated_s));
  CHECK(report["scan_overhead_s"].get<double>() > 0.0);
  CHECK(report["print_time_s"].get<double>() > report["scan_overhead_s"].get<double>());
  // Solid top surfaces (the finished base at 3.0 mm, the tower's top at 6.0 mm) read their height.
  const nlohmann::json last = read_json(work / "job/layers/0019/layer.json");
  CHECK(std::abs(last["median_deviation_mm"].get<double>()) <= 0.05);
  CHECK(last["median_abs_deviation_mm"].get<double>() <= 0.05);
  CHECK(last["surface_area_mm2"].get<double>() > 25.0);
  CHECK(last["surface_median_abs_deviation_mm"].get<double>() <= 0.05);
  CHECK(std::filesystem::exists(work / "job/reference.json"));
  CHECK(std::filesystem::exists(work / "job/report.html"));
  CHECK(std::filesystem::exists(work / "job/points.ply"));

  // On the printer's side (as tests/printer/scan_placement.py checks the host paths): every frame was taken
  // with the head at rest at its step's planned position, one frame per step, in the plan's order.
  std::vector<nlohmann::json> frames;
  std::ifstream captures(work / "captures.jsonl");
  for (std::string line; std::getline(captures, line);) frames.push_back(nlohmann::json::parse(line));
  std::size_t frame = 0;
  for (const HostScanBlock& block : job.host_blocks()) {
    for (const HostScanBlock::Step& step : block.steps) {
      INFO("layer " << block.layer << " step " << step.step);
      REQUIRE(frame < frames.size());
      CHECK_FALSE(frames[frame]["moving"].get<bool>());
      CHECK(frames[frame]["x"].get<double>() == Approx(step.position_mm.x()).margin(0.01));
      CHECK(frames[frame]["y"].get<double>() == Approx(step.position_mm.y()).margin(0.01));
      CHECK(frames[frame]["z"].get<double>() == Approx(step.position_mm.z()).margin(0.01));
      ++frame;
    }
  }
  CHECK(frame == frames.size());
}

TEST_CASE("print job: the host's scan blocks are the injected file's, to the marker's numbers", "[job][host]") {
  TempFolder work;
  PrintJob job(demo_settings(work / "job", {0, 9, 19}), {});
  // Read back from the injected output: between each block's markers, its commands and snapshot positions.
  std::vector<HostScanBlock> from_text;
  std::vector<std::string> pending;
  std::istringstream output(job.injection().output);
  const auto field = [](const std::string& line, const std::string& key) {
    const std::size_t at = line.find(" " + key + "=");
    REQUIRE(at != std::string::npos);
    return std::stod(line.substr(at + key.size() + 2));
  };
  for (std::string line; std::getline(output, line);) {
    if (line.rfind("@layerscan begin", 0) == 0) {
      from_text.emplace_back();
      pending.clear();
    } else if (line.rfind("@layerscan snapshot", 0) == 0) {
      HostScanBlock::Step step;
      step.commands = std::move(pending);
      pending.clear();
      step.step = static_cast<int>(field(line, "step"));
      step.position_mm = {field(line, "x"), field(line, "y"), field(line, "z")};
      from_text.back().steps.push_back(std::move(step));
    } else if (line.rfind("@layerscan end", 0) == 0) {
      from_text.back().finish = std::move(pending);
      pending.clear();
    } else if (!from_text.empty() && from_text.back().finish.empty()) {
      pending.push_back(line);
    }
  }
  const std::vector<HostScanBlock>& blocks = job.host_blocks();
  REQUIRE(blocks.size() == 4);  // the reference and layers 0, 9, 19
  REQUIRE(from_text.size() == blocks.size());
  for (std::size_t b = 0; b < blocks.size(); ++b) {
    INFO("block " << b << ", layer " << blocks[b].layer);
    CHECK(blocks[b].layer == job.injection().scans[b].layer);
    CHECK(blocks[b].before_line == job.injection().scans[b].before_line);
    CHECK(blocks[b].finish == from_text[b].finish);
    REQUIRE(blocks[b].steps.size() == from_text[b].steps.size());
    for (std::size_t i = 0; i < blocks[b].steps.size(); ++i) {
      const HostScanBlock::Step& step = blocks[b].steps[i];
      CHECK(step.step == from_text[b].steps[i].step);
      CHECK(step.commands == from_text[b].steps[i].commands);
      CHECK(step.position_mm == from_text[b].steps[i].position_mm);  // the same doubles, not just close
    }
  }
}

TEST_CASE("print job: a sweep without a streaming camera is scanned stepped, and the job says so", "[job][sweep]") {
  TempFolder work;
  VirtualRigOptions rig_options = fast_rig("skip:z=2.35-3.05,box=100/106/104/110");
  rig_options.serve_snapshots = true;  // an HTTP snapshot camera: it cannot stream
  VirtualRig rig(virtual_profile(), rig_options);
  REQUIRE_FALSE(rig.camera().streams());
  PrintJobSettings settings = demo_settings(work / "job", {6, 8});
  settings.injection.plan.method = gcode::ScanMethod::kSweep;
  PrintJob job(settings, {});
  for (const gcode::PlannedScan& scan : job.injection().scans) {
    INFO(scan.layer.label());
    CHECK(scan.block.method == gcode::ScanMethod::kSweep);
    REQUIRE(scan.fallback);
    CHECK(scan.fallback->method == gcode::ScanMethod::kStepped);
    CHECK_FALSE(scan.fallback->steps.empty());
  }
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  REQUIRE(result.summary.state == "finished");
  CHECK(result.sweeps_rerun_stepped == 3);  // the reference and both layers
  CHECK_THAT(result.summary.message, Catch::Contains("re-run stepped") && Catch::Contains("does not stream"));
  CHECK(result.layers_scanned == 2);
  // Scanned stepped, the layers are judged as ever: the missing corner is found on layer 8.
  const nlohmann::json report = read_json(work / "job/report.json");
  REQUIRE(report["layers"].size() == 2);
  for (const auto& layer : report["layers"]) {
    CHECK_THAT(layer["notes"].dump(), Catch::Contains("scanned stepped"));
    CHECK(layer["coverage"].get<double>() > 0.5);
  }
  CHECK(report["layers"][0]["defects"].empty());
  REQUIRE(report["layers"][1]["defects"].size() == 1);
  CHECK(report["layers"][1]["defects"][0]["type"] == "missing_material");
}

// The acceptance of issue 17's sweep geometry: with a first-move delay the scanner does not know (Marlin's is
// 100 ms; here 20 and 120 ms) and +-2 ms of timestamp jitter, the swept surface of the demo part reads what the
// stepped scan reads on its solid surfaces. The print runs at 2000x, the passes at 2x: the virtual printer's
// timing is only as fine as its thread's wake-ups, and on a loaded machine (the suite runs two tests at once) a
// few milliseconds late is, at the profile's stream_speedup of 10, enough to fail a pass's timing check.
TEST_CASE("print job: a swept layer reads the stepped scan's heights on solid surfaces", "[job][sweep]") {
  TempFolder work;
  const std::vector<int> layers{9, 19};  // the base's top (z 3.0) and the tower's (z 6.0)
  VirtualRig stepped_rig(virtual_profile(), fast_rig());
  PrintJob stepped(demo_settings(work / "stepped", layers), {});
  JobControl control;
  REQUIRE(stepped.run(stepped_rig.port(), stepped_rig.camera(), control).summary.state == "finished");
  for (double delay_ms : {20.0, 120.0}) {
    INFO("first-move delay " << delay_ms << " ms");
    VirtualRigOptions options = fast_rig();
    options.first_move_delay_ms = delay_ms;
    VirtualStreamOptions stream = VirtualStreamOptions::from_config(virtual_profile());
    stream.timestamp_jitter_ms = 2.0;
    stream.speedup = 2.0;
    options.stream = stream;
    VirtualRig rig(virtual_profile(), options);
    const std::string name = "sweep" + std::to_string(static_cast<int>(delay_ms));
    PrintJobSettings settings = demo_settings(work / name, layers);
    settings.injection.plan.method = gcode::ScanMethod::kSweep;
    settings.printer_time_scale = rig.sweep_speedup();
    // The geometry is the question here, not the check: at this 2x stream clock the default 5 ms would refuse a
    // pass for 2.5 ms of the test machine's own latency (a loaded CI host has more), and re-run it stepped.
    settings.injection.plan.sweep.delay_tolerance_s = 0.02;
    PrintJob job(settings, {});
    const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
    INFO(result.summary.message);
    REQUIRE(result.summary.state == "finished");
    CHECK(result.sweeps_rerun_stepped == 0);
    // Not asserted: no defect. At 1 mm spacing the profiles fall at another phase against the part's edges on
    // every layer, and the edge checks, tuned on the stepped scan's fixed grid, sometimes flag them (issue 17's
    // note, bench/README.md "Continuous sweeps").
    for (const char* layer : {"0009", "0019"}) {
      INFO("layer " << layer);
      const nlohmann::json record = read_json(work / name / "layers" / layer / "layer.json");
      CHECK_THAT(record["notes"].dump(), Catch::Contains("sweep pass 0"));
      const cv::Mat1f swept =
          cv::imread((work / name / "layers" / layer / "measured.tiff").string(), cv::IMREAD_UNCHANGED);
      const cv::Mat1f steps =
          cv::imread((work / "stepped/layers" / layer / "measured.tiff").string(), cv::IMREAD_UNCHANGED);
      REQUIRE(swept.size() == steps.size());
      // Solid surfaces: cells whose 5 x 5 neighbourhood in the stepped map is measured and flat (edges excluded).
      std::vector<float> differences;
      for (int row = 2; row + 2 < steps.rows; ++row) {
        for (int column = 2; column + 2 < steps.cols; ++column) {
          float low = 1e9f, high = -1e9f;
          for (int dr = -2; dr <= 2; ++dr) {
            for (int dc = -2; dc <= 2; ++dc) {
              const float h = steps(row + dr, column + dc);
              low = std::isfinite(h) ? std::min(low, h) : -1e9f;  // an unmeasured neighbour: not a solid surface
              high = std::max(high, h);
            }
          }
          if (!(high - low < 0.05f) || low < 1.0f || !std::isfinite(swept(row, column))) continue;
          differences.push_back(std::abs(swept(row, column) - steps(row, column)));
        }
      }
      REQUIRE(differences.size() > 100);
      std::sort(differences.begin(), differences.end());
      CHECK(differences[differences.size() / 2] <= 0.01);
      CHECK(differences[differences.size() * 9 / 10] <=
            0.05);  // bead ridges sampled at other places: 95 % are within 0.06
    }
  }
}

TEST_CASE("print job: a sweep whose timing check fails is scanned stepped instead", "[job][sweep]") {
  TempFolder work;
  VirtualRig rig(virtual_profile(), fast_rig());  // Marlin's 100 ms first-move delay
  PrintJobSettings settings = demo_settings(work / "job", {9});
  settings.injection.plan.method = gcode::ScanMethod::kSweep;
  settings.injection.plan.sweep.max_motion_delay_s = 0.01;  // shorter than the firmware's delay: every pass fails
  settings.printer_time_scale = rig.sweep_speedup();
  PrintJob job(settings, {});
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  REQUIRE(result.summary.state == "finished");
  CHECK(result.sweeps_rerun_stepped == 2);  // the reference and layer 9
  CHECK(result.layers_scanned == 1);
  CHECK(result.defects == 0);
  const nlohmann::json record = read_json(work / "job/layers/0009/layer.json");
  CHECK_THAT(record["notes"].dump(), Catch::Contains("scanned stepped") && Catch::Contains("longer than its motion"));
  CHECK(record["coverage"].get<double>() > 0.8);
}

TEST_CASE("print job: with sweeps a defect stops the print at the end of a later pass", "[job][sweep]") {
  TempFolder work;
  VirtualRig rig(virtual_profile(), fast_rig("skip:z=2.35-3.05,box=100/106/104/110"));
  PrintJobSettings settings = demo_settings(work / "job", {6, 7, 8, 9, 10, 11, 12, 13, 14});
  settings.injection.plan.method = gcode::ScanMethod::kSweep;
  settings.printer_time_scale = rig.sweep_speedup();
  settings.on_defect = OnDefect::kStop;
  PrintJob job(settings, {});
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  INFO(result.summary.message);
  // Found on layer 8 at the latest; the layer's result arrives while the print goes on, so the stop takes
  // effect at the end of a pass a scan or two later, never at the end of the print.
  CHECK(result.summary.state == "stopped");
  CHECK_THAT(result.summary.message, Catch::Contains("stopped on a defect"));
  CHECK(result.defects >= 1);
  CHECK(result.layers_scanned <= 6);
}

// Issue 18: a file that moves its origin with G92 X.. Y.. part-way (some start and layer scripts do) had every
// later scan refused, M114's logical position compared with the plan's bed position, and ended "0 defects".
// The demo part with its origin moved by (10, 5) mm from layer 7 on, its later coordinates rewritten so that the
// part is printed where it was: every scheduled layer is scanned, at the right place on the bed.
TEST_CASE("print job: a file that moves its origin with G92 mid-print is scanned on every scheduled layer",
          "[job][g92]") {
  TempFolder work;
  std::istringstream demo(read_file(kDemoGcode));
  std::ostringstream moved;
  int layer_changes = 0;
  double x = 0.0, y = 0.0;  // the last logical X and Y
  const auto shift = [](const std::string& line, char axis, double by, double& last) {
    const std::size_t at = line.find(std::string(" ") + axis);
    if (at == std::string::npos) return line;
    std::size_t end = at + 2;
    while (end < line.size() && line[end] != ' ' && line[end] != ';') ++end;
    last = std::stod(line.substr(at + 2, end - at - 2));
    return line.substr(0, at + 2) + gcode::format_fixed(last - by, 3) + line.substr(end);
  };
  for (std::string line; std::getline(demo, line);) {
    if (line == ";LAYER_CHANGE" && ++layer_changes == 8) {
      moved << line << "\nG92 X" << gcode::format_fixed(x - 10.0, 3) << " Y" << gcode::format_fixed(y - 5.0, 3)
            << " ; the origin moves: logical = machine - (10, 5)\n";
      continue;
    }
    const bool move = line.rfind("G1 ", 0) == 0 || line.rfind("G0 ", 0) == 0;
    if (move && layer_changes >= 8) {
      double ignored = 0.0;
      line = shift(shift(line, 'X', 10.0, ignored), 'Y', 5.0, ignored);
    } else if (move) {
      line = shift(shift(line, 'X', 0.0, x), 'Y', 0.0, y);
    }
    moved << line << "\n";
  }
  REQUIRE(layer_changes == 20);
  write_file_atomically(work / "moved.gcode", moved.str());
  {
    // What a host (the OctoPrint bridge) is asked to reach is what its M114 will say: the bed position less the
    // offset; the marker keeps the bed position and states the offset.
    PrintJobSettings settings = demo_settings(work / "host", {9});
    settings.gcode_file = work / "moved.gcode";
    PrintJob job(settings, {});
    const HostScanBlock& block = job.host_blocks().back();
    CHECK(block.coordinate_offset_mm.x() == Approx(10.0).margin(0.001));
    CHECK(block.coordinate_offset_mm.y() == Approx(5.0).margin(0.001));
    const gcode::PlannedScan& planned = job.injection().scans.back();
    CHECK(block.steps.front().position_mm.x() == Approx(planned.block.steps.front().nozzle_mm[0] - 10.0).margin(0.002));
    CHECK(block.steps.front().position_mm.y() == Approx(planned.block.steps.front().nozzle_mm[1] - 5.0).margin(0.002));
    CHECK_THAT(job.injection().output, Catch::Contains(" offset_x=10"));
  }

  for (const gcode::ScanMethod method : {gcode::ScanMethod::kStepped, gcode::ScanMethod::kSweep}) {
    const bool sweep = method == gcode::ScanMethod::kSweep;
    INFO((sweep ? "sweep" : "stepped"));
    VirtualRig rig(virtual_profile(), fast_rig());
    PrintJobSettings settings = demo_settings(work / (sweep ? "sweep" : "stepped"), {4, 9, 14});
    settings.gcode_file = work / "moved.gcode";
    settings.injection.plan.method = method;
    settings.printer_time_scale = rig.sweep_speedup();
    settings.injection.plan.sweep.delay_tolerance_s = 0.02;  // the position is the question, not the timing
    PrintJob job(settings, {});
    JobControl control;
    const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
    INFO(result.summary.message);
    REQUIRE(result.summary.state == "finished");
    CHECK(result.layers_scanned == 3);
    CHECK(result.defects == 0);
    for (const char* layer : {"0009", "0014"}) {
      INFO("layer " << layer);
      const nlohmann::json record = read_json(work / (sweep ? "sweep" : "stepped") / "layers" / layer / "layer.json");
      CHECK_THAT(record["notes"].dump(), !Catch::Contains("not at the planned"));
      // Triangulated at the head's bed position: the part's surfaces read their heights where the model has them.
      CHECK(record["coverage"].get<double>() > 0.8);
      CHECK(std::abs(record["median_deviation_mm"].get<double>()) <= 0.05);
    }
  }
}

TEST_CASE("print job: scans refused twice in a row for one offset are a position error, acted on as a defect",
          "[job][position]") {
  TempFolder work;
  struct Outcome {
    PrintJobResult result;
    nlohmann::json report;
  };
  // The origin moves by 3 mm in X after the scan of layer 4 and (when `back_at` >= 0) is right again after the
  // scan of layer `back_at`.
  const auto print = [&](const std::string& name, OnDefect on_defect, int back_at) {
    VirtualRig rig(virtual_profile(), fast_rig());
    MovedOriginPort port(rig.port(), 3.0);
    PrintJobSettings settings = demo_settings(work / name, {4, 9, 14, 17});
    settings.on_defect = on_defect;
    PrintJobHooks hooks;
    hooks.scan_taken = [&](const ScanLayer& layer) {
      if (layer.is_reference()) return;
      if (layer.index() == 4) port.moved = true;
      if (layer.index() == back_at) port.moved = false;
    };
    PrintJob job(settings, hooks);
    JobControl control;
    Outcome outcome{job.run(port, rig.camera(), control), {}};
    outcome.report = read_json(settings.out_folder / "report.json");
    return outcome;
  };

  const Outcome reported = print("continue", OnDefect::kContinue, -1);
  INFO(reported.result.summary.message);
  CHECK(reported.result.state == JobState::kFinished);
  CHECK(reported.result.layers_scanned == 1);
  REQUIRE(reported.result.summary.alerts.size() == 1);  // once per offset, not per refused scan
  const std::string& alert = reported.result.summary.alerts[0];
  CHECK_THAT(alert, Catch::StartsWith("position error: at every step of the scans of layer 9 and layer 14"));
  CHECK_THAT(alert, Catch::Contains("(+3.00, +0.00, +0.00) mm off the plan"));
  CHECK(reported.report["alerts"] == nlohmann::json::array({alert}));
  REQUIRE(reported.result.unscanned.size() == 1);
  CHECK(reported.result.unscanned[0].layers.size() == 3);

  // on_defect stop: the print stops at the block that confirmed it, before the next layer is printed.
  const Outcome stopped = print("stop", OnDefect::kStop, -1);
  CHECK(stopped.result.state == JobState::kStopped);
  CHECK(stopped.result.summary.message == "stopped on a position error");
  CHECK(stopped.result.summary.layers_printed == 15);

  // Off for one scan only, then right again: refused, reported as unscanned, but no position error.
  const Outcome once = print("once", OnDefect::kStop, 9);
  CHECK(once.result.state == JobState::kFinished);
  CHECK(once.result.summary.alerts.empty());
  CHECK(once.result.layers_scanned == 3);
}

TEST_CASE("print job: missing material is flagged where and when it happens", "[job]") {
  TempFolder work;
  // The base's three top solid layers (z 2.4 .. 3.0) are left out over 4 x 4 mm at x 100..104, y 106..110.
  VirtualRig rig(virtual_profile(), fast_rig("skip:z=2.35-3.05,box=100/106/104/110"));
  PrintJob job(demo_settings(work / "job", {6, 7, 8, 9, 10}), {});
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  REQUIRE(result.summary.state == "finished");
  const nlohmann::json report = read_json(work / "job/report.json");
  std::map<int, int> found;
  for (const auto& layer : report["layers"]) {
    for (const auto& defect : layer["defects"]) {
      const auto box = defect["bbox_mm"];
      const double cx = (box[0].get<double>() + box[2].get<double>()) / 2;
      const double cy = (box[1].get<double>() + box[3].get<double>()) / 2;
      INFO("layer " << layer["index"] << " " << defect.dump());
      CHECK(defect["type"] == "missing_material");
      CHECK(cx == Approx(102.0).margin(1.5));
      CHECK(cy == Approx(108.0).margin(1.5));
      CHECK(defect["area_mm2"].get<double>() > 4.0);
      ++found[layer["index"].get<int>()];
    }
  }
  CHECK(found.count(6) == 0);  // before the defect
  // Layer 7 (z 2.4) is the first left out: 0.3 mm deep, under the 0.4 mm threshold. By layer 8 it is 0.6 mm
  // deep and must be flagged (a delay of at most one layer), and it stays flagged while it is open.
  CHECK(found.count(8) == 1);
  CHECK(found.count(9) == 1);
}

namespace {

// The layers of a job's report on which a missing_material defect was reported; every defect must be missing
// material within 3 mm of `at`.
std::set<int> layers_with_missing_material(const std::filesystem::path& report_file, const Eigen::Vector2d& at) {
  const nlohmann::json report = read_json(report_file);
  std::set<int> found;
  for (const auto& layer : report["layers"]) {
    for (const auto& defect : layer["defects"]) {
      INFO("layer " << layer["index"] << " " << defect.dump());
      CHECK(defect["type"] == "missing_material");
      CHECK(defect["centroid_mm"][0].get<double>() == Approx(at.x()).margin(3.0));
      CHECK(defect["centroid_mm"][1].get<double>() == Approx(at.y()).margin(3.0));
      found.insert(layer["index"].get<int>());
    }
  }
  return found;
}

}  // namespace

TEST_CASE("print job: a clog in the middle of a print (walls and sparse infill) is flagged, with or without the STL",
          "[job][clog]") {
  TempFolder work;
  // Nothing laid over a 7 x 7 mm corner of the demo's tower, both walls and the sparse infill there, for layers
  // 11..14 (z 3.6 .. 4.5): 0.3 mm deep after layer 11, 0.6 mm after layer 12.
  for (const bool with_model : {true, false}) {
    INFO((with_model ? "with the STL" : "against the toolpaths"));
    VirtualRig rig(virtual_profile(), fast_rig("skip:z=3.35-4.55,box=118/113/125/120"));
    PrintJobSettings settings = demo_settings(work / (with_model ? "model" : "toolpaths"), {10, 12, 13});
    if (!with_model) settings.model_file.clear();
    PrintJob job(settings, {});
    JobControl control;
    REQUIRE(job.run(rig.port(), rig.camera(), control).summary.state == "finished");
    const std::set<int> found = layers_with_missing_material(settings.out_folder / "report.json", {121.5, 116.5});
    CHECK(found == std::set<int>{12, 13});
  }

  // The case of the issue: the shared 25 mm box (PrusaSlicer, 0.15 mm layers, 2 walls and sparse infill at
  // mid-height), nothing laid over a 6.5 x 6.5 mm patch across its left wall for 7 layers from z 12.6; the STL not
  // uploaded. Only the thin-material judgement sees it: walls and infill lines are too narrow to judge cell by cell.
  const std::filesystem::path box = layerscan::testing::shared_data_dir() / "gcode/box_prusa_relE_zhop.gcode";
  if (!std::filesystem::is_regular_file(box)) {
    WARN("skipped: the shared box_prusa_relE_zhop.gcode is absent");
    return;
  }
  for (const bool judged_thin : {true, false}) {
    INFO((judged_thin ? "thin material judged" : "thin material not judged"));
    VirtualRig rig(virtual_profile(), fast_rig("skip:z=12.590-13.610,box=96.72/106.75/103.22/113.25"));
    PrintJobSettings settings = demo_settings(work / (judged_thin ? "box" : "box-unjudged"), {61, 64, 65, 66});
    settings.gcode_file = box;
    settings.model_file.clear();
    if (!judged_thin) settings.defects.min_thin_area_mm2 = 10000;
    PrintJob job(settings, {});
    JobControl control;
    REQUIRE(job.run(rig.port(), rig.camera(), control).summary.state == "finished");
    const std::set<int> found = layers_with_missing_material(settings.out_folder / "report.json", {99.6, 110.0});
    CHECK(found.count(61) == 0);
    // 0.45 mm deep from layer 63 on: flagged within 3 layers of that.
    CHECK(found.count(65) == (judged_thin ? 1 : 0));
    CHECK(found.count(66) == (judged_thin ? 1 : 0));
  }
}

TEST_CASE("print job: a whole top under-extruded reads low against the part's first solid layers", "[job]") {
  TempFolder work;
  // The base's three top solid layers (z 2.4 .. 3.0) at 70 % of their volume, all over the part: no dip against
  // the part's own median, but its top lower than its first layers' (layer 1, the baseline) read.
  VirtualRig rig(virtual_profile(), fast_rig("factor:factor=0.7,z=2.35-3.05,box=90/95/130/125"));
  PrintJob job(demo_settings(work / "job", {1, 8, 9}), {});
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  REQUIRE(result.summary.state == "finished");
  const nlohmann::json report = read_json(work / "job/report.json");
  std::map<int, std::vector<std::string>> types;
  for (const auto& layer : report["layers"]) {
    INFO("layer " << layer["index"] << ": " << layer.dump().substr(0, 400));
    for (const auto& defect : layer["defects"]) types[layer["index"].get<int>()].push_back(defect["type"]);
  }
  CHECK(types.count(1) == 0);
  REQUIRE(types.count(9) == 1);
  CHECK(types[9] == std::vector<std::string>{"under_extrusion"});
  // One defect over the base's solid top, 1 mm in from its outline (where the tower will stand is not judged).
  const nlohmann::json& dip = report["layers"][2]["defects"][0];
  CHECK(dip["area_mm2"].get<double>() > 200.0);
  CHECK(dip["bbox_mm"][0].get<double>() < 97.0);
  CHECK(dip["bbox_mm"][1].get<double>() < 102.0);
  CHECK(dip["bbox_mm"][3].get<double>() > 118.0);
  CHECK(dip["mean_deviation_mm"].get<double>() < -0.06);
}

TEST_CASE("print job: a camera failing mid-print leaves layers unscanned and the print finishes", "[job]") {
  TempFolder work;
  VirtualRig rig(virtual_profile(), fast_rig());
  PrintJob job(demo_settings(work / "job", {0, 1, 2}), {});
  const std::size_t steps = job.injection().scans.front().step_count;  // the reference scan's
  // Fail every capture of the second scan (layer 0) after the reference.
  const std::size_t layer0_steps = job.injection().scans[1].step_count;
  FlakyCamera camera(rig.camera(), steps + 1, steps + layer0_steps);
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), camera, control);
  REQUIRE(result.summary.state == "finished");
  CHECK(result.layers_unscanned == 1);
  CHECK(result.layers_scanned == 2);
  const nlohmann::json layer = read_json(work / "job/layers/0000/layer.json");
  CHECK_FALSE(layer["scanned"].get<bool>());
  CHECK_THAT(layer["unscanned_reason"].get<std::string>(), Catch::Contains("camera failed"));
  // Counted with its reason where people look: the job's result (the CLI summary), report.json and report.html.
  REQUIRE(result.unscanned.size() == 1);
  CHECK_THAT(result.unscanned.front().describe(), Catch::StartsWith("layer 0: ") && Catch::Contains("camera failed"));
  const nlohmann::json report = read_json(work / "job/report.json");
  REQUIRE(report["unscanned"].size() == 1);
  CHECK(report["unscanned"][0]["layers"] == nlohmann::json::array({0}));
  CHECK_THAT(report["unscanned"][0]["reason"].get<std::string>(), Catch::Contains("camera failed"));
  CHECK_THAT(read_file(work / "job/report.html"), Catch::Contains("<th>not scanned</th><td>layer 0: "));
  // The print itself went on to the end: the firmware executed the end code.
  const auto executed = rig.printer().executed();
  CHECK(std::any_of(executed.begin(), executed.end(), [](const auto& command) { return command.command == "M84"; }));
}

TEST_CASE("print job: a stop request ends the print safely and keeps the layers done so far", "[job]") {
  TempFolder work;
  VirtualRig rig(virtual_profile(), fast_rig());
  JobControl control;
  PrintJobHooks hooks;
  hooks.layer_done = [&](const inspect::LayerResult& layer) {
    if (layer.id == ScanLayer::layer(1)) control.stop = true;  // as Ctrl-C would, from another thread
  };
  PrintJob job(demo_settings(work / "job", {0, 1, 2, 3, 4, 5, 6, 7}), hooks);
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  CHECK(result.summary.state == "stopped");
  CHECK(result.layers_scanned >= 2);
  CHECK(result.layers_scanned < 8);
  CHECK(std::filesystem::exists(work / "job/layers/0001/layer.json"));
  const nlohmann::json report = read_json(work / "job/report.json");
  CHECK(report["state"] == "stopped");
  // Left safe: the hot end and the bed were switched off after the last printed move, and nothing moved after.
  const auto executed = rig.printer().executed();
  bool hotend_off = false;
  for (const auto& command : executed) hotend_off |= command.command == "M104 S0";
  CHECK(hotend_off);
  CHECK(std::none_of(executed.begin(), executed.end(), [](const auto& command) { return command.command == "M84"; }));
}

TEST_CASE("print job: a model that does not match the G-code, and broken STL files, are refused up front",
          "[job][badarg]") {
  TempFolder work;
  PrintJobSettings settings = demo_settings(work / "job", {0});
  // A 10 mm cube is not the 30 x 20 x 6 mm part the G-code prints.
  write_file_atomically(work / "cube.stl", testing::ascii_stl(testing::box_facets({0, 0, 0}, {10, 10, 10})));
  settings.model_file = work / "cube.stl";
  CHECK_THROWS_WITH(PrintJob(settings, {}), Catch::Contains("model does not match the G-code"));
  // CRLF ASCII is fine (the same part), empty and non-STL files name the file.
  std::string crlf = read_file(kDemoModel);
  std::string converted;
  for (char c : crlf) {
    if (c == '\n') converted += '\r';
    converted += c;
  }
  write_file_atomically(work / "crlf.stl", converted);
  settings.model_file = work / "crlf.stl";
  CHECK_NOTHROW(PrintJob(settings, {}));
  write_file_atomically(work / "empty.stl", "");
  settings.model_file = work / "empty.stl";
  CHECK_THROWS_WITH(PrintJob(settings, {}), Catch::Contains("empty.stl"));
  write_file_atomically(work / "notes.stl", "these are not triangles\n");
  settings.model_file = work / "notes.stl";
  CHECK_THROWS_WITH(PrintJob(settings, {}), Catch::Contains("notes.stl"));
  // Nothing was written for refused jobs.
  CHECK_FALSE(std::filesystem::exists(work / "job"));
}

TEST_CASE("print job: prints complete under the link faults of the printer-link soak", "[job][faults]") {
  TempFolder work;
  VirtualRigOptions options = fast_rig();
  options.faults = "corrupt_in=0.01,corrupt_out=0.01,drop_ok=0.01,dup_ok=0.005,resend_without_ok=0.5,busy_storm=0.002";
  options.seed = 11;
  VirtualRig rig(virtual_profile(), options);
  PrintJobSettings settings = demo_settings(work / "job", {0, 5});
  settings.client = fast_faulty_link_options();
  PrintJob job(settings, {});
  JobControl control;
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  INFO(result.summary.message);
  REQUIRE(result.summary.state == "finished");
  CHECK(result.layers_scanned == 2);
  CHECK(result.defects == 0);
  const auto statistics = rig.printer().statistics();
  CHECK(statistics.received_lines_corrupted > 0);
  CHECK(statistics.oks_dropped > 0);
}

TEST_CASE("print job: a cancel during heat-up ends the wait at once (M108), temperatures are reported meanwhile",
          "[job][cancel]") {
  TempFolder work;
  VirtualRigOptions options = fast_rig();
  options.speedup = 20.0;  // the demo's M109 S200 from room temperature: about 60 simulated s, 3 s of real time
  VirtualRig rig(virtual_profile(), options);
  JobControl control;
  PrintJobHooks hooks;
  std::vector<printer::TemperatureReading> first_report;  // the first report that shows the hot end heating
  hooks.temperatures = [&](const std::vector<printer::TemperatureReading>& readings) {
    for (const auto& reading : readings) {
      if (reading.sensor == "T" && reading.target_c.value_or(0.0) > 0.0 && first_report.empty()) {
        first_report = readings;
        control.stop = true;  // cancel as soon as the job shows it heating
      }
    }
  };
  PrintJob job(demo_settings(work / "job", {0}), hooks);
  const PrintJobResult result = job.run(rig.port(), rig.camera(), control);
  CHECK(result.summary.state == "stopped");
  // The temperatures reached the job during the wait: the hot end far from its target.
  REQUIRE_FALSE(first_report.empty());
  CHECK(first_report[0].current_c < 150.0);
  CHECK(first_report[0].target_c == 200.0);
  // What the firmware did: M108 arrived during the M109 and ended it, then the safe stop ran.
  const auto executed = rig.printer().executed();
  const auto heating = std::find_if(executed.begin(), executed.end(),
                                    [](const auto& command) { return command.command == "M109 S200"; });
  REQUIRE(heating != executed.end());
  REQUIRE(heating + 1 != executed.end());
  const double wait_started_s = heating->time_s;
  const double wait_ended_s = (heating + 1)->time_s;  // the next command starts when the wait is over
  const auto emergency = rig.printer().emergency_commands();
  REQUIRE_FALSE(emergency.empty());
  CHECK(emergency.front().command == "M108");
  CHECK(emergency.front().time_s >= wait_started_s);
  CHECK(emergency.front().time_s <= wait_ended_s);
  CHECK(rig.printer().statistics().heating_waits_broken == 1);
  CHECK(wait_ended_s - wait_started_s < 30.0);  // heating to the target would take about 60 s
  bool hotend_off = false;
  for (auto command = heating + 1; command != executed.end(); ++command) {
    hotend_off |= command->command == "M104 S0";
    const bool extrudes =
        command->command.find(" E") != std::string::npos && command->command.find("E-") == std::string::npos;
    CHECK_FALSE(extrudes);  // nothing printed after the cancel (a retraction is fine)
  }
  CHECK(hotend_off);
  // The job ended shortly after the wait was broken: the safe stop, not the heat-up, is what remained.
  CHECK(executed.back().time_s - wait_started_s < 30.0);
}
