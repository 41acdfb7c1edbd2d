// Injecting scan blocks into a G-code file, and proving the result neutral.
//
//   InjectionResult result = inject_scans(text, profile, options);   // throws GcodeError when unsafe
//   NeutralityReport report = verify_injection(text, result.output, profile, options.plan);
//   if (!report.neutral) ...;  // never write it
//
// A file is refused (GcodeError naming the line) when it was injected already, has no layers, moves outside the
// machine, or reaches a scanned layer boundary without homing or with an unknown head position.
#pragma once

#include <cstddef>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/gcode/machine_state.h"
#include "layerscan/gcode/scan_budget.h"
#include "layerscan/gcode/scan_plan.h"
#include "layerscan/gcode/toolpath.h"

namespace layerscan::gcode {

struct InjectionOptions {
  ScanPlanOptions plan;
  AnalysisOptions analysis;
};

struct PlannedScan {
  ScanLayer layer = ScanLayer::reference();
  std::size_t before_line = 0;  // 1-based line of the original file the block precedes (line_count + 1: at the end)
  double layer_z_mm = 0.0;
  double scan_z_mm = 0.0;
  std::size_t step_count = 0;
  bool clipped = false;
  // The block itself, as plan_scan_block returned it: its G-code lines (in `output` before `before_line`) and
  // its steps. A host that runs the blocks through its own link takes them from here, not from `output`.
  ScanBlock block;
  // A sweep's stepped twin over the same region: what the host runs instead when a pass's timing fails.
  std::optional<ScanBlock> fallback;
};

struct InjectionResult {
  std::string output;
  PrintAnalysis analysis;
  std::vector<PlannedScan> scans;    // in file order, the reference first
  std::vector<std::string> skipped;  // "layer 7: nothing printed to scan", ...
  std::size_t step_count = 0;        // stepped snapshots
  std::size_t pass_count = 0;        // sweep passes
  std::optional<BudgetPlan> budget;  // the layers chosen within schedule.overhead_budget, when it is set
  // One line: "125 layers (PrusaSlicer markers), 126 scans incl. reference, 6912 steps" (sweeps: "..., 130
  // passes at 30 mm/s, 1 mm apart").
  std::string summary() const;
};

InjectionResult inject_scans(std::string_view text, const MachineProfile& profile, const InjectionOptions& options);

struct NeutralityReport {
  bool neutral = false;
  std::vector<std::string> problems;  // each names the line it concerns
  std::size_t block_count = 0;
  std::size_t snapshot_count = 0;
  std::size_t pass_count = 0;           // sweep passes
  std::size_t scanned_layer_count = 0;  // distinct layers (reference excluded) with snapshot markers
  double lowest_clearance_mm = 0.0;     // smallest (Z - highest material) over every XY move inside blocks
  std::size_t layer_count = 0;
};

// Executes both files with the machine model: the original lines must come back verbatim, the state before
// every original line must be the same, every layer must extrude exactly the same segments, and each block
// must stay inside the bed, move in XY only above the print (+ min clearance) and carry its snapshot markers.
NeutralityReport verify_injection(std::string_view original, std::string_view injected, const MachineProfile& profile,
                                  const ScanPlanOptions& plan);

}  // namespace layerscan::gcode
