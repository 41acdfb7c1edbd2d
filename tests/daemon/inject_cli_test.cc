// `layerscan inject` as a slicer runs it (a post-processing script: only the file's path, edited in place): with no
// profile given it must use the shipped one (sweeps within the 5 % time budget), not a costlier fallback.
#include <catch2/catch.hpp>

#include <string>

#include "layerscan/common/atomic_file.h"
#include "temp_folder.h"

using layerscan::testing::run_command;
using layerscan::testing::shell_quoted;
using layerscan::testing::TempFolder;

namespace {
const std::string kLayerscan = LAYERSCAN_BINARY_PATH;
const std::string kDemo = std::string(LAYERSCAN_SOURCE_DIR) + "/daemon/demo/demo_step.gcode";
}  // namespace

TEST_CASE("inject without --config plans the shipped profile's sweeps within the time budget", "[cli][inject]") {
  std::string output;
  REQUIRE(run_command(kLayerscan + " inject " + shell_quoted(kDemo) + " --estimate 2>&1", output) == 0);
  INFO(output);
  // The demo part's 20 layers: the budget picks first, last and evenly spaced layers (the stepped every-layer
  // fallback added 95 %).
  CHECK_THAT(output, Catch::Contains("budget 5 %: 5 of 20 layers scanned"));
  CHECK_THAT(output, Catch::Contains("scanned layers: 0 (first layer)") && Catch::Contains("19 (last layer)"));

  // The same default when it edits the file in place, as PrusaSlicer's post-processing runs it.
  TempFolder work;
  const auto file = work / "part.gcode";
  layerscan::write_file_atomically(file, layerscan::read_file(kDemo));
  REQUIRE(run_command(kLayerscan + " inject " + shell_quoted(file) + " 2>&1", output) == 0);
  const std::string injected = layerscan::read_file(file);
  std::size_t sweeps = 0, snapshots = 0;
  for (std::size_t at = injected.find("@layerscan sweep "); at != std::string::npos;
       at = injected.find("@layerscan sweep ", at + 1))
    ++sweeps;
  for (std::size_t at = injected.find("@layerscan snapshot"); at != std::string::npos;
       at = injected.find("@layerscan snapshot", at + 1))
    ++snapshots;
  CHECK(sweeps >= 6);  // the reference there and back, and one pass on each of the 5 layers
  CHECK(snapshots == 0);

  // A profile that is not there is named, and the file is left as it was.
  CHECK(run_command(
            kLayerscan + " inject " + shell_quoted(file) + " --config " + shell_quoted(work / "none.json") + " 2>&1",
            output) != 0);
  CHECK_THAT(output, Catch::Contains("none.json"));
  CHECK(layerscan::read_file(file) == injected);
}

TEST_CASE("inject --klipper writes stepped blocks as layerscan.cfg's macro calls", "[cli][inject][klipper]") {
  TempFolder work;
  const auto file = work / "part.gcode";
  layerscan::write_file_atomically(file, layerscan::read_file(kDemo));
  std::string output;
  // The shipped profile sweeps: Klipper's injected mode takes its stepped blocks instead, and says so.
  REQUIRE(run_command(kLayerscan + " inject " + shell_quoted(file) + " --klipper --scan 0,10 2>&1", output) == 0);
  CHECK_THAT(output, Catch::Contains("stepped scans"));
  const std::string injected = layerscan::read_file(file);
  CHECK(injected.find('@') == std::string::npos);
  CHECK_THAT(injected, Catch::Contains("LAYERSCAN_BLOCK LAYER=-1\n") && Catch::Contains("LAYERSCAN_BLOCK LAYER=10\n") &&
                           Catch::Contains("LAYERSCAN_BLOCK_DONE LAYER=0\n"));
  CHECK_THAT(injected, Catch::Contains("M400\n_LAYERSCAN_SNAP LAYER=0 STEP=0\nG4 P300\n"));
  // Sweeps asked for by name are refused rather than changed.
  layerscan::write_file_atomically(file, layerscan::read_file(kDemo));
  CHECK(run_command(kLayerscan + " inject " + shell_quoted(file) + " --klipper --method sweep 2>&1", output) != 0);
  CHECK_THAT(output, Catch::Contains("stepped"));
  CHECK(layerscan::read_file(file) == layerscan::read_file(kDemo));
}
