// The protocol client and the virtual printer over a real pty, with protocol faults switched on: whatever
// the faults, the firmware must execute exactly the intended stream, once each, in order.
#include <algorithm>
#include <catch2/catch.hpp>
#include <filesystem>
#include <fstream>

#include "layerscan/common/error.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/sim/virtual_printer.h"

using namespace layerscan::printer;
using namespace layerscan::sim;
using namespace std::chrono_literals;

namespace {

// A small print: heat, home, a few square layers with absolute E and retractions.
std::vector<std::string> synthetic_print(int layers) {
  std::vector<std::string> lines{"; generated test print",
                                 "M140 S60",
                                 "M104 S200",
                                 "G28 ; home all",
                                 "M190 S60",
                                 "M109 S200",
                                 "G90",
                                 "M82",
                                 "G92 E0",
                                 ""};
  double e = 0.0;
  for (int layer = 0; layer < layers; ++layer) {
    lines.push_back(";LAYER:" + std::to_string(layer));
    lines.push_back("@layerscan snapshot layer=" + std::to_string(layer));  // a host command: never sent
    lines.push_back("G1 Z" + std::to_string(0.2 + 0.2 * layer) + " F600");
    const double corners[5][2] = {{100, 100}, {120, 100}, {120, 120}, {100, 120}, {100, 100}};
    lines.push_back("G0 X100 Y100 F6000");
    for (int side = 1; side < 5; ++side) {
      e += 0.8;
      lines.push_back("G1 X" + std::to_string(corners[side][0]) + " Y" + std::to_string(corners[side][1]) + " E" +
                      std::to_string(e) + " F1800 ; perimeter");
    }
    lines.push_back("G1 E" + std::to_string(e - 1.0) + " F2400");
    lines.push_back("G1 E" + std::to_string(e) + " F2400");
  }
  lines.insert(lines.end(), {"M104 S0", "M140 S0", "G91", "G1 Z5 F600", "G90", "M84"});
  return lines;
}

// Where synthetic_print(layers) leaves the head, worked out from the G-code above: the last perimeter ends at
// X 100, the last layer at Z 0.2 * layers lifted 5 mm, E at 4 x 0.8 mm per layer (the retraction is undone).
struct EndPosition {
  double x_mm, z_mm, e_mm;
};
EndPosition synthetic_print_end(int layers) { return {100.0, 0.2 * layers + 5.0, 3.2 * layers}; }

std::vector<std::string> intended_commands(const std::vector<std::string>& lines) {
  std::vector<std::string> commands;
  for (const auto& line : lines) {
    std::string command = strip_gcode_comment(line);
    if (!command.empty() && command.front() != '@') commands.push_back(std::move(command));
  }
  return commands;
}

MarlinClient::Options fast_client() {
  MarlinClient::Options options;
  options.reply_timeout = 60ms;
  options.long_command_timeout = 3000ms;
  options.probe_timeout = 500ms;  // generous: a loaded CI machine may starve the printer thread for a while
  options.probe_attempts = 4;
  options.resend_ok_grace = 10ms;
  options.connect_timeout = 2000ms;
  return options;
}

struct Outcome {
  std::vector<ExecutedCommand> executed;
  std::vector<CommandRecord> log;
  std::optional<PositionReport> final_position;
  VirtualFirmware::Statistics firmware;
  MarlinClientStatistics client;
  std::string error;
};

Outcome print(const std::vector<std::string>& lines, const FaultOptions& faults, double speedup = 2000.0) {
  VirtualPrinterRunner::Options options;
  options.firmware.faults = faults;
  options.speedup = speedup;
  VirtualPrinterRunner printer(options);
  const auto port = open_serial_port(printer.slave_path(), 115200);
  MarlinClient client(*port, fast_client());
  Outcome outcome;
  try {
    client.connect();
    outcome.final_position = client.stream(lines).final_position;
  } catch (const layerscan::SerialError& error) {
    outcome.error = error.what();
  }
  std::this_thread::sleep_for(50ms);
  printer.stop();
  outcome.executed = printer.executed();
  outcome.log = client.log();
  outcome.firmware = printer.statistics();
  outcome.client = client.statistics();
  return outcome;
}

template <typename T>
std::string show(const T& value) {
  if constexpr (std::is_same_v<T, std::string>) {
    return value;
  } else {
    return "N" + std::to_string(value.first) + " " + value.second;
  }
}

// Empty when equal; otherwise where the two sequences part, with the entries there.
template <typename T>
std::string first_difference(const std::vector<T>& actual, const std::vector<T>& expected) {
  const std::size_t common = std::min(actual.size(), expected.size());
  for (std::size_t i = 0; i <= common; ++i) {
    if (i == common && actual.size() == expected.size()) return {};
    if (i < common && actual[i] == expected[i]) continue;
    std::string text = "at entry " + std::to_string(i) + " (sizes " + std::to_string(actual.size()) + " vs " +
                       std::to_string(expected.size()) + "):";
    for (std::size_t k = i >= 2 ? i - 2 : 0; k < i + 3; ++k) {
      text += "\n  " + (k < actual.size() ? show(actual[k]) : std::string("-")) + "   |   " +
              (k < expected.size() ? show(expected[k]) : std::string("-"));
    }
    return text;
  }
  return {};
}

// The firmware's numbered executions must be the client's numbered lines exactly, and the job's commands
// among them the intended stream.
void check_exactly_once(const Outcome& outcome, const std::vector<std::string>& intended) {
  std::vector<std::pair<long long, std::string>> executed;
  for (const auto& command : outcome.executed) {
    REQUIRE(command.line_number.has_value());  // the client never sends unnumbered lines
    if (*command.line_number >= 1) executed.emplace_back(*command.line_number, command.command);
  }
  std::vector<std::pair<long long, std::string>> sent;
  std::vector<std::string> job;
  for (const auto& record : outcome.log) {
    if (record.line_number) sent.emplace_back(*record.line_number, record.command);
    if (record.origin == CommandOrigin::kJob) job.push_back(record.command);
  }
  std::sort(sent.begin(), sent.end());  // probes get their numbers when sent, after queued job lines
  CHECK(first_difference(executed, sent) == "");
  CHECK(first_difference(job, intended) == "");
}

}  // namespace

TEST_CASE("a clean link executes the stream exactly and ends at the expected position", "[printer][link]") {
  const auto lines = synthetic_print(5);
  const Outcome outcome = print(lines, {});
  INFO(outcome.error);
  REQUIRE(outcome.error.empty());
  check_exactly_once(outcome, intended_commands(lines));
  const EndPosition expected = synthetic_print_end(5);
  REQUIRE(outcome.final_position);
  CHECK(outcome.final_position->x_mm == Approx(expected.x_mm).margin(0.005));
  CHECK(outcome.final_position->z_mm == Approx(expected.z_mm).margin(0.005));
  CHECK(outcome.final_position->e_mm == Approx(expected.e_mm).margin(0.005));
  CHECK(outcome.client.resends_honoured == 0);
}

TEST_CASE("faults in both directions: still exactly once, in order", "[printer][link][faults]") {
  const auto lines = synthetic_print(40);
  FaultOptions faults = parse_fault_spec(
      "corrupt=0.03,drop_ok=0.02,dup_ok=0.01,resend_without_ok=0.5,busy_storm=0.01,busy_storm_lines=20,"
      "slow_read=0.005,slow_read_ms=20");
  faults.seed = GENERATE(1, 2, 3);
  INFO("seed " << faults.seed);
  const Outcome outcome = print(lines, faults);
  INFO(outcome.error);
  REQUIRE(outcome.error.empty());
  check_exactly_once(outcome, intended_commands(lines));
  // The faults really happened, and the client really had to work for it.
  CHECK(outcome.firmware.received_lines_corrupted > 0);
  CHECK(outcome.firmware.sent_lines_corrupted > 0);
  CHECK(outcome.firmware.oks_dropped > 0);
  CHECK(outcome.client.resends_honoured > 0);
  CHECK(outcome.client.stalls > 0);
  const EndPosition expected = synthetic_print_end(40);
  REQUIRE(outcome.final_position);
  CHECK(outcome.final_position->z_mm == Approx(expected.z_mm).margin(0.005));
  CHECK(outcome.final_position->e_mm == Approx(expected.e_mm).margin(0.005));
}

TEST_CASE("a reset or halt mid-print ends the job with a clear error and no further motion", "[printer][link]") {
  const auto lines = synthetic_print(10);
  const bool reset = GENERATE(true, false);
  FaultOptions faults;
  (reset ? faults.reset_at_line : faults.halt_at_line) = 30;
  const Outcome outcome = print(lines, faults);
  CHECK_THAT(outcome.error, Catch::Contains(reset ? "reset" : "halted"));
  REQUIRE_FALSE(outcome.executed.empty());
  CHECK(*outcome.executed.back().line_number == 29);  // line 30 itself never ran, nothing after it
  CHECK(outcome.firmware.lines_received_after_stop == 0);
  CHECK(outcome.log.back().state == CommandRecord::State::kDropped);
}

TEST_CASE("ADVANCED_OK with a window streams exactly too", "[printer][link]") {
  const auto lines = synthetic_print(10);
  VirtualPrinterRunner::Options options;
  options.firmware.advanced_ok = true;
  options.firmware.faults = parse_fault_spec("corrupt=0.02,dup_ok=0.01,seed=5");
  options.speedup = 2000.0;
  VirtualPrinterRunner printer(options);
  const auto port = open_serial_port(printer.slave_path(), 115200);
  MarlinClient::Options client_options = fast_client();
  client_options.window = 4;
  MarlinClient client(*port, client_options);
  client.connect();
  const StreamResult result = client.stream(lines);
  printer.stop();
  Outcome outcome;
  outcome.executed = printer.executed();
  outcome.log = client.log();
  check_exactly_once(outcome, intended_commands(lines));
  CHECK(result.final_position.has_value());
}

TEST_CASE("a shared slicer file streams exactly under faults", "[printer][link][faults]") {
  const std::filesystem::path file =
      std::filesystem::path(LAYERSCAN_SHARED_DATA_DIR) / "gcode" / "hexnut_prusa_absE.gcode";
  if (!std::filesystem::exists(file)) {
    WARN("skipped: " << file << " is absent (no ../shared/data)");
    return;
  }
  std::ifstream input(file);
  std::vector<std::string> lines;
  for (std::string line; std::getline(input, line);) lines.push_back(line);
  const Outcome outcome = print(lines,
                                parse_fault_spec("corrupt=0.01,drop_ok=0.01,dup_ok=0.005,resend_without_ok=1,"
                                                 "busy_storm=0.002,seed=11"),
                                20000.0);
  INFO(outcome.error);
  REQUIRE(outcome.error.empty());
  check_exactly_once(outcome, intended_commands(lines));
}
