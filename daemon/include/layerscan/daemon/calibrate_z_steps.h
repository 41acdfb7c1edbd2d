// `layerscan calibrate z-steps` (registered by add_calibrate_command on the `calibrate` sub-command), and the
// procedure itself, which the service also runs on demand (POST /api/layerscan/calibration/z-steps).
#pragma once

#include <CLI/CLI.hpp>
#include <Eigen/Core>
#include <cstddef>
#include <functional>
#include <optional>

#include "layerscan/daemon/print_job.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/z_step_calibration.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/serial_port.h"

namespace layerscan::daemon {

// Where and how the head is held over the bare bed.
struct ZStepPlan {
  double from_mm = 2.0;                  // lowest nozzle Z
  double to_mm = 27.0;                   // highest nozzle Z
  int levels = 11;                       // nozzle heights from to_mm down to from_mm, evenly spaced
  int positions = 6;                     // head positions 1 mm apart along the scan axis at each height
  std::optional<Eigen::Vector2d> at_mm;  // nozzle X, Y; empty: the camera over the bed's centre
  bool home = true;                      // G28 first
};

struct ZStepRun {
  inspect::ZStepFit fit;
  inspect::Calibration calibration;  // camera, laser_plane, head and provenance (levels, stated uncertainty)
};

// Throws ConfigError naming the field ("from", "to", "levels", "positions") of a plan that cannot run.
void check_z_step_plan(const ZStepPlan& plan, double max_z_mm);

// Homes (unless told not to), holds the head at every height and position, takes a frame at each once M114 says
// the head stands there, and fits (inspect/z_step_calibration.h). `settings` gives the machine, the scan plan (the
// camera's offset, the scan axis, feed rates) and the scanner the profile describes (the start of the fit).
// Throws ConfigError for a bad plan, PrinterError/CameraError from the link, DataError when the frames cannot
// determine the fit.
ZStepRun run_z_step_calibration(printer::SerialPort& link, printer::Camera& camera, const PrintJobSettings& settings,
                                const ZStepPlan& plan,
                                const std::function<void(std::size_t, std::size_t)>& progress = {});

void add_calibrate_z_steps_subcommand(CLI::App& calibrate);  // calibrate_z_steps_command.cc

}  // namespace layerscan::daemon
