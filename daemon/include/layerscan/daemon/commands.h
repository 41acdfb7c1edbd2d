// The `layerscan` sub-commands. Each add_*_command registers its options on the app and the action that runs
// it; main.cc only calls these. Actions throw layerscan::Error for bad input; main prints it and exits 1.
#pragma once

#include <CLI/CLI.hpp>

namespace layerscan::daemon {

void add_extract_command(CLI::App& app);         // extract_command.cc
void add_calibrate_command(CLI::App& app);       // calibrate_command.cc: `calibrate camera`, `calibrate phantom`
void add_replay_command(CLI::App& app);          // replay_command.cc
void add_sample_command(CLI::App& app);          // sample_command.cc
void add_print_commands(CLI::App& app);          // print_command.cc: `print`, `demo`
void add_proxy_command(CLI::App& app);           // proxy_command.cc
void add_serve_command(CLI::App& app);           // serve_command.cc (with --moonraker: moonraker_agent.cc)
void add_virtual_camera_command(CLI::App& app);  // virtual_camera_command.cc: the virtual head on a real Klipper

}  // namespace layerscan::daemon
