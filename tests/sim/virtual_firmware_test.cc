// The virtual firmware driven in-process: bytes in, simulated time advanced by the test, bytes out.
#include <catch2/catch.hpp>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/printer/marlin_reply.h"
#include "layerscan/sim/virtual_printer.h"

using namespace layerscan::printer;
using namespace layerscan::sim;

namespace {

struct Bench {
  explicit Bench(VirtualFirmware::Options options = {}) : firmware(std::move(options)) {}

  // Sends a numbered line and runs the firmware for `seconds` of simulated time; returns what it said.
  std::vector<std::string> send(long long number, const std::string& command, double seconds = 0.0) {
    return raw(frame_marlin_line(number, command) + "\n", seconds);
  }
  std::vector<std::string> raw(const std::string& bytes, double seconds = 0.0) {
    firmware.receive(bytes);
    return run(seconds);
  }
  std::vector<std::string> run(double seconds) {
    const double end = now + seconds;
    do {
      now = std::min(end, now + 0.05);
      firmware.advance(now);
    } while (now < end);
    return splitter.feed(firmware.take_output());
  }

  VirtualFirmware firmware;
  LineSplitter splitter;
  double now = 0.0;
};

std::size_t count(const std::vector<std::string>& lines, const std::string& line) {
  return static_cast<std::size_t>(std::count(lines.begin(), lines.end(), line));
}

}  // namespace

TEST_CASE("firmware acknowledges numbered lines in order and executes each once", "[printer][firmware]") {
  Bench bench;
  CHECK(bench.send(0, "M110 N0") == std::vector<std::string>{"ok"});
  CHECK(bench.send(1, "G28", 10.0) == std::vector<std::string>{"ok"});  // already at the endstops: 0.3 s
  CHECK(bench.firmware.homed());
  CHECK(bench.send(2, "G1 X10 Y20 F6000") == std::vector<std::string>{"ok"});
  const auto report = bench.send(3, "M114");
  REQUIRE(report.size() == 2);
  CHECK(report[0].rfind("X:10.00 Y:20.00 Z:0.00 E:0.00 Count X:800 Y:1600 Z:0", 0) == 0);
  CHECK(report[1] == "ok");
  // Homing from (200, 200) at 50 mm/s takes 8.3 s: busy keepalives every 2 s, then ok.
  bench.send(4, "G1 X200 Y200 F6000", 10.0);
  const auto homing = bench.send(5, "G28", 10.0);
  CHECK(count(homing, "echo:busy: processing") == 4);
  CHECK(homing.back() == "ok");
  const auto& executed = bench.firmware.executed();
  REQUIRE(executed.size() == 6);
  CHECK(executed[1].command == "G28");
  CHECK(*executed[2].line_number == 2);
  CHECK(executed[2].command == "G1 X10 Y20 F6000");
}

TEST_CASE("firmware rejects bad lines like Marlin: error, Resend, ok", "[printer][firmware]") {
  Bench bench;
  bench.send(0, "M110 N0");
  bench.send(1, "G92 E0");
  SECTION("checksum mismatch") {
    CHECK(bench.raw("N2 G1 X5*1\n") ==
          std::vector<std::string>{"Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok"});
  }
  SECTION("missing checksum") {
    CHECK(bench.raw("N2 G1 X5\n") ==
          std::vector<std::string>{"Error:No Checksum with line number, Last Line: 1", "Resend: 2", "ok"});
  }
  SECTION("skipped line number; the lines queued behind it are flushed") {
    const auto replies = bench.raw(frame_marlin_line(3, "G1 X5") + "\n" + frame_marlin_line(4, "G1 X6") + "\n");
    CHECK(replies ==
          std::vector<std::string>{"Error:Line Number is not Last Line Number+1, Last Line: 1", "Resend: 2", "ok"});
  }
  SECTION("a line whose number was damaged into a comment is not run as an unnumbered one") {
    // "N2 G1 X5*.." with its first digit turned into ';': Marlin reads "N", whose number (0) is not 2.
    CHECK(bench.raw("N;2 G1 X5*99\n") ==
          std::vector<std::string>{"Error:Line Number is not Last Line Number+1, Last Line: 1", "Resend: 2", "ok"});
  }
  SECTION("a line already executed is not executed again") {
    CHECK(bench.send(1, "G92 E0") ==
          std::vector<std::string>{"Error:Line Number is not Last Line Number+1, Last Line: 1", "Resend: 2", "ok"});
  }
  CHECK(bench.firmware.executed().size() == 2);
  CHECK(bench.send(2, "G1 X5") == std::vector<std::string>{"ok"});
  CHECK(bench.firmware.executed().back().command == "G1 X5");
}

TEST_CASE("firmware stays silent for blank lines and echoes unknown commands", "[printer][firmware]") {
  Bench bench;
  CHECK(bench.raw("\n   \n; just a comment\n").empty());
  CHECK(bench.raw("G999\n") == std::vector<std::string>{"echo:Unknown command: \"G999\"", "ok"});
  CHECK(bench.raw("G1 X1 ; unnumbered lines are accepted without checks\n") == std::vector<std::string>{"ok"});
  CHECK(bench.firmware.statistics().unknown_commands == 1);
}

TEST_CASE("M400 waits for the simulated motion, feedrate and acceleration limit it", "[printer][firmware]") {
  VirtualFirmware::Options options;
  options.first_move_delay_s = 0.0;  // the trapezoid alone (motion_history_test.cc times the first-move delay)
  Bench bench(options);
  bench.send(0, "M110 N0");
  bench.send(1, "G28", 20.0);
  // 100 mm at 100 mm/s with 500 mm/s^2: 1 s cruise + 0.2 s for the ramps.
  bench.send(2, "G1 X100 F6000");
  CHECK(bench.send(3, "M400", 1.1).empty());
  CHECK(bench.run(0.2) == std::vector<std::string>{"ok"});
  // The Z axis is limited to 5 mm/s whatever F asks: 10 mm take about 2 s.
  bench.send(4, "G1 Z10 F6000");
  CHECK(count(bench.send(5, "M400", 1.9), "ok") == 0);
  CHECK(count(bench.run(0.3), "ok") == 1);
}

TEST_CASE("heating follows the thermal model and M109/M190 block until reached", "[printer][firmware]") {
  Bench bench;
  bench.send(0, "M110 N0");
  CHECK(bench.send(1, "M140 S60") == std::vector<std::string>{"ok"});
  const auto waiting = bench.send(2, "M190 S60", 30.0);  // 40 C at 1 C/s: not yet
  CHECK(count(waiting, "ok") == 0);
  CHECK(std::count_if(waiting.begin(), waiting.end(), [](const std::string& line) {
          return parse_marlin_reply(line).kind == MarlinReply::Kind::kTemperature;
        }) >= 25);
  CHECK(count(bench.run(12.0), "ok") == 1);
  CHECK(bench.firmware.bed_c() == Approx(60.0).margin(1.0));
  const auto report = bench.send(3, "M105");
  REQUIRE(report.size() == 1);
  const MarlinReply reply = parse_marlin_reply(report[0]);
  REQUIRE(reply.kind == MarlinReply::Kind::kOk);
  REQUIRE(reply.temperatures.size() == 2);
  CHECK(reply.temperatures[1].current_c == Approx(60.0).margin(1.0));
  CHECK(*reply.temperatures[1].target_c == 60.0);
}

TEST_CASE("firmware command families: targets, M109 S and R, dwells, accepted and unknown commands",
          "[printer][firmware]") {
  Bench bench;
  bench.send(0, "M110 N0");
  CHECK(bench.send(1, "M104 S200") == std::vector<std::string>{"ok"});
  CHECK(bench.send(2, "M140 S50") == std::vector<std::string>{"ok"});
  const auto report = bench.send(3, "M105");
  REQUIRE(report.size() == 1);
  const MarlinReply reply = parse_marlin_reply(report[0]);
  REQUIRE(reply.temperatures.size() == 2);
  CHECK(*reply.temperatures[0].target_c == 200.0);
  CHECK(*reply.temperatures[1].target_c == 50.0);

  CHECK(bench.send(4, "M106 S255") == std::vector<std::string>{"ok"});  // accepted, not modelled
  CHECK(bench.send(5, "T0") == std::vector<std::string>{"ok"});
  CHECK(bench.send(6, "T1") == std::vector<std::string>{"echo:Unknown command: \"T1\"", "ok"});
  CHECK(bench.send(7, "M42 P4 S1") == std::vector<std::string>{"echo:Unknown command: \"M42 P4 S1\"", "ok"});
  CHECK(bench.firmware.statistics().unknown_commands == 2);

  // G4: S seconds plus P milliseconds.
  CHECK(count(bench.send(8, "G4 S1 P500", 1.4), "ok") == 0);
  CHECK(count(bench.run(0.2), "ok") == 1);

  // The hotend is at about 20 + 3 C/s * 1.6 s by now; heat it to about 50 C.
  bench.run(8.4);
  CHECK(bench.firmware.hotend_c() > 45.0);
  // M109 S waits only while heating: already above 40 C, done at once. M109 R waits for cooling to 40 C too.
  CHECK(count(bench.send(9, "M109 S40", 0.1), "ok") == 1);
  CHECK(count(bench.send(10, "M109 R40", 5.0), "ok") == 0);
  CHECK(count(bench.run(200.0), "ok") == 1);
  CHECK(bench.firmware.hotend_c() == Approx(40.0).margin(1.0));
}

TEST_CASE("a wait longer than the keepalive interval prints its keepalive, however coarse the steps",
          "[printer][firmware]") {
  // At a high speed-up the runner advances the firmware by many simulated seconds at a time; Marlin would have
  // printed temperatures during a heating wait and busy lines during homing, so the host must see them too.
  Bench bench;
  bench.send(0, "M110 N0");
  bench.send(1, "M140 S60");
  bench.firmware.receive(frame_marlin_line(2, "M190 S60") + "\n");
  bench.firmware.advance(0.001);
  bench.firmware.advance(100.0);  // one step across the whole 40 s wait
  const auto heating = bench.splitter.feed(bench.firmware.take_output());
  REQUIRE_FALSE(heating.empty());
  CHECK(parse_marlin_reply(heating.front()).kind == MarlinReply::Kind::kTemperature);
  CHECK(heating.back() == "ok");
  bench.firmware.receive(frame_marlin_line(3, "G1 X200 Y200 F6000") + "\n" + frame_marlin_line(4, "G28") + "\n");
  bench.firmware.advance(100.001);
  bench.firmware.advance(200.0);  // homing takes 8.3 s
  const auto homing = bench.splitter.feed(bench.firmware.take_output());
  CHECK(count(homing, "echo:busy: processing") >= 1);
  CHECK(homing.back() == "ok");
}

TEST_CASE("M108 breaks an M109 or M190 wait at once, as Marlin's emergency parser does", "[printer][firmware]") {
  const bool bed = GENERATE(false, true);
  const std::string wait = bed ? "M190 S60" : "M109 S200";
  INFO(wait);
  Bench bench;
  bench.send(0, "M110 N0");
  CHECK(count(bench.send(1, wait, 5.0), "ok") == 0);  // heating: 40 s (bed) or 60 s (hot end) to go
  // Unnumbered and out of band: acted on at arrival, although the firmware reads no commands while it waits.
  const auto broken = bench.raw("M108\n", 0.1);
  CHECK(count(broken, "ok") == 2);  // the wait's ok, then the M108 line's own (a no-op once it is read)
  CHECK(bench.firmware.statistics().heating_waits_broken == 1);
  CHECK((bed ? bench.firmware.bed_c() : bench.firmware.hotend_c()) < (bed ? 40.0 : 100.0));
  REQUIRE(bench.firmware.emergency_commands().size() == 1);
  CHECK(bench.firmware.emergency_commands()[0].command == "M108");
  CHECK(bench.firmware.emergency_commands()[0].time_s == Approx(5.0).margin(0.06));
  // The next line runs right away; the target stays set (Marlin only stops waiting).
  CHECK(bench.send(2, "G4 P0", 0.1) == std::vector<std::string>{"ok"});
  CHECK(bench.firmware.executed().back().command == "G4 P0");
  // Without a wait to break, M108 does nothing but draw its ok.
  CHECK(bench.raw("M108\n", 0.1) == std::vector<std::string>{"ok"});
  CHECK(bench.firmware.statistics().heating_waits_broken == 1);
}

TEST_CASE("ADVANCED_OK reports line, planner and buffer", "[printer][firmware]") {
  VirtualFirmware::Options options;
  options.advanced_ok = true;
  Bench bench(options);
  CHECK(bench.send(0, "M110 N0") == std::vector<std::string>{"ok N0 P16 B4"});
  CHECK(bench.send(1, "G1 X10 F600") == std::vector<std::string>{"ok N1 P15 B4"});
}

TEST_CASE("M155 auto-reports temperatures", "[printer][firmware]") {
  Bench bench;
  bench.send(0, "M110 N0");
  bench.send(1, "M155 S1");
  const auto lines = bench.run(3.05);
  CHECK(std::count_if(lines.begin(), lines.end(), [](const std::string& line) {
          return parse_marlin_reply(line).kind == MarlinReply::Kind::kTemperature;
        }) == 3);
}

TEST_CASE("reset and halt faults stop the firmware at the given line", "[printer][firmware]") {
  SECTION("reset") {
    VirtualFirmware::Options options;
    options.faults.reset_at_line = 3;
    Bench bench(options);
    bench.send(0, "M110 N0");
    bench.send(1, "G28", 10.0);
    bench.send(2, "G1 X10");
    const auto replies = bench.send(3, "G1 X20");
    REQUIRE_FALSE(replies.empty());
    CHECK(replies.front() == "start");
    CHECK_FALSE(bench.firmware.homed());
    CHECK(bench.firmware.executed().back().command == "G1 X10");
  }
  SECTION("halt") {
    VirtualFirmware::Options options;
    options.faults.halt_at_line = 2;
    Bench bench(options);
    bench.send(0, "M110 N0");
    bench.send(1, "G1 X10");
    CHECK(bench.send(2, "G1 X20") == std::vector<std::string>{"Error:Printer halted. kill() called!"});
    CHECK(bench.send(3, "G1 X30").empty());  // kill() answers nothing any more
    CHECK(bench.firmware.halted());
    CHECK(bench.firmware.executed().size() == 2);
    CHECK(bench.firmware.statistics().lines_received_after_stop == 1);
  }
  SECTION("M112 acts on arrival, ahead of queued commands") {
    Bench bench;
    bench.send(0, "M110 N0");
    bench.send(1, "G1 X200 F600");
    bench.firmware.receive(frame_marlin_line(2, "M400") + "\n");
    bench.run(1.0);
    CHECK(bench.raw("M112\n") == std::vector<std::string>{"Error:Printer halted. kill() called!"});
    CHECK(bench.firmware.halted());
  }
}

TEST_CASE("fault injection is reproducible from its seed", "[printer][firmware]") {
  auto run = [](std::uint64_t seed) {
    VirtualFirmware::Options options;
    options.faults = parse_fault_spec("corrupt=0.2,drop_ok=0.1,dup_ok=0.1,busy_storm=0.05", {});
    options.faults.seed = seed;
    Bench bench(options);
    std::string transcript;
    for (int i = 1; i <= 200; ++i) {
      for (const auto& line : bench.send(i, "G1 X" + std::to_string(i % 50))) transcript += line + "\n";
    }
    return transcript;
  };
  CHECK(run(7) == run(7));
  CHECK(run(7) != run(8));
}

TEST_CASE("fault specs are validated", "[printer][firmware]") {
  const FaultOptions faults = parse_fault_spec("corrupt=0.01, drop_ok=0.02,dup_ok=0.005,reset_at=12,seed=3");
  CHECK(faults.corrupt_received_rate == 0.01);
  CHECK(faults.corrupt_sent_rate == 0.01);
  CHECK(faults.drop_ok_rate == 0.02);
  CHECK(*faults.reset_at_line == 12);
  CHECK(faults.seed == 3);
  CHECK_THROWS_WITH(parse_fault_spec("corupt=0.1"), Catch::Contains("unknown fault \"corupt\""));
  CHECK_THROWS_WITH(parse_fault_spec("drop_ok=2"), Catch::Contains("drop_ok"));
  CHECK_THROWS_WITH(parse_fault_spec("drop_ok"), Catch::Contains("key=value"));
  CHECK_THROWS_AS(parse_fault_spec("reset_at=1.5"), layerscan::ConfigError);
}

TEST_CASE("the firmware tracks modal G-code as Marlin does: M114 reports it", "[printer][firmware]") {
  // Expected values worked out by hand from the commands (Marlin 2: G92 shifts the logical position against the
  // machine's, the Count values are machine steps at 80 steps/mm X/Y and 400 Z; G90/G91 also set E's mode).
  Bench bench;
  long long n = 0;
  auto position = [&](const std::string& command) {
    bench.send(++n, command, 30.0);
    const auto report = bench.send(++n, "M114");
    REQUIRE(report.size() == 2);
    return report[0];
  };
  auto starts = [](const std::string& report, const std::string& head) { return report.rfind(head, 0) == 0; };
  bench.send(0, "M110 N0");
  CHECK(starts(position("G28"), "X:0.00 Y:0.00 Z:0.00 E:0.00 Count X:0 Y:0 Z:0"));
  CHECK(starts(position("G1 X10 Y10 E1 F1200"), "X:10.00 Y:10.00 Z:0.00 E:1.00 Count X:800 Y:800 Z:0"));
  bench.send(++n, "G91");
  CHECK(starts(position("G1 X5 E0.5"), "X:15.00 Y:10.00 Z:0.00 E:1.50 Count X:1200 Y:800 Z:0"));
  bench.send(++n, "G90");  // E absolute too
  CHECK(starts(position("G1 E2"), "X:15.00 Y:10.00 Z:0.00 E:2.00"));
  bench.send(++n, "M83");  // E relative, X/Y/Z stay absolute
  CHECK(starts(position("G1 X20 E2"), "X:20.00 Y:10.00 Z:0.00 E:4.00 Count X:1600 Y:800 Z:0"));
  CHECK(starts(position("G92 E0"), "X:20.00 Y:10.00 Z:0.00 E:0.00 Count X:1600 Y:800 Z:0"));
  // G92 X0: the head stays at machine X 20; logical X 0 is there from now on.
  CHECK(starts(position("G92 X0 Y5"), "X:0.00 Y:5.00 Z:0.00 E:0.00 Count X:1600 Y:800 Z:0"));
  CHECK(starts(position("G1 X10 Y10 Z2"), "X:10.00 Y:10.00 Z:2.00 E:0.00 Count X:2400 Y:1200 Z:800"));
  CHECK(starts(position("G92"), "X:10.00 Y:10.00 Z:2.00 E:0.00 Count X:2400 Y:1200 Z:800"));  // no effect
  // G28 X homes X (machine 0) and drops its G92 offset; Y keeps its offset.
  CHECK(starts(position("G28 X"), "X:0.00 Y:10.00 Z:2.00 E:0.00 Count X:0 Y:1200 Z:800"));
  bench.send(++n, "G20");  // inches
  CHECK(starts(position("G1 X1 E0.1"), "X:25.40 Y:10.00 Z:2.00 E:2.54 Count X:2032 Y:1200 Z:800"));
  bench.send(++n, "G21");
  bench.send(++n, "M82");
  CHECK(starts(position("G1 X30 E3"), "X:30.00 Y:10.00 Z:2.00 E:3.00 Count X:2400 Y:1200 Z:800"));
  // A quarter circle: the arc ends at its end point, like a G1 would (its path is chords).
  CHECK(starts(position("G2 X40 Y0 I0 J-10"), "X:40.00 Y:0.00 Z:2.00 E:3.00 Count X:3200 Y:400 Z:800"));
  // Software endstops: the head stops at machine X 220; the logical position is where it stopped.
  CHECK(starts(position("G1 X300"), "X:220.00 Y:0.00 Z:2.00 E:3.00 Count X:17600 Y:400 Z:800"));
}

TEST_CASE("virtual printer options come from the profile", "[printer][firmware][config]") {
  const auto profile = layerscan::load_config(std::string(LAYERSCAN_SOURCE_DIR) + "/configs/ender3-virtual.json");
  const VirtualFirmware::Options options = virtual_firmware_options_from_config(profile);
  CHECK(options.axis_length_mm == std::array<double, 3>{220.0, 220.0, 250.0});
  CHECK(options.max_feedrate_mm_s[2] == 5.0);
  CHECK(options.max_acceleration_mm_s2[3] == 5000.0);
  CHECK(options.command_buffer_size == 4);
  CHECK(options.firmware_retract_mm == 5.0);
  CHECK_FALSE(options.faults.any());

  const auto bad = layerscan::parse_config(
      R"({"machine": {"max_feedrate_mm_s": {"z": -1}}, "virtual_printer": {"faults": {"drop_ok": 3}}})", "bad.json");
  CHECK_THROWS_WITH(virtual_firmware_options_from_config(bad),
                    Catch::Contains("bad.json: machine.max_feedrate_mm_s.z"));
  const auto bad_fault = layerscan::parse_config(R"({"virtual_printer": {"faults": {"drop_ok": 3}}})", "faults.json");
  CHECK_THROWS_WITH(virtual_firmware_options_from_config(bad_fault),
                    Catch::Contains("faults.json: virtual_printer.faults.drop_ok"));
}
