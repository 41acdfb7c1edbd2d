// Options shared by the commands that process a reference + scan folder pair (replay, calibrate phantom):
// folders, profile, calibration, extraction method, drift, threads.
#pragma once

#include <CLI/CLI.hpp>
#include <string>

#include "layerscan/inspect/replay.h"

namespace layerscan::daemon {

struct ScanSetupArguments {
  std::string reference;
  std::string scan;
  std::string config;       // profile; empty: built-in defaults (the study's geometry)
  std::string calibration;  // optional calibration file replacing the profile's geometry
  std::string method;       // overrides the profile's extraction method
  bool allow_count_mismatch = false;
  bool no_drift = false;
  int threads = 0;
};

void add_scan_setup_options(CLI::App& command, ScanSetupArguments& arguments, bool with_calibration = true);

// Loads the profile and calibration and applies the overrides. Throws layerscan::Error naming the bad input.
inspect::ReplayOptions make_replay_options(const ScanSetupArguments& arguments);

// Logs the profile's warnings (unknown keys) once, as spdlog warnings.
void log_profile_warnings(const inspect::ScannerProfile& profile);

}  // namespace layerscan::daemon
