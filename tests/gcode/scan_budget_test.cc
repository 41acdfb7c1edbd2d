#include "layerscan/gcode/scan_budget.h"

#include <catch2/catch.hpp>
#include <set>
#include <string>

#include "layerscan/common/atomic_file.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/gcode/time_estimate.h"
#include "shared_corpus.h"

using namespace layerscan::gcode;

namespace {

std::set<int> chosen_layers(const BudgetPlan& plan) {
  std::set<int> layers;
  for (const BudgetedLayer& layer : plan.layers) layers.insert(layer.layer_index);
  return layers;
}

double chosen_cost(const BudgetPlan& plan) {
  double total = 0.0;
  for (const BudgetedLayer& layer : plan.layers) total += layer.scan_s;
  return total;
}

}  // namespace

TEST_CASE("scan budget: every reason has its own name", "[gcode][budget]") {
  CHECK(to_string(ScanReason::kFirstLayer) == "first layer");
  CHECK(to_string(ScanReason::kFinishesSurface) == "finishes a surface");
  CHECK(to_string(ScanReason::kSpacing) == "spacing");
}

TEST_CASE("scan budget: first, last and the closest even spacing the budget affords", "[gcode][budget]") {
  const std::vector<double> cost(100, 1.0);
  const std::vector<LayerInterest> interest(100);
  BudgetPlan plan;
  choose_budgeted_layers(cost, interest, 12.0, plan);
  const std::set<int> layers = chosen_layers(plan);
  CHECK(layers.count(0) == 1);
  CHECK(layers.count(99) == 1);
  CHECK(chosen_cost(plan) <= 12.0);
  // Every 9 layers costs 12 scans (0, 9, ..., 99); every 8 would cost 14, beyond the budget.
  CHECK(plan.layers.size() == 12);
  CHECK(plan.worst_gap_layers == 9);
  CHECK(plan.average_gap_layers == Approx(99.0 / 11));
  CHECK(plan.left_out.empty());
  for (const BudgetedLayer& layer : plan.layers) {
    if (layer.layer_index != 0 && layer.layer_index != 99) CHECK(layer.reason == ScanReason::kSpacing);
  }
}

TEST_CASE("scan budget: surfaces, bridges and overhangs are served while the spacing stays close", "[gcode][budget]") {
  std::vector<double> cost(60, 1.0);
  std::vector<LayerInterest> interest(60);
  interest[20].finishes_surface = true;
  interest[33].over_bridge = true;
  interest[41].overhang = true;
  cost[5] = -1;  // nothing printed there: cannot be scanned
  BudgetPlan plan;
  choose_budgeted_layers(cost, interest, 8.0, plan);
  const std::set<int> layers = chosen_layers(plan);
  CHECK(layers.count(20) == 1);
  CHECK(layers.count(33) == 1);
  CHECK(layers.count(41) == 1);
  CHECK(layers.count(5) == 0);
  CHECK(chosen_cost(plan) <= 8.0);
  for (const BudgetedLayer& layer : plan.layers) {
    if (layer.layer_index == 20) CHECK(layer.reason == ScanReason::kFinishesSurface);
    if (layer.layer_index == 33) CHECK(layer.reason == ScanReason::kOverBridge);
    if (layer.layer_index == 41) CHECK(layer.reason == ScanReason::kOverhang);
  }

  SECTION("more interesting layers than the budget affords: the spacing stays close, the rest is named") {
    for (int i = 10; i < 50; i += 2) interest[static_cast<std::size_t>(i)].finishes_surface = true;
    BudgetPlan crowded;
    choose_budgeted_layers(cost, interest, 8.0, crowded);
    CHECK(chosen_cost(crowded) <= 8.0);
    CHECK(crowded.worst_gap_layers <= 11);  // alone: every 9 layers; a quarter more is tolerated
    REQUIRE_FALSE(crowded.left_out.empty());
    CHECK_THAT(crowded.left_out.front(), Catch::Contains("finishes a surface") && Catch::Contains("beyond the budget"));
  }
}

TEST_CASE("scan budget: a print too short for its first and last scan says so", "[gcode][budget]") {
  const std::vector<double> cost(10, 3.0);
  BudgetPlan plan;
  plan.print_s = 60.0;
  choose_budgeted_layers(cost, std::vector<LayerInterest>(10), 3.0, plan);
  CHECK(chosen_layers(plan) == std::set<int>{0, 9});
  REQUIRE(plan.left_out.size() == 1);
  CHECK_THAT(plan.left_out.front(), Catch::Contains("first and the last layer take") && Catch::Contains("10 %"));
}

TEST_CASE("scan budget: on every shared file the injected scans add what the budget allows",
          "[gcode][budget][corpus]") {
  const auto files = testing::corpus_files();
  if (files.empty()) {
    WARN("shared G-code corpus not found at " << testing::corpus_directory() << ": skipped");
    return;
  }
  const MachineProfile profile;
  for (const auto& path : files) {
    INFO(path.filename().string());
    const std::string text = layerscan::read_file(path);
    InjectionOptions options;
    const BudgetPlan plan = plan_scan_budget(text, profile, options, 0.05);
    INFO(plan.summary());
    REQUIRE(plan.layers.size() >= 2);
    // Injected with the plan's schedule, the independent estimate of the whole file agrees with the plan.
    options.plan.schedule = plan.schedule();
    const InjectionResult injected = inject_scans(text, profile, options);
    CHECK(injected.scans.size() == plan.layers.size() + 1);
    const TimeEstimate with = estimate_print_time(injected.output, profile, options.plan.snapshot_time_s);
    CHECK(with.overhead_percent() == Approx(plan.overhead_percent()).epsilon(0.02));
    if (plan.left_out.empty()) CHECK(with.overhead_percent() <= 5.0 + 1e-6);
    // The first layer and the last are scanned, with those reasons.
    CHECK(plan.layers.front().layer_index == 0);
    CHECK(plan.layers.front().reason == ScanReason::kFirstLayer);
    CHECK(plan.layers.back().layer_index == plan.layer_count - 1);
    CHECK(plan.layers.back().reason == ScanReason::kLastLayer);
  }
}

TEST_CASE("scan budget: layers that finish a solid surface and bridges are found from the slicer's features",
          "[gcode][budget][corpus]") {
  const std::filesystem::path box = testing::corpus_directory() / "box_prusa_relE_zhop.gcode";
  if (!std::filesystem::exists(box)) {
    WARN(box << " not found: skipped");
    return;
  }
  const PrintAnalysis analysis = analyze_print(layerscan::read_file(box), MachineProfile{});
  const std::vector<LayerInterest> interest = classify_layers(analysis);
  REQUIRE(interest.size() == analysis.layers.size());
  int surfaces = 0, bridges = 0;
  for (const LayerInterest& layer : interest) {
    surfaces += layer.finishes_surface ? 1 : 0;
    bridges += layer.over_bridge ? 1 : 0;
  }
  // The box: solid bottom layers, sparse infill, one bridge layer and solid layers up to its top.
  CHECK(surfaces >= 2);
  CHECK(interest.back().finishes_surface);
  CHECK(bridges == 2);  // the bridge layer and the one over it
}

TEST_CASE("time estimate: per-block scan times and elapsed time at marks add up", "[gcode][budget]") {
  const std::filesystem::path box = testing::corpus_directory() / "hexnut_prusa_absE.gcode";
  if (!std::filesystem::exists(box)) {
    WARN(box << " not found: skipped");
    return;
  }
  const std::string text = layerscan::read_file(box);
  const MachineProfile profile;
  const InjectionResult injected = inject_scans(text, profile, InjectionOptions{});
  std::vector<std::size_t> marks;
  for (const Layer& layer : injected.analysis.layers) marks.push_back(layer.start_line);
  const TimeEstimate plain = estimate_print_time(text, profile, 0.3, marks);
  REQUIRE(plain.elapsed_at_mark_s.size() == marks.size());
  for (std::size_t i = 1; i < marks.size(); ++i) CHECK(plain.elapsed_at_mark_s[i] >= plain.elapsed_at_mark_s[i - 1]);
  CHECK(plain.elapsed_at_mark_s.back() <= plain.total_s);
  CHECK(plain.scan_block_s.empty());
  const TimeEstimate scanned = estimate_print_time(injected.output, profile, 0.3);
  REQUIRE(scanned.scan_block_s.size() == injected.scans.size());
  double sum = 0.0;
  for (double seconds : scanned.scan_block_s) {
    CHECK(seconds > 0);
    sum += seconds;
  }
  CHECK(sum == Approx(scanned.scan_s));
}
