// Planning the scan block injected at a layer boundary: retract what is not retracted yet, lift to the top of
// the print + clearance (never lower, never above max Z), step the laser line across the printed region along
// the scan axis (nozzle = laser position - laser offset, clamped to the bed), in as many passes side by side as
// the region's width across the scan axis needs, `M400` and an `@layerscan snapshot` marker at each step, then
// return, lower, unretract and restore G90/G91, M82/M83, G20/G21, feedrate and E.
//
// Block layout (absolute coordinates inside; every number that restores state is written exactly):
//   @layerscan begin layer=12 z=2.6 steps=41 scan_z=7.6
//   G90 / M83 / G1 E-r F2700 (or G10) / G1 Z7.6 / G1 X.. Y.. / { G1 X.. ; M400 ; @layerscan snapshot ... }
//   G1 X<saved> Y<saved> / G1 Z<saved> / G1 E<r> (or G11) / G92 E<saved> if inexact / G91? / M82? / G20? /
//   G1 F<saved> / @layerscan end
// A sweep block (method sweep) has the same frame; instead of steps, per pass:
//   G1 X<from> Y<from> F<travel> / M400 /
//   @layerscan sweep layer=12 pass=0 x=.. y=.. z=7.6 to_x=.. to_y=.. speed=30 accel=500 spacing=1 ... /
//   G1 X<to> Y<to> F<speed> / @layerscan sweep_end layer=12 pass=0 x=<to> y=<to> z=7.6
// and its begin marker says `passes=N method=sweep` (steps=0). A host that does not know the markers just runs
// the moves; one that does streams the camera between `sweep` and `sweep_end` (print_job_run.cc).
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/common/bed_axis.h"
#include "layerscan/common/scan_layer.h"
#include "layerscan/gcode/machine_state.h"
#include "layerscan/gcode/sweep.h"
#include "layerscan/gcode/toolpath.h"

namespace layerscan {
class ConfigNode;
}

namespace layerscan::gcode {

// Which layers are scanned: a layer is scanned when any rule selects it, unless it is skipped as unchanged.
struct ScanSchedule {
  int every_n_layers = 1;      // layers 0, N, 2N, ... (0 = rule off)
  double every_mm = 0.0;       // the first layer at or above each multiple of H mm (0 = off)
  int first_layers = 0;        // always the first K layers
  std::vector<int> layers;     // explicit 0-based layer indices
  bool include_last = true;    // the finished part
  bool skip_unchanged = true;  // a layer that deposited nothing (empty layer) leaves the region unchanged
  // > 0: the layers are chosen so that the scans add at most this fraction of the print time (scan_budget.h,
  // applied by inject_scans, which needs the whole file); the rules above are then not used.
  double overhead_budget = 0.0;
  bool selects(int layer_index, int layer_count, double z_mm, double last_scanned_z_mm) const;
};

// How the laser line crosses the part: stop-and-go snapshots (the study's method: every snapshot after a full stop,
// M400 and M114), or continuous sweeps (sweep.h: one constant-velocity pass per strip while the camera streams).
enum class ScanMethod : std::uint8_t { kStepped, kSweep };
std::string_view to_string(ScanMethod method);

struct ScanPlanOptions {
  ScanMethod method = ScanMethod::kStepped;
  SweepSettings sweep;        // "scan_plan.sweep": the camera's stream and the pass timing checks
  double clearance_mm = 5.0;  // scan height above the highest material
  // The camera rides this far above the nozzle tip. With clearance + camera_above_nozzle equal to the scanner's
  // design distance (80 mm for the study's mount) the laser sheet crosses the optical axis on the print's top.
  double camera_above_nozzle_mm = 75.0;
  // > 0: scan with the camera at this height above the bed (the study's fixed 80 mm) instead of top + clearance,
  // as long as the nozzle stays min_clearance_mm above the print; otherwise top + clearance is used.
  double fixed_camera_height_mm = 0.0;
  double min_clearance_mm = 1.0;  // below this (max Z reached) the layer is not scanned
  double step_mm = 1.0;
  // Alternate layer scans step halfway between the multiples of step_mm, so two successive scans together
  // sample the scan axis every step_mm / 2: an edge along it that one scan misses between its profiles (the
  // ledge a layer shift along the scan axis leaves) falls on a profile of the next. Off by default: the defect
  // thresholds were measured on the unstaggered sampling, and the staggered one meets other aliasing of the
  // beads (bench/README.md, "Staggered steps").
  bool stagger_steps = false;
  BedAxis scan_axis = BedAxis::kX;                    // the head steps along it; the laser line lies across it
  std::array<double, 2> laser_offset_mm{40.0, 0.0};   // laser line on the bed relative to the nozzle
  std::array<double, 2> camera_offset_mm{40.0, 0.0};  // camera axis relative to the nozzle (for the markers)
  double margin_mm = 5.0;                             // beyond the printed region along the scan axis
  // What one pass sees across the scan axis (the laser line's length in the camera's field, less some overlap).
  // A region wider than this is scanned in several passes side by side, alternating direction; 0: always one.
  double pass_width_mm = 40.0;
  double travel_feedrate_mm_s = 150.0;
  double step_feedrate_mm_s = 50.0;
  double z_feedrate_mm_s = 5.0;
  double settle_ms = 0.0;        // G4 dwell before each snapshot (0 = none)
  double snapshot_time_s = 0.3;  // what the host needs per snapshot (time estimate only)
  bool reference_scan = true;    // a bed scan before the first layer
  ScanSchedule schedule;

  std::string check() const;
  // Reads the profile's "scan_plan" section (absent: defaults); errors name file and field.
  static ScanPlanOptions from_config(const ConfigNode& scan_plan);
};

struct ScanRequest {
  ScanLayer layer = ScanLayer::reference();
  double layer_z_mm = 0.0;
  BedBox region;          // what the laser must cover (machine XY)
  double top_z_mm = 0.0;  // highest material on the bed
  int scan_number = 0;    // 0-based count of the layer scans before this one (odd ones are staggered)
};

struct ScanStep {
  int index = 0;
  std::array<double, 2> nozzle_mm{};  // machine XY
  std::array<double, 2> laser_mm{};   // where the laser line falls on the bed
};

// One pass of a sweep: a straight move along the scan axis from rest to rest, at constant speed over the laser
// range [laser_low_mm, laser_high_mm] (the region plus margin), with the ramps outside it where the bed allows.
struct ScanPass {
  int index = 0;
  std::array<double, 2> from_mm{};  // nozzle, machine XY: the start of the move (lead-in included)
  std::array<double, 2> to_mm{};    // its end
  double speed_mm_s = 0.0;
  double acceleration_mm_s2 = 0.0;  // the firmware's travel acceleration along the pass (the profile's)
  double laser_low_mm = 0.0;        // along the scan axis, where the laser line must sweep
  double laser_high_mm = 0.0;
  PassMotion motion() const;
};

struct ScanBlock {
  bool valid = false;
  ScanMethod method = ScanMethod::kStepped;
  std::string problem;             // why not valid
  std::vector<std::string> lines;  // G-code to insert, without line endings
  std::vector<ScanStep> steps;     // stepped: one snapshot each
  std::vector<ScanPass> passes;    // sweep: one streamed pass each
  SweepSpeed sweep_speed;          // sweep: the speed and what it gives (spacing, blur)
  double scan_z_mm = 0.0;
  bool clipped = false;  // part of the region is out of reach of the laser (bed edges)
  // The file's G92 offsets where the block runs (machine = logical + offset): positions in the block's markers and
  // steps are machine (bed) positions, its moves and the firmware's M114 logical ones. The begin marker states a
  // non-zero offset as offset_x= offset_y= offset_z=.
  std::array<double, 3> coordinate_offset_mm{0, 0, 0};
};

// `uses_firmware_retraction`: the file retracts with G10/G11, so the block does too.
ScanBlock plan_scan_block(const MachineState& state, const ScanRequest& request, const MachineProfile& profile,
                          const ScanPlanOptions& options, bool uses_firmware_retraction);

// "@layerscan" marker helpers.
constexpr std::string_view kMarkerCommand = "layerscan";
// The value of `key=value` in an `@layerscan` line's arguments, if present.
std::optional<std::string_view> marker_field(const Line& line, std::string_view key);

}  // namespace layerscan::gcode
