// Where Marlin's logical position (what M114 reports) ends up after a stream of commands: the expected values of
// the printer-link tests and soak. Deliberately a model of its own, not gcode::Machine, which the virtual
// firmware executes through: only what moves the logical position (G0-G3 to their end points, G28, G90/G91,
// M82/M83, G92, G20/G21); no machine offsets, no software endstops (the tests stay inside the machine).
#pragma once

#include <string_view>

namespace layerscan::testing {

class ExpectedPosition {
 public:
  // One command as the firmware executes it (no line number, checksum or comment).
  void apply(std::string_view command);

  double x_mm = 0.0;
  double y_mm = 0.0;
  double z_mm = 0.0;
  double e_mm = 0.0;

 private:
  bool relative_xyz_ = false;
  bool relative_e_ = false;
  double units_mm_ = 1.0;
};

}  // namespace layerscan::testing
