// A machine state for the scan planner's tests: homed, position known at (x, y, z), E at 12.5.
#pragma once

#include "layerscan/gcode/machine_state.h"

namespace layerscan::gcode::testing {

inline MachineState homed_at(double x, double y, double z) {
  MachineState state;
  state.homed = {true, true, true};
  state.position_known = {true, true, true, true};
  state.position = {x, y, z, 12.5};
  return state;
}

}  // namespace layerscan::gcode::testing
