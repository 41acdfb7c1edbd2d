// The virtual firmware's motion in time: the trapezoid of each planned move (position_at), Marlin's first-move
// delay, the bounded move history, and the runner's mapping between simulated time and the host's clock.
#include <catch2/catch.hpp>
#include <cmath>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/sim/virtual_printer.h"

using namespace layerscan::printer;
using namespace layerscan::sim;

namespace {

PlannedMove x_move(double length_mm, double cruise_mm_s, double acceleration_mm_s2) {
  PlannedMove move;
  move.from = AxesPosition{10.0, 20.0, 1.0, 0.0};
  move.to = AxesPosition{10.0 + length_mm, 20.0, 1.0, 2.0};
  move.cruise_speed_mm_s = cruise_mm_s;
  move.acceleration_mm_s2 = acceleration_mm_s2;
  move.start_s = 5.0;
  move.end_s = 5.0 + length_mm / cruise_mm_s + cruise_mm_s / acceleration_mm_s2;
  return move;
}

double speed_at(const PlannedMove& move, double t_s) {
  const double dt = 1e-6;
  return (position_at(move, t_s + dt).x_mm - position_at(move, t_s - dt).x_mm) / (2 * dt);
}

// The firmware driven in-process at 1 ms steps.
struct Firmware {
  explicit Firmware(VirtualFirmware::Options options = {}) : firmware(std::move(options)) {
    send("M110 N0");
    send("G28", 2.0);
  }
  void send(const std::string& command, double seconds = 0.0) {
    firmware.receive(frame_marlin_line(line++, command) + "\n");
    run(seconds);
  }
  void run(double seconds) {
    const double end = now + seconds;
    do {
      now = std::min(end, now + 0.001);
      firmware.advance(now);
    } while (now < end);
    firmware.take_output();
  }
  PlannedMove last_move() const {
    const auto moves = firmware.moves_between(0.0, 1e9);
    REQUIRE(!moves.empty());
    return moves.back();
  }

  VirtualFirmware firmware;
  long long line = 0;
  double now = 0.0;
};

}  // namespace

TEST_CASE("position_at follows a trapezoid: ramps, cruise, end points and symmetry", "[sim][stream]") {
  // 100 mm at 50 mm/s with 500 mm/s^2: 0.1 s ramps of 2.5 mm each, 1.9 s cruise.
  const PlannedMove move = x_move(100.0, 50.0, 500.0);
  REQUIRE(move.end_s - move.start_s == Approx(2.1));
  CHECK(position_at(move, move.start_s).x_mm == Approx(10.0));
  CHECK(position_at(move, move.end_s).x_mm == Approx(110.0));
  CHECK(position_at(move, 0.0).x_mm == 10.0);  // clamped before and after
  CHECK(position_at(move, 100.0).x_mm == 110.0);
  CHECK(position_at(move, move.start_s + 0.1).x_mm == Approx(12.5));  // end of the ramp: v^2 / 2a
  CHECK(position_at(move, move.start_s + 0.05).x_mm == Approx(10.625));
  CHECK(speed_at(move, move.start_s + 1.05) == Approx(50.0).epsilon(1e-6));  // midpoint: cruising
  CHECK(speed_at(move, move.start_s + 0.05) == Approx(25.0).epsilon(1e-6));  // half-way up the ramp
  // Symmetric: the distance left at end - t equals the distance done at start + t.
  for (double t : {0.01, 0.05, 0.1, 0.5, 1.0}) {
    CHECK(110.0 - position_at(move, move.end_s - t).x_mm == Approx(position_at(move, move.start_s + t).x_mm - 10.0));
  }
  // The other axes, E included, follow the same fraction of the path.
  const AxesPosition middle = position_at(move, move.start_s + 1.05);
  CHECK(middle.x_mm == Approx(60.0));
  CHECK(middle.e_mm == Approx(1.0));
  CHECK(middle.y_mm == 20.0);
}

TEST_CASE("position_at: a move too short for its feedrate is a triangle peaking mid-way", "[sim][stream]") {
  // 4 mm at 500 mm/s^2 peaks at sqrt(4 * 500) = 44.7 mm/s after 0.0894 s.
  const double peak = std::sqrt(4.0 * 500.0);
  const PlannedMove move = x_move(4.0, peak, 500.0);
  const double half = std::sqrt(4.0 / 500.0);
  CHECK(move.end_s - move.start_s == Approx(2 * half));
  CHECK(position_at(move, move.start_s + half).x_mm == Approx(12.0));
  CHECK(speed_at(move, move.start_s + half) == Approx(peak).epsilon(1e-4));
  CHECK(position_at(move, move.start_s + half / 2).x_mm - 10.0 == Approx(0.5));  // a t^2 / 2 = 1/4 of the half
  CHECK(14.0 - position_at(move, move.end_s - half / 2).x_mm == Approx(0.5));
  CHECK(position_at(move, move.end_s).x_mm == Approx(14.0));
}

TEST_CASE("the firmware's planned moves carry their trapezoid", "[sim][stream]") {
  VirtualFirmware::Options options;
  options.first_move_delay_s = 0.0;
  Firmware bench(options);
  bench.send("G1 X100 F3000", 3.0);  // 50 mm/s, the profile's 500 mm/s^2
  PlannedMove move = bench.last_move();
  CHECK(move.cruise_speed_mm_s == Approx(50.0));
  CHECK(move.acceleration_mm_s2 == Approx(500.0));
  CHECK(move.end_s - move.start_s == Approx(2.1));
  bench.send("G1 X102 F3000", 1.0);  // 2 mm cannot reach 50 mm/s: a triangle
  move = bench.last_move();
  CHECK(move.cruise_speed_mm_s == Approx(std::sqrt(2.0 * 500.0)));
  CHECK(position_at(move, move.end_s).x_mm == Approx(102.0));
}

TEST_CASE("a move into an idle planner starts Marlin's first-move delay later, one queued behind does not",
          "[sim][stream]") {
  VirtualFirmware::Options options;
  options.first_move_delay_s = 0.1;
  Firmware bench(options);
  const double sent_s = bench.now;
  bench.send("G1 X50 F3000");
  bench.send("G1 X60 F3000");
  const auto moves = bench.firmware.moves_between(sent_s, 1e9);
  REQUIRE(moves.size() == 2);
  CHECK(moves[0].start_s == Approx(sent_s + 0.1).margin(0.0015));
  CHECK(moves[1].start_s == Approx(moves[0].end_s));
  // The head stands still through the delay; M400 waits for it, then M114 agrees with the moves' end.
  CHECK(position_at(moves[0], sent_s + 0.099).x_mm == Approx(0.0));
  bench.send("M400");
  bench.run(moves[1].end_s - bench.now - 0.002);
  CHECK(bench.firmware.in_motion());
  bench.run(0.004);
  CHECK_FALSE(bench.firmware.in_motion());

  SECTION("three queued moves are delivered at once, as get_current_block() does") {
    const double queued_s = bench.now;
    std::string lines;
    for (const char* command : {"G1 X70", "G1 X80", "G1 X90"}) lines += frame_marlin_line(bench.line++, command) + "\n";
    bench.firmware.receive(lines);
    bench.run(0.0);
    const auto three = bench.firmware.moves_between(queued_s, 1e9);
    REQUIRE(three.size() == 3);
    CHECK(three[0].start_s == Approx(queued_s).margin(1e-9));
    CHECK(three[1].start_s == Approx(three[0].end_s));
    CHECK(three[2].start_s == Approx(three[1].end_s));
  }
  SECTION("with the delay off the move starts at once") {
    Firmware prompt([] {
      VirtualFirmware::Options no_delay;
      no_delay.first_move_delay_s = 0.0;
      return no_delay;
    }());
    const double now = prompt.now;
    prompt.send("G1 X50 F3000");
    CHECK(prompt.last_move().start_s == Approx(now).margin(1e-9));
  }
}

TEST_CASE("the move history is bounded and a halt ends the running move where the head is", "[sim][stream]") {
  VirtualFirmware::Options options;
  options.move_history_size = 5;
  options.first_move_delay_s = 0.0;
  Firmware bench(options);
  for (int i = 1; i <= 12; ++i) bench.send("G1 X" + std::to_string(i) + " F6000", 0.2);
  const auto moves = bench.firmware.moves_between(0.0, 1e9);
  REQUIRE(moves.size() == 5);
  CHECK(moves.back().to.x_mm == 12.0);
  CHECK(moves.front().to.x_mm == 8.0);

  bench.send("G1 X100 F3000", 1.0);  // 2.1 s long: halfway at 1 s
  const PlannedMove running = bench.last_move();
  bench.firmware.receive("M112\n");
  bench.run(0.0);
  const PlannedMove stopped = bench.last_move();
  CHECK(stopped.end_s == Approx(bench.now));
  CHECK(stopped.end_s < running.end_s);
  CHECK(position_at(stopped, 1e9).x_mm == Approx(position_at(running, bench.now).x_mm));
  CHECK(position_at(stopped, 1e9).x_mm < 99.0);
}

TEST_CASE("the profile sets the first-move delay in milliseconds", "[sim][stream][config]") {
  const auto profile = layerscan::parse_config(R"({"virtual_printer": {"first_move_delay_ms": 25}})", "delay.json");
  CHECK(virtual_firmware_options_from_config(profile).first_move_delay_s == Approx(0.025));
  CHECK(virtual_firmware_options_from_config(layerscan::parse_config("{}", "empty.json")).first_move_delay_s ==
        Approx(0.1));
  const auto bad = layerscan::parse_config(R"({"virtual_printer": {"first_move_delay_ms": -5}})", "bad.json");
  CHECK_THROWS_WITH(virtual_firmware_options_from_config(bad),
                    Catch::Contains("bad.json: virtual_printer.first_move_delay_ms"));
}

TEST_CASE("the runner maps simulated time onto the host's clock and back", "[sim][stream]") {
  VirtualPrinterRunner::Options options;
  options.speedup = 20.0;
  VirtualPrinterRunner runner(options);
  const auto before = std::chrono::steady_clock::now();
  const double now_s = runner.sim_time_of(before);
  CHECK(now_s >= 0.0);
  // Round trip within the clock's tick; one simulated second is 50 ms of host time.
  CHECK(runner.sim_time_of(runner.host_time_of(12.345)) == Approx(12.345).margin(1e-6));
  const auto host = runner.host_time_of(now_s);
  CHECK(std::abs(std::chrono::duration<double>(host - before).count()) < 1e-6);
  CHECK(std::chrono::duration<double>(runner.host_time_of(now_s + 1.0) - host).count() == Approx(0.05).margin(1e-6));
  CHECK(runner.speedup() == 20.0);
}

// With Marlin's junction deviation the queued moves pass their corners at speed (what makes the virtual printer's
// print times a real printer's); where the planner runs dry each move still runs from rest to rest.
TEST_CASE("with a junction deviation, queued moves keep their speed through corners, not reversals",
          "[sim][motion][junction]") {
  VirtualFirmware::Options options;
  options.junction_deviation_mm = 0.05;
  Firmware f(options);
  f.send("G90");
  f.send("G1 X10 Y10 Z1 F6000", 1.0);
  f.send("M400", 2.0);
  // Straight on, a right angle, then straight back: queued together.
  for (const char* move : {"G1 X30 F6000", "G1 X50", "G1 Y30", "G1 Y10"}) f.send(move);
  f.run(3.0);
  const std::vector<PlannedMove> moves = f.firmware.moves_between(3.0, 1e9);
  REQUIRE(moves.size() == 4);
  // No gap and no stop at a straight junction: the first runs at 100 mm/s into the second.
  CHECK(moves[1].start_s == Approx(moves[0].end_s));
  CHECK(moves[0].exit_speed_mm_s == Approx(moves[1].entry_speed_mm_s));
  CHECK(moves[0].exit_speed_mm_s == Approx(100.0));
  CHECK(speed_at(moves[0], moves[0].end_s - 1e-4) == Approx(100.0).epsilon(0.01));
  // A right angle: sqrt(a * d * sin(45) / (1 - sin(45))) = sqrt(500 * 0.05 * 2.414) = 7.8 mm/s.
  CHECK(moves[1].exit_speed_mm_s == Approx(std::sqrt(500.0 * 0.05 * std::sqrt(0.5) / (1.0 - std::sqrt(0.5)))));
  // A reversal stops; so does the last move queued (nothing behind it).
  CHECK(moves[2].exit_speed_mm_s == 0.0);
  CHECK(moves[3].exit_speed_mm_s == 0.0);
  // The path is continuous and the head ends where it was sent.
  for (std::size_t i = 0; i + 1 < moves.size(); ++i) {
    CHECK(position_at(moves[i], moves[i].end_s).x_mm == Approx(position_at(moves[i + 1], moves[i + 1].start_s).x_mm));
  }
  CHECK(position_at(moves[3], moves[3].end_s).y_mm == Approx(10.0));
  // Faster than the same moves from rest to rest: the first two alone save a stop and a start (0.4 s).
  const double rest_to_rest = 2 * (20.0 / 100.0 + 100.0 / 500.0);
  CHECK(moves[1].end_s - moves[0].start_s < rest_to_rest - 0.15);

  // M400 between two moves: the planner drains, so the second starts from rest (as a sweep's pass does).
  f.send("G1 X60 F6000");
  f.send("M400", 1.0);
  f.send("G1 X70 F6000", 1.0);
  const std::vector<PlannedMove> isolated = f.firmware.moves_between(f.now - 1.5, 1e9);
  REQUIRE(isolated.size() >= 1);
  CHECK(isolated.back().entry_speed_mm_s == 0.0);
  CHECK(isolated.back().exit_speed_mm_s == 0.0);
}
