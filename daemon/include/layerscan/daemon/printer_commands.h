// The printer-link sub-commands: `layerscan ports`, `layerscan send`, `layerscan virtual-printer`.
#pragma once

#include <CLI/CLI.hpp>

namespace layerscan::daemon {

void add_printer_commands(CLI::App& app);  // printer_commands.cc

}  // namespace layerscan::daemon
