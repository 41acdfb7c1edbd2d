// Scan blocks for Klipper's injected mode (integrations/klipper/layerscan.cfg): the planner's "@layerscan" markers,
// which Marlin-speaking hosts handle themselves and Klipper would refuse as unknown commands, become comments and
// calls of layerscan.cfg's macros, so that a print runs its scans without ever being paused:
//
//   @layerscan begin layer=L ...       ; layerscan begin layer=L ...      + LAYERSCAN_BLOCK LAYER=n
//   @layerscan snapshot layer=L step=S _LAYERSCAN_SNAP LAYER=n STEP=S      + G4 P<dwell ms>  (after the block's M400)
//   @layerscan end layer=L             LAYERSCAN_BLOCK_DONE LAYER=n       + ; layerscan end layer=L
//
// n is the bridge's layer index (-1: the reference bed scan). The macros call the daemon only while it is
// connected (_LAYERSCAN.armed), and the dwell holds the head still for the frame.
#pragma once

#include <optional>
#include <string>

namespace layerscan::gcode {

// `injected` is `layerscan inject`'s stepped output. Throws GcodeError naming the line for a sweep block (the
// agent captures one frame per step) or a marker it cannot read.
std::string klipper_injected(const std::string& injected, double dwell_s);

// The file without its Klipper blocks (each "; layerscan begin" line through its "; layerscan end" line), which is
// the file as the slicer wrote it; nullopt when the file has none. Throws GcodeError naming the line of a block
// that does not end.
std::optional<std::string> strip_klipper_blocks(const std::string& text);

}  // namespace layerscan::gcode
