// `layerscan calibrate phantom`: registered by add_calibrate_command on the `calibrate` sub-command.
#pragma once

#include <CLI/CLI.hpp>

namespace layerscan::daemon {

void add_calibrate_phantom_subcommand(CLI::App& calibrate);  // calibrate_phantom_command.cc

}  // namespace layerscan::daemon
