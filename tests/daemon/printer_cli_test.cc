// `layerscan send` against `layerscan virtual-printer` over a real pty, with the baud rate from the profile.
#include <catch2/catch.hpp>

#include <algorithm>
#include <chrono>
#include <csignal>
#include <nlohmann/json.hpp>
#include <sstream>
#include <thread>

#include "layerscan/common/atomic_file.h"
#include "temp_folder.h"

using layerscan::testing::run_command;
using layerscan::testing::shell_quoted;
using layerscan::testing::TempFolder;

namespace {
const std::string kLayerscan = LAYERSCAN_BINARY_PATH;
}

TEST_CASE("send streams a file to the virtual printer with the profile's baud rate", "[cli][printer]") {
  TempFolder work;
  const auto pty = work / "printer";
  const auto executed = work / "executed.jsonl";
  // A short print: home, heat nothing, move; the virtual printer runs 1000x faster than real time.
  layerscan::write_file_atomically(work / "part.gcode", "G28\nG90\nG1 X10 Y20 Z0.3 F3000 ; first move\nG1 X30\nM400\n");
  std::string output;
  const std::string start = kLayerscan + " virtual-printer --pty " + shell_quoted(pty) +
                            " --speedup 1000 --executed-log " + shell_quoted(executed) + " > /dev/null 2>&1 & echo $!";
  REQUIRE(run_command(start, output) == 0);
  const int pid = std::stoi(output);
  for (int i = 0; i < 100 && !std::filesystem::exists(pty); ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  REQUIRE(std::filesystem::exists(pty));

  const int status =
      run_command(kLayerscan + " send " + shell_quoted(work / "part.gcode") + " --port " + shell_quoted(pty) +
                      " --config " + LAYERSCAN_SOURCE_DIR + "/configs/ender3-virtual.json",
                  output);
  ::kill(pid, SIGTERM);
  INFO(output);
  CHECK(status == 0);
  CHECK_THAT(output, Catch::Contains("5 commands sent") && Catch::Contains("final position X30.00 Y20.00 Z0.30"));

  layerscan::write_file_atomically(work / "bad.json", R"({"serial": {"baud": 12}})");
  CHECK(run_command(kLayerscan + " send " + shell_quoted(work / "part.gcode") + " --port " + shell_quoted(pty) +
                        " --config " + shell_quoted(work / "bad.json"),
                    output) == 1);
  CHECK_THAT(output, Catch::Contains("bad.json: serial.baud: must be a baud rate"));
}

// Issue 15: Ctrl-C during `send` stopped sending and left the nozzle on the part with the heaters on.
TEST_CASE("send: a cancel leaves the printer safe, unless --no-safe-stop", "[cli][printer]") {
  TempFolder work;
  const auto pty = work / "printer";
  const auto executed = work / "executed.jsonl";
  // 600 short moves at 10 mm/s: a minute of printing at real time; cancelled after one and a half seconds.
  std::string gcode = "G28\nG90\nM82\nG1 X10 Y10 Z0.3 F3000\n";
  for (int i = 0; i < 300; ++i) gcode += "G1 X11 E" + std::to_string(i + 1) + " F600\nG1 X10\n";
  layerscan::write_file_atomically(work / "long.gcode", gcode);
  std::string output;
  REQUIRE(run_command(kLayerscan + " virtual-printer --pty " + shell_quoted(pty) + " --executed-log " +
                          shell_quoted(executed) + " > /dev/null 2>&1 & echo $!",
                      output) == 0);
  const int pid = std::stoi(output);
  for (int i = 0; i < 100 && !std::filesystem::exists(pty); ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  REQUIRE(std::filesystem::exists(pty));

  auto send_and_cancel = [&](const std::string& extra) {
    const std::string command = kLayerscan + " send " + shell_quoted(work / "long.gcode") + " --port " +
                                shell_quoted(pty) + extra +
                                " & sender=$!; sleep 1.5; kill -INT $sender; wait $sender; echo \"status=$?\"";
    REQUIRE(run_command(command, output) == 0);
    INFO(output);
    CHECK_THAT(output, Catch::Contains("cancelled after") && Catch::Contains("status=0"));
  };
  auto executed_commands = [&] {
    std::vector<std::string> commands;
    std::istringstream lines(layerscan::read_file(executed));
    for (std::string line; std::getline(lines, line);) {
      if (!line.empty()) commands.push_back(nlohmann::json::parse(line).at("command").get<std::string>());
    }
    return commands;
  };

  send_and_cancel("");
  CHECK_THAT(output, Catch::Contains("printer left safe"));
  std::vector<std::string> commands = executed_commands();
  // The safe stop, after the moves already in the printer's buffers (then the client's closing M400/M114).
  const auto safe = std::find(commands.rbegin(), commands.rend(), "M83");
  REQUIRE(safe != commands.rend());
  const std::vector<std::string> tail(safe.base() - 1, commands.end());
  REQUIRE(tail.size() >= 8);
  CHECK(std::vector<std::string>(tail.begin(), tail.begin() + 8) ==
        std::vector<std::string>{"M83", "G1 E-2 F2400", "G91", "G1 Z10 F600", "G90", "M104 S0", "M140 S0", "M107"});
  for (auto it = tail.begin() + 8; it != tail.end(); ++it) CHECK((*it == "M400" || *it == "M114"));
  CHECK(commands.size() < 300);  // the rest of the file was not sent

  const std::size_t before = commands.size();
  send_and_cancel(" --no-safe-stop");
  CHECK_THAT(output, !Catch::Contains("printer left safe"));
  commands = executed_commands();
  REQUIRE(commands.size() > before);
  const std::vector<std::string> after(commands.begin() + static_cast<std::ptrdiff_t>(before), commands.end());
  CHECK(std::find(after.begin(), after.end(), "M104 S0") == after.end());
  ::kill(pid, SIGTERM);
}
