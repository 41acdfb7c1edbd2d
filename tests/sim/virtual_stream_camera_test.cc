// The streaming virtual camera over a real pass: the rig's firmware behind its pty, driven by the MarlinClient, the
// camera streaming across a constant-velocity G1, and the frames checked against an independent trapezoid.
#include "layerscan/sim/virtual_stream_camera.h"

#include <catch2/catch.hpp>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <thread>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/sim/virtual_rig.h"
#include "temp_folder.h"

using namespace layerscan;
using namespace layerscan::sim;
using namespace std::chrono_literals;
using layerscan::testing::TempFolder;

namespace {

ConfigNode virtual_profile() { return load_config(std::string(LAYERSCAN_SOURCE_DIR) + "/configs/ender3-virtual.json"); }

// Distance along a rest-to-rest trapezoid t seconds after its start (written apart from position_at on purpose).
double trapezoid_mm(double length_mm, double speed_mm_s, double acceleration_mm_s2, double t_s) {
  const double ramp_s = speed_mm_s / acceleration_mm_s2;
  const double total_s = length_mm / speed_mm_s + ramp_s;
  if (t_s <= 0.0) return 0.0;
  if (t_s >= total_s) return length_mm;
  if (t_s < ramp_s) return acceleration_mm_s2 * t_s * t_s / 2.0;
  if (t_s > total_s - ramp_s) return length_mm - acceleration_mm_s2 * (total_s - t_s) * (total_s - t_s) / 2.0;
  return speed_mm_s * ramp_s / 2.0 + speed_mm_s * (t_s - ramp_s);
}

std::vector<nlohmann::json> read_lines(const std::filesystem::path& path) {
  std::vector<nlohmann::json> lines;
  std::ifstream in(path);
  for (std::string line; std::getline(in, line);) {
    if (!line.empty()) lines.push_back(nlohmann::json::parse(line));
  }
  return lines;
}

}  // namespace

TEST_CASE("stream camera options come from the profile's virtual_printer.scanner", "[sim][stream][config]") {
  const VirtualStreamOptions defaults = VirtualStreamOptions::from_config(virtual_profile());
  CHECK(defaults.frame_rate_hz == 30.0);
  CHECK(defaults.exposure_ms == 3.0);  // configs/ender3-virtual.json: as the scan plan's sweep.exposure_ms
  CHECK(defaults.timestamp_jitter_ms == 0.0);
  CHECK(defaults.drop_rate == 0.0);
  const auto profile = parse_config(
      R"({"virtual_printer": {"scanner": {"frame_rate_hz": 60, "exposure_ms": 4, "timestamp_jitter_ms": 1.5,
          "drop_rate": 0.05}}})",
      "stream.json");
  const VirtualStreamOptions options = VirtualStreamOptions::from_config(profile);
  CHECK(options.frame_rate_hz == 60.0);
  CHECK(options.exposure_ms == 4.0);
  CHECK(options.timestamp_jitter_ms == 1.5);
  CHECK(options.drop_rate == 0.05);
  CHECK_THROWS_WITH(VirtualStreamOptions::from_config(
                        parse_config(R"({"virtual_printer": {"scanner": {"drop_rate": 2}}})", "a.json")),
                    Catch::Contains("a.json: virtual_printer.scanner.drop_rate"));
  CHECK_THROWS_WITH(VirtualStreamOptions::from_config(parse_config(
                        R"({"virtual_printer": {"scanner": {"frame_rate_hz": 100, "exposure_ms": 20}}})", "b.json")),
                    Catch::Contains("b.json: virtual_printer.scanner: exposure_ms"));
}

TEST_CASE("the rig's virtual camera streams, its HTTP snapshot front does not", "[sim][stream]") {
  VirtualRigOptions options;
  options.speedup = 200.0;
  VirtualRig rig(virtual_profile(), options);
  CHECK(rig.camera().streams());
  CHECK(rig.camera().frame_rate_hz() == 30.0);
  CHECK(rig.camera().exposure_s() == Approx(0.003));  // the profile's virtual_printer.scanner.exposure_ms
  const printer::Snapshot snapshot = rig.camera().capture();
  CHECK(snapshot.origin == "virtual");
  CHECK(snapshot.image.cols == 640);
  CHECK_THROWS_AS(rig.camera().stop_stream(), CameraError);  // no stream started

  options.serve_snapshots = true;
  VirtualRig served(virtual_profile(), options);
  CHECK_FALSE(served.camera().streams());
  CHECK_THROWS_AS(served.camera().start_stream(), CameraError);
}

TEST_CASE("a stream across a G1 pass: frame count, timestamps and positions a host can recover", "[sim][stream]") {
  TempFolder work;
  VirtualRigOptions options;
  options.speedup = 20.0;
  options.capture_log = work / "captures.jsonl";
  options.first_move_delay_ms = 100.0;
  VirtualStreamOptions stream;
  stream.frame_rate_hz = 30.0;
  stream.exposure_ms = 8.0;
  stream.timestamp_jitter_ms = 2.0;
  stream.drop_rate = 0.1;
  stream.seed = 7;
  options.stream = stream;
  VirtualRig rig(virtual_profile(), options);
  const VirtualPrinterRunner& printer = rig.printer();

  printer::MarlinClient client(rig.port(), printer::MarlinClient::Options{});
  client.connect();
  client.wait_for(client.enqueue("G28"));
  client.wait_for(client.enqueue("G1 X20 Y100 Z5 F6000"));
  client.synchronize_motion();

  rig.camera().start_stream();
  const double stream_start_s = printer.sim_time_of(std::chrono::steady_clock::now());
  client.wait_for(client.enqueue("G1 X80 F1800"));  // 60 mm at 30 mm/s, 500 mm/s^2: 2.06 s
  const auto stopped_moving = client.synchronize_motion();
  REQUIRE(stopped_moving.x_mm == Approx(80.0));
  std::this_thread::sleep_for(10ms);  // 0.2 simulated seconds standing at the end
  const double stream_end_s = printer.sim_time_of(std::chrono::steady_clock::now());  // stop_stream() renders after
  const std::vector<printer::Snapshot> frames = rig.camera().stop_stream();
  const std::vector<StreamedFrame> truth = rig.stream_camera().last_stream();

  // When the firmware started the pass (its executed log) and, Marlin's delay later, the motion.
  const std::vector<ExecutedCommand> executed = printer.executed();
  const auto pass = std::find_if(executed.begin(), executed.end(),
                                 [](const ExecutedCommand& command) { return command.command == "G1 X80 F1800"; });
  REQUIRE(pass != executed.end());
  const double motion_start_s = pass->time_s + 0.1;
  INFO("stream " << stream_start_s << " .. " << stream_end_s << " s, pass planned at " << pass->time_s << " s");

  // Count: one frame per 1/30 s of the stream, minus the drops; sequence gaps are the drops.
  const double duration_s = stream_end_s - stream_start_s;
  REQUIRE(duration_s > 2.3);
  const std::size_t dropped = static_cast<std::size_t>(
      std::count_if(truth.begin(), truth.end(), [](const StreamedFrame& frame) { return frame.dropped; }));
  CHECK(static_cast<double>(truth.size()) >= std::floor(duration_s * 30.0) - 1.0);
  CHECK(static_cast<double>(truth.size()) <= std::ceil(duration_s * 30.0) + 2.0);
  CHECK(frames.size() == truth.size() - dropped);
  CHECK(dropped >= 1);  // 10 % of about 75 frames
  CHECK(dropped <= 25);
  REQUIRE(frames.size() >= 2);
  CHECK(frames.back().sequence - frames.front().sequence + 1 <= truth.size());

  // Timestamps: increasing, 1/30 s apart per sequence step in simulated time, within the jitter.
  for (std::size_t i = 1; i < frames.size(); ++i) {
    CHECK(frames[i].exposed_at > frames[i - 1].exposed_at);
    CHECK(frames[i].captured_at > frames[i].exposed_at);
    CHECK(frames[i].origin == "virtual stream");
    const double spacing_s = printer.sim_time_of(frames[i].exposed_at) - printer.sim_time_of(frames[i - 1].exposed_at);
    const double expected_s = static_cast<double>(frames[i].sequence - frames[i - 1].sequence) / 30.0;
    CHECK(std::abs(spacing_s - expected_s) <= 2 * 0.002 + 1e-6);
  }

  // Positions: what the camera rendered at (the capture log), against the trapezoid a host computes from the
  // G-code, the delay and each frame's timestamp: within speed x (jitter + a tick).
  const std::vector<nlohmann::json> log = read_lines(options.capture_log);
  REQUIRE(log.size() == frames.size());
  int before_motion = 0, during_delay = 0, cruising = 0, after_motion = 0;
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const double exposed_s = printer.sim_time_of(frames[i].exposed_at);
    const double middle_s = exposed_s + 0.004;
    const double expected_x = 20.0 + trapezoid_mm(60.0, 30.0, 500.0, middle_s - motion_start_s);
    INFO("frame " << frames[i].sequence << " at " << exposed_s << " s");
    CHECK(log[i]["x"].get<double>() == Approx(expected_x).margin(30.0 * (0.002 + 1e-3)));
    CHECK(log[i]["y"].get<double>() == Approx(100.0));
    CHECK(log[i]["z"].get<double>() == Approx(5.0));
    const bool moving = log[i]["moving"].get<bool>();
    if (middle_s < motion_start_s - 0.01) {
      ++before_motion;
      CHECK_FALSE(moving);
      CHECK(log[i]["x"].get<double>() == Approx(20.0));
    } else if (middle_s > motion_start_s + 0.1 && middle_s < motion_start_s + 1.96) {
      ++cruising;
      CHECK(moving);
    } else if (middle_s > motion_start_s + 2.07) {
      ++after_motion;
      CHECK_FALSE(moving);
      CHECK(log[i]["x"].get<double>() == Approx(80.0));
    }
  }
  // The delay is seen: in the 3 frame periods after the firmware took the G1 the head still stands (counted over
  // the dropped frames too, so that drops cannot hide it).
  for (const StreamedFrame& frame : truth) {
    const double middle_s = frame.exposure_start_s + 0.004;
    if (middle_s > pass->time_s && middle_s < motion_start_s - 0.01) {
      ++during_delay;
      CHECK(frame.head.x_mm == Approx(20.0));
      CHECK_FALSE(frame.moving);
    }
  }
  CHECK(during_delay >= 2);
  CHECK(before_motion >= 1);
  CHECK(cruising >= 40);  // 1.86 s of cruise at 30 Hz, minus drops
  CHECK(after_motion >= 3);
}
