#include "layerscan/printer/marlin_reply.h"

#include <catch2/catch.hpp>

#include "layerscan/printer/marlin_line.h"

using layerscan::printer::LineSplitter;
using layerscan::printer::MarlinReply;
using layerscan::printer::parse_marlin_reply;
using Kind = MarlinReply::Kind;

TEST_CASE("plain ok and ok with data", "[printer][reply]") {
  CHECK(parse_marlin_reply("ok").kind == Kind::kOk);
  CHECK(parse_marlin_reply("ok ").kind == Kind::kOk);
  const MarlinReply temperature = parse_marlin_reply("ok T:201.3 /205.0 B:59.8 /60.0 @:127 B@:30");
  REQUIRE(temperature.kind == Kind::kOk);
  REQUIRE(temperature.temperatures.size() == 2);
  CHECK(temperature.temperatures[0].sensor == "T");
  CHECK(temperature.temperatures[0].current_c == Approx(201.3));
  CHECK(*temperature.temperatures[0].target_c == Approx(205.0));
  CHECK(temperature.temperatures[1].sensor == "B");
  CHECK(temperature.temperatures[1].current_c == Approx(59.8));
  const MarlinReply advanced = parse_marlin_reply("ok N123 P15 B3");
  REQUIRE(advanced.kind == Kind::kOk);
  CHECK(*advanced.ok_line_number == 123);
  CHECK(*advanced.ok_planner_free == 15);
  CHECK(*advanced.ok_buffer_free == 3);
  CHECK(advanced.temperatures.empty());
}

TEST_CASE("things that only look like ok are not acknowledgements", "[printer][reply]") {
  CHECK(parse_marlin_reply("okay").kind == Kind::kOther);
  CHECK(parse_marlin_reply("oK").kind == Kind::kOther);
  CHECK(parse_marlin_reply("ok N12 Q3").kind == Kind::kOther);
  CHECK(parse_marlin_reply("ok N1x2").kind == Kind::kOther);
  CHECK(parse_marlin_reply(std::string("o\x8b", 2)).kind == Kind::kGarbage);
  CHECK(parse_marlin_reply(std::string("ok\x01", 3)).kind == Kind::kGarbage);
}

TEST_CASE("resend requests in every spelling", "[printer][reply]") {
  for (const char* text : {"Resend: 42", "Resend:42", "resend: 42", "Resend: N42", "rs 42", "rs N42",
                           "rs N42 expected checksum 67", "Resend: 42 "}) {
    INFO(text);
    const MarlinReply reply = parse_marlin_reply(text);
    REQUIRE(reply.kind == Kind::kResend);
    CHECK(reply.resend_line == 42);
  }
  // Damaged requests are not guessed at.
  for (const char* text : {"Resend: ", "Resend: 4x2", "Resend: -3", "rs", "Resend 42abc", "Resend: 1234567890123"}) {
    INFO(text);
    CHECK(parse_marlin_reply(text).kind != Kind::kResend);
  }
}

TEST_CASE("errors, halts and their last line", "[printer][reply]") {
  const MarlinReply checksum = parse_marlin_reply("Error:checksum mismatch, Last Line: 17");
  REQUIRE(checksum.kind == Kind::kError);
  CHECK_FALSE(checksum.halted);
  CHECK(*checksum.last_line == 17);
  const MarlinReply line_number = parse_marlin_reply("Error:Line Number is not Last Line Number+1, Last Line: 4");
  CHECK(*line_number.last_line == 4);
  CHECK(parse_marlin_reply("Error:Printer halted. kill() called!").halted);
  CHECK(parse_marlin_reply("Error:Printer stopped due to errors. Fix the error and use M999 to restart.").halted);
  CHECK(parse_marlin_reply("Error:Thermal Runaway, system stopped! Heater_ID: 0").halted);
  CHECK(parse_marlin_reply("!! Shutdown due to MCU error").halted);
  CHECK_FALSE(parse_marlin_reply("Error:No Checksum with line number, Last Line: 3").halted);
}

TEST_CASE("echo, busy, wait, start and host actions", "[printer][reply]") {
  CHECK(parse_marlin_reply("echo:busy: processing").kind == Kind::kBusy);
  CHECK(parse_marlin_reply("busy: processing").kind == Kind::kBusy);
  CHECK(parse_marlin_reply("echo:busy: paused for user").kind == Kind::kBusy);
  CHECK(parse_marlin_reply("wait").kind == Kind::kWait);
  CHECK(parse_marlin_reply("start").kind == Kind::kStart);
  CHECK(parse_marlin_reply("start\r").kind == Kind::kGarbage);  // the splitter removes CR; a raw one is suspicious
  const MarlinReply unknown = parse_marlin_reply("echo:Unknown command: \"G999\"");
  CHECK(unknown.kind == Kind::kEcho);
  CHECK(unknown.unknown_command);
  CHECK_FALSE(parse_marlin_reply("echo:SD card ok").unknown_command);
  const MarlinReply action = parse_marlin_reply("//action:pause");
  REQUIRE(action.kind == Kind::kAction);
  CHECK(action.action == "pause");
  CHECK(parse_marlin_reply("//action:notification Layer 3").action == "notification Layer 3");
}

TEST_CASE("temperature and position reports", "[printer][reply]") {
  const MarlinReply auto_report = parse_marlin_reply(" T:25.00 /0.00 B:24.50 /0.00 @:0 B@:0");
  REQUIRE(auto_report.kind == Kind::kTemperature);
  CHECK(auto_report.temperatures.size() == 2);
  const MarlinReply waiting = parse_marlin_reply("T:150.2 E:0 W:?");
  REQUIRE(waiting.kind == Kind::kTemperature);
  CHECK(waiting.temperatures[0].current_c == Approx(150.2));
  CHECK_FALSE(waiting.temperatures[0].target_c.has_value());
  const MarlinReply multi = parse_marlin_reply("T0:200.0 /200.0 T1:30.0 /0.0 B:60.0 /60.0");
  CHECK(multi.temperatures.size() == 3);

  const MarlinReply position = parse_marlin_reply("X:10.00 Y:-20.50 Z:0.30 E:1.25 Count X:800 Y:-1640 Z:120");
  REQUIRE(position.kind == Kind::kPosition);
  CHECK(position.position->x_mm == Approx(10.0));
  CHECK(position.position->y_mm == Approx(-20.5));
  CHECK(position.position->z_mm == Approx(0.3));
  CHECK(position.position->e_mm == Approx(1.25));
  CHECK(parse_marlin_reply("X:10.00 Y:2#.00 Z:0.30 E:0.00 Count X:0 Y:0 Z:0").kind == Kind::kOther);
  CHECK(parse_marlin_reply("X:10.00 Z:0.30").kind == Kind::kOther);  // no Y: not a full report
}

TEST_CASE("firmware chatter and garbage", "[printer][reply]") {
  CHECK(parse_marlin_reply("FIRMWARE_NAME:Marlin 2.1.2 PROTOCOL_VERSION:1.0").kind == Kind::kOther);
  CHECK(parse_marlin_reply("Marlin 2.1.2").kind == Kind::kOther);
  CHECK(parse_marlin_reply("").kind == Kind::kOther);
  CHECK(parse_marlin_reply(std::string("\xff\xfe\x00", 3)).kind == Kind::kGarbage);
  CHECK(parse_marlin_reply("T:").kind == Kind::kOther);
  CHECK(parse_marlin_reply("B:abc").kind == Kind::kOther);
}

TEST_CASE("line splitter keeps partial lines and bounds runaway ones", "[printer][reply]") {
  LineSplitter splitter(16);
  CHECK(splitter.feed("o").empty());
  CHECK(splitter.feed("k\r").empty());
  const auto lines = splitter.feed("\nResend: 3\nok\nT:2");
  REQUIRE(lines.size() == 3);
  CHECK(lines[0] == "ok");
  CHECK(lines[1] == "Resend: 3");
  CHECK(lines[2] == "ok");
  CHECK(splitter.partial() == "T:2");
  const auto runaway = splitter.feed(std::string(40, 'x'));
  CHECK(runaway.size() == 2);
  for (const auto& line : runaway) CHECK(line.size() == 16);
  CHECK(splitter.feed(std::string("\0\0ok\n", 5)).size() == 1);
}

TEST_CASE("host lines are framed with number and checksum", "[printer][line]") {
  using namespace layerscan::printer;
  CHECK(frame_marlin_line(0, "M110 N0") == "N0 M110 N0*125");  // the well-known OctoPrint handshake
  CHECK(strip_gcode_comment("  G1 X10 ; move  ") == "G1 X10");
  CHECK(strip_gcode_comment("; only a comment").empty());
  CHECK(strip_gcode_comment("   ").empty());
  const ReceivedLine parsed = parse_received_line(frame_marlin_line(1234, "G1 X1.5 Y2 E0.3"));
  CHECK(*parsed.line_number == 1234);
  CHECK(parsed.command == "G1 X1.5 Y2 E0.3");
  CHECK(parsed.has_checksum);
  CHECK(parsed.checksum_matches);
  const ReceivedLine damaged = parse_received_line("N12 G1 X1*0");
  CHECK(damaged.has_checksum);
  CHECK_FALSE(damaged.checksum_matches);
  CHECK_FALSE(parse_received_line("N12 G1 X1").has_checksum);
  CHECK_FALSE(parse_received_line("G28").line_number.has_value());
  CHECK(parse_received_line("N G28").line_number == 0);  // as Marlin's strtol: "N" without digits is line 0
}
