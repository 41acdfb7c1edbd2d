// `layerscan send` against `layerscan virtual-printer` over a real pty, with the baud rate from the profile.
#include <catch2/catch.hpp>

#include <chrono>
#include <csignal>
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
  const std::string start = kLayerscan + " virtual-printer --pty " + shell_quoted(pty) + " --speedup 1000 --executed-log " +
                            shell_quoted(executed) + " > /dev/null 2>&1 & echo $!";
  REQUIRE(run_command(start, output) == 0);
  const int pid = std::stoi(output);
  for (int i = 0; i < 100 && !std::filesystem::exists(pty); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  REQUIRE(std::filesystem::exists(pty));

  const int status = run_command(kLayerscan + " send " + shell_quoted(work / "part.gcode") + " --port " +
                                     shell_quoted(pty) + " --config " + LAYERSCAN_SOURCE_DIR + "/configs/ender3-virtual.json",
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
