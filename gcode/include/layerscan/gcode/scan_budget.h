// Choosing the layers to scan within a time budget: the scans may add at most a fraction of the print's own
// time (`scan_plan.schedule.overhead_budget`, e.g. 0.05). The first layer and the last are always scanned; the
// rest of the budget goes to evenly spaced layers, as close together as it allows, and to the layers where
// defects show (the last layer of a solid or top surface, the layers over a bridge, overhang perimeters) as long
// as they leave the spacing within a quarter of what it would be without them. What a scan costs comes from the
// kinematic estimate of the file with a scan block at every layer, so a layer over a wide region costs more than
// one over a small top.
//
//   BudgetPlan plan = plan_scan_budget(text, profile, options, 0.05);
//   options.plan.schedule = plan.schedule();        // explicit layers: inject_scans scans exactly these
// (inject_scans does this itself when the schedule's overhead_budget is set, and keeps the plan in its result)
//   std::puts(plan.summary().c_str());
//   // "budget 5 %: 12 of 125 layers scanned, 4.8 % of 37m 10s; gaps 11 layers at most, 10.4 on average"
#pragma once

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/gcode/machine_state.h"
#include "layerscan/gcode/scan_plan.h"
#include "layerscan/gcode/toolpath.h"

namespace layerscan::gcode {

struct InjectionOptions;

// Why a layer is scanned, in the order the budget serves them.
enum class ScanReason : std::uint8_t { kFirstLayer, kLastLayer, kFinishesSurface, kOverBridge, kOverhang, kSpacing };
std::string_view to_string(ScanReason reason);

// What a layer offers the inspection, from the slicer's feature comments (`;TYPE:` of PrusaSlicer and Cura).
struct LayerInterest {
  bool finishes_surface = false;  // has solid/top infill and the next layer has none (the top of a solid run)
  bool over_bridge = false;       // bridges, or the layer right after a bridge
  bool overhang = false;          // overhang perimeters
};
std::vector<LayerInterest> classify_layers(const PrintAnalysis& analysis);

struct BudgetedLayer {
  int layer_index = 0;
  ScanReason reason = ScanReason::kSpacing;
  double scan_s = 0.0;  // what its block adds, by the estimate
};

struct BudgetPlan {
  double fraction = 0.0;              // of the print time
  double print_s = 0.0;               // the file without scans
  double budget_s = 0.0;              // fraction x print_s
  double reference_s = 0.0;           // the bed scan before the first layer (part of the budget)
  double scan_s = 0.0;                // everything chosen, the reference included
  int layer_count = 0;                // of the print
  int scannable_count = 0;            // layers a block can be planned for
  std::vector<BudgetedLayer> layers;  // ascending
  int worst_gap_layers = 0;           // largest index difference between consecutive scans
  double average_gap_layers = 0.0;
  std::vector<std::string> left_out;  // what the budget could not afford, one line each

  double overhead_percent() const { return print_s > 0 ? 100.0 * scan_s / print_s : 0.0; }
  // An explicit schedule of exactly these layers (no other rule, last layer included by the list).
  ScanSchedule schedule() const;
  std::string summary() const;
};

// Plans with `options` (its schedule is ignored: every layer is costed). Throws GcodeError as inject_scans does.
BudgetPlan plan_scan_budget(std::string_view text, const MachineProfile& profile, const InjectionOptions& options,
                            double fraction);

// The choice itself, from the costs: `scan_s[i]` the block cost of layer i (negative: cannot be scanned),
// `interest[i]` what it offers, `budget_s` what the layer scans may spend (the reference already taken out).
// Fills `plan.layers`, the gaps and `left_out`.
void choose_budgeted_layers(const std::vector<double>& scan_s, const std::vector<LayerInterest>& interest,
                            double budget_s, BudgetPlan& plan);

}  // namespace layerscan::gcode
