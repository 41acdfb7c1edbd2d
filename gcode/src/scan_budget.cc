#include "layerscan/gcode/scan_budget.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <map>
#include <sstream>

#include "layerscan/common/check.h"
#include "layerscan/common/enum_names.h"
#include "layerscan/common/text.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/gcode/time_estimate.h"

namespace layerscan::gcode {
namespace {

constexpr EnumNames<ScanReason, 6> kScanReasonNames{{{
    {ScanReason::kFirstLayer, "first layer"},
    {ScanReason::kLastLayer, "last layer"},
    {ScanReason::kFinishesSurface, "finishes a surface"},
    {ScanReason::kOverBridge, "over a bridge"},
    {ScanReason::kOverhang, "overhang"},
    {ScanReason::kSpacing, "spacing"},
}}};
static_assert(kScanReasonNames.one_to_one());

bool contains_word(std::string_view name, std::string_view word) {
  std::string lower(name);
  std::transform(lower.begin(), lower.end(), lower.begin(), [](unsigned char c) { return std::tolower(c); });
  return lower.find(word) != std::string::npos;
}

// PrusaSlicer "Solid infill", "Top solid infill"; Cura "SKIN"; OrcaSlicer/Bambu "Top surface", "Bottom surface".
bool is_solid_feature(std::string_view name) {
  return contains_word(name, "solid infill") || contains_word(name, "skin") || contains_word(name, "surface") ||
         contains_word(name, "ironing");
}

double cost_of(const std::map<int, ScanReason>& chosen, const std::vector<double>& scan_s) {
  double total = 0.0;
  for (const auto& [layer, reason] : chosen) total += scan_s[static_cast<std::size_t>(layer)];
  return total;
}

// The scannable layer nearest to `target` strictly between `low` and `high`, or -1.
int nearest_scannable(const std::vector<double>& scan_s, int target, int low, int high) {
  for (int distance = 0; distance < high - low; ++distance) {
    for (int candidate : {target - distance, target + distance}) {
      if (candidate > low && candidate < high && scan_s[static_cast<std::size_t>(candidate)] >= 0) return candidate;
    }
  }
  return -1;
}

// `chosen` with evenly spaced layers added wherever two scans are more than `gap` layers apart.
std::map<int, ScanReason> with_spacing(const std::map<int, ScanReason>& chosen, const std::vector<double>& scan_s,
                                       int gap) {
  std::map<int, ScanReason> result = chosen;
  int previous = -1;
  for (const auto& [layer, reason] : chosen) {
    if (previous >= 0 && layer - previous > gap) {
      const int distance = layer - previous;
      const int inserts = (distance + gap - 1) / gap - 1;
      for (int j = 1; j <= inserts; ++j) {
        const int target = previous + j * distance / (inserts + 1);
        const int pick = nearest_scannable(scan_s, target, previous, layer);
        if (pick >= 0) result.emplace(pick, ScanReason::kSpacing);
      }
    }
    previous = layer;
  }
  return result;
}

// The smallest gap (from `from` up) whose even spacing around `anchors` fits the budget; -1 if the anchors alone
// do not.
int closest_spacing(const std::map<int, ScanReason>& anchors, const std::vector<double>& scan_s, double budget_s,
                    int from) {
  if (cost_of(anchors, scan_s) > budget_s) return -1;
  const int n = static_cast<int>(scan_s.size());
  for (int gap = std::max(1, from); gap < n; ++gap) {
    if (cost_of(with_spacing(anchors, scan_s, gap), scan_s) <= budget_s) return gap;
  }
  return std::max(1, n);
}

std::string percent_of(double part_s, double whole_s) {
  return format_trimmed(whole_s > 0 ? 100.0 * part_s / whole_s : 0.0, 1) + " %";
}

}  // namespace

std::string_view to_string(ScanReason reason) { return kScanReasonNames.name(reason); }

std::vector<LayerInterest> classify_layers(const PrintAnalysis& analysis) {
  const std::size_t n = analysis.layers.size();
  std::vector<bool> solid(n, false), bridge(n, false), overhang(n, false);
  std::vector<int> kind(analysis.feature_names.size(), 0);  // 1 solid, 2 bridge, 3 overhang
  for (std::size_t f = 0; f < analysis.feature_names.size(); ++f) {
    const std::string& name = analysis.feature_names[f];
    if (contains_word(name, "bridge")) {
      kind[f] = 2;
    } else if (contains_word(name, "overhang")) {
      kind[f] = 3;
    } else if (is_solid_feature(name)) {
      kind[f] = 1;
    }
  }
  for (std::size_t i = 0; i < n; ++i) {
    const Layer& layer = analysis.layers[i];
    const std::size_t end = std::min(layer.segment_end, analysis.segments.size());
    for (std::size_t s = layer.segment_begin; s < end; ++s) {
      const std::uint16_t feature = analysis.segments[s].feature;
      if (feature >= kind.size()) continue;
      solid[i] = solid[i] || kind[feature] == 1;
      bridge[i] = bridge[i] || kind[feature] == 2;
      overhang[i] = overhang[i] || kind[feature] == 3;
    }
  }
  std::vector<LayerInterest> interest(n);
  for (std::size_t i = 0; i < n; ++i) {
    interest[i].finishes_surface = solid[i] && (i + 1 == n || !solid[i + 1]);
    interest[i].over_bridge = bridge[i] || (i > 0 && bridge[i - 1]);
    interest[i].overhang = overhang[i];
  }
  return interest;
}

void choose_budgeted_layers(const std::vector<double>& scan_s, const std::vector<LayerInterest>& interest,
                            double budget_s, BudgetPlan& plan) {
  LAYERSCAN_CHECK(interest.size() == scan_s.size(), "one interest per layer cost");
  const int n = static_cast<int>(scan_s.size());
  std::vector<int> scannable;
  for (int i = 0; i < n; ++i) {
    if (scan_s[static_cast<std::size_t>(i)] >= 0) scannable.push_back(i);
  }
  plan.layer_count = n;
  plan.scannable_count = static_cast<int>(scannable.size());
  plan.layers.clear();
  if (scannable.empty()) {
    plan.left_out.push_back("no layer can be scanned");
    return;
  }
  std::map<int, ScanReason> chosen{{scannable.front(), ScanReason::kFirstLayer}};
  chosen.emplace(scannable.back(), ScanReason::kLastLayer);
  const double fixed_s = cost_of(chosen, scan_s);
  if (fixed_s > budget_s) {
    plan.left_out.push_back("the first and the last layer take " + format_duration(fixed_s) + " (" +
                            percent_of(fixed_s, plan.print_s) + " of the print), more than the budget leaves for " +
                            "layer scans: no other layer is scanned");
  } else {
    // The closest even spacing the budget affords with only the first and last layer, then the layers where
    // defects show, in the order they are served, each as long as the spacing stays within a quarter of that
    // (a surface finished next to the first layer is not worth doubling the detection delay of the rest).
    const int spacing_alone = closest_spacing(chosen, scan_s, budget_s, 1);
    const int tolerated = spacing_alone + std::max(1, spacing_alone / 4);
    int spacing = spacing_alone;
    std::map<ScanReason, int> unserved;
    for (ScanReason reason : {ScanReason::kFinishesSurface, ScanReason::kOverBridge, ScanReason::kOverhang}) {
      for (int layer : scannable) {
        const LayerInterest& offer = interest[static_cast<std::size_t>(layer)];
        const bool wants = reason == ScanReason::kFinishesSurface ? offer.finishes_surface
                           : reason == ScanReason::kOverBridge    ? offer.over_bridge
                                                                  : offer.overhang;
        if (!wants || chosen.count(layer)) continue;
        std::map<int, ScanReason> trial = chosen;
        trial.emplace(layer, reason);
        const int trial_spacing = closest_spacing(trial, scan_s, budget_s, spacing);
        if (trial_spacing > 0 && trial_spacing <= tolerated) {
          chosen = std::move(trial);
          spacing = trial_spacing;
        } else {
          ++unserved[reason];
        }
      }
    }
    chosen = with_spacing(chosen, scan_s, spacing);
    for (const auto& [reason, count] : unserved) {
      plan.left_out.push_back(std::to_string(count) + " layer" + (count == 1 ? "" : "s") + " (" +
                              std::string(to_string(reason)) + ") beyond the budget");
    }
  }
  int previous = -1, worst = 0, gaps = 0, gap_sum = 0;
  for (const auto& [layer, reason] : chosen) {
    plan.layers.push_back({layer, reason, scan_s[static_cast<std::size_t>(layer)]});
    if (previous >= 0) {
      worst = std::max(worst, layer - previous);
      gap_sum += layer - previous;
      ++gaps;
    }
    previous = layer;
  }
  plan.worst_gap_layers = worst;
  plan.average_gap_layers = gaps > 0 ? static_cast<double>(gap_sum) / gaps : 0.0;
}

ScanSchedule BudgetPlan::schedule() const {
  ScanSchedule schedule;
  schedule.every_n_layers = 0;
  schedule.every_mm = 0.0;
  schedule.first_layers = 0;
  schedule.include_last = false;
  for (const BudgetedLayer& layer : layers) schedule.layers.push_back(layer.layer_index);
  return schedule;
}

std::string BudgetPlan::summary() const {
  std::ostringstream out;
  out << "budget " << format_trimmed(100.0 * fraction, 1) << " %: " << layers.size() << " of " << layer_count
      << " layers scanned, " << percent_of(scan_s, print_s) << " of " << format_duration(print_s);
  if (layers.size() > 1) {
    out << "; gaps " << worst_gap_layers << " layer" << (worst_gap_layers == 1 ? "" : "s") << " at most, "
        << format_trimmed(average_gap_layers, 1) << " on average";
  }
  for (const std::string& line : left_out) out << "; left out: " << line;
  return out.str();
}

BudgetPlan plan_scan_budget(std::string_view text, const MachineProfile& profile, const InjectionOptions& options,
                            double fraction) {
  InjectionOptions every = options;
  every.plan.schedule = ScanSchedule{};
  every.plan.schedule.skip_unchanged = options.plan.schedule.skip_unchanged;
  const InjectionResult injected = inject_scans(text, profile, every);
  const double snapshot_s = options.plan.snapshot_time_s;
  const TimeEstimate plain = estimate_print_time(text, profile, snapshot_s);
  const TimeEstimate scanned = estimate_print_time(injected.output, profile, snapshot_s);
  LAYERSCAN_CHECK(scanned.scan_block_s.size() == injected.scans.size(), "one timed block per planned scan");

  BudgetPlan plan;
  plan.fraction = fraction;
  plan.print_s = plain.total_s;
  plan.budget_s = fraction * plan.print_s;
  std::vector<double> scan_s(injected.analysis.layers.size(), -1.0);
  for (std::size_t k = 0; k < injected.scans.size(); ++k) {
    const ScanLayer& layer = injected.scans[k].layer;
    if (layer.is_reference()) {
      plan.reference_s = scanned.scan_block_s[k];
    } else if (static_cast<std::size_t>(layer.index()) < scan_s.size()) {
      scan_s[static_cast<std::size_t>(layer.index())] = scanned.scan_block_s[k];
    }
  }
  if (plan.reference_s > plan.budget_s) {
    plan.left_out.push_back("the reference bed scan alone takes " + format_duration(plan.reference_s) + " (" +
                            percent_of(plan.reference_s, plan.print_s) + " of the print)");
  }
  // The injector keeps no segments; the features come from a second pass that does.
  AnalysisOptions with_segments = options.analysis;
  with_segments.keep_segments = true;
  const PrintAnalysis features = analyze_print(text, profile, with_segments);
  LAYERSCAN_CHECK(features.layers.size() == scan_s.size(), "the same layers in both passes");
  choose_budgeted_layers(scan_s, classify_layers(features), std::max(0.0, plan.budget_s - plan.reference_s), plan);
  plan.scan_s = plan.reference_s;
  for (const BudgetedLayer& layer : plan.layers) plan.scan_s += layer.scan_s;
  return plan;
}

}  // namespace layerscan::gcode
