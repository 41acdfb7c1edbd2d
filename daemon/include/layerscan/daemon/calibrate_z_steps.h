// `layerscan calibrate z-steps`: registered by add_calibrate_command on the `calibrate` sub-command.
#pragma once

#include <CLI/CLI.hpp>

namespace layerscan::daemon {

void add_calibrate_z_steps_subcommand(CLI::App& calibrate);  // calibrate_z_steps_command.cc

}  // namespace layerscan::daemon
