// Klipper's injected scan blocks: the markers become layerscan.cfg's macro calls and a dwell per frame, and the
// blocks come out again to leave the slicer's file byte for byte.
#include "layerscan/gcode/klipper_blocks.h"

#include <catch2/catch.hpp>

#include "layerscan/common/error.h"

using layerscan::gcode::klipper_injected;
using layerscan::gcode::strip_klipper_blocks;

namespace {
const std::string kOriginal = ";LAYER_CHANGE\nG1 Z0.3\nG1 X10 Y10 E1\n";
const std::string kInjected =
    "@layerscan begin layer=reference z=0 steps=2 scan_z=5\n"
    "G90\nG1 X43 Y110 F9000\nM400\n"
    "@layerscan snapshot layer=reference step=0 x=43 y=110 z=5\n"
    "G1 X44 Y110 F3000\nM400\n"
    "@layerscan snapshot layer=reference step=1 x=44 y=110 z=5\n"
    "G1 X0 Y0 F9000\n"
    "@layerscan end layer=reference\n" +
    kOriginal +
    "@layerscan begin layer=0 z=0.3 steps=1 scan_z=5.3\nM400\n"
    "@layerscan snapshot layer=0 step=0 x=43 y=110 z=5.3\n"
    "@layerscan end layer=0\n";
}  // namespace

TEST_CASE("Klipper blocks call layerscan.cfg's macros and dwell for each frame", "[klipper]") {
  const std::string klipper = klipper_injected(kInjected, 0.3);
  CHECK(klipper.find('@') == std::string::npos);  // Klipper would refuse "@layerscan" as an unknown command
  CHECK(klipper.find("; layerscan begin layer=reference z=0 steps=2 scan_z=5\nLAYERSCAN_BLOCK LAYER=-1\n") == 0);
  CHECK(klipper.find("M400\n_LAYERSCAN_SNAP LAYER=-1 STEP=1\nG4 P300\n") != std::string::npos);
  CHECK(klipper.find("LAYERSCAN_BLOCK_DONE LAYER=0\n; layerscan end layer=0\n") != std::string::npos);
  const std::optional<std::string> original = strip_klipper_blocks(klipper);
  REQUIRE(original);
  CHECK(*original == kOriginal);
  CHECK_FALSE(strip_klipper_blocks(kOriginal));
}

TEST_CASE("Klipper blocks refuse sweeps, unreadable markers and blocks that do not end", "[klipper]") {
  CHECK_THROWS_AS(klipper_injected("@layerscan sweep layer=0 pass=0 x=1\n", 0.3), layerscan::GcodeError);
  CHECK_THROWS_WITH(klipper_injected("G28\n@layerscan what\n", 0.3), Catch::Contains("line 2"));
  CHECK_THROWS_WITH(strip_klipper_blocks("G28\n; layerscan begin layer=0\nG1 X1\n"), Catch::Contains("line 2"));
  CHECK_THROWS_AS(strip_klipper_blocks("; layerscan end layer=0\n"), layerscan::GcodeError);
}
