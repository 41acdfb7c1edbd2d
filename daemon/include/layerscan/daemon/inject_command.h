// `layerscan inject IN.gcode [-o OUT.gcode] [--config FILE] [--estimate]`: adds scan blocks between layers.
// With only a path it edits the file in place atomically (a PrusaSlicer post-processing script).
#pragma once

#include <CLI/CLI.hpp>

namespace layerscan::daemon {

void add_inject_command(CLI::App& app);  // inject_command.cc

}  // namespace layerscan::daemon
