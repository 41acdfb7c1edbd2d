#include "layerscan/gcode/injector.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <set>
#include <sstream>
#include <utility>

#include "layerscan/common/error.h"
#include "layerscan/common/text.h"

namespace layerscan::gcode {
namespace {

std::string at_line(std::size_t line) { return "line " + std::to_string(line) + ": "; }

// What no block may be injected into: a file already injected, lines a firmware would misread, moves off the
// machine, no layers. Throws GcodeError naming the first such line.
void refuse_unsafe(const PrintAnalysis& print, const InjectionOptions& options) {
  if (print.first_layerscan_line > 0) {
    throw GcodeError(at_line(print.first_layerscan_line) +
                     "the file already contains @layerscan blocks; refusing to inject twice");
  }
  if (print.first_over_long_line > 0) {
    throw GcodeError(at_line(print.first_over_long_line) + "over-long line (" + std::to_string(print.over_long_bytes) +
                     " bytes, at most " + std::to_string(options.analysis.parse.max_line_bytes) +
                     "): not G-code a firmware reads; refusing to inject");
  }
  if (print.first_non_finite_line > 0) {
    throw GcodeError(at_line(print.first_non_finite_line) + "\"" + print.non_finite_word +
                     "\" is not a finite number (NaN or Inf), which a firmware would execute; refusing to inject");
  }
  if (print.out_of_bounds_count > 0) {
    std::string message = "moves outside the machine";
    for (const Warning& warning : print.warnings) {
      if (warning.kind == Warning::Kind::kOutOfBounds) {
        message = warning.message;
        break;
      }
    }
    throw GcodeError(at_line(print.first_out_of_bounds_line) + message + " (" +
                     std::to_string(print.out_of_bounds_count) + " such moves); refusing to inject");
  }
  // After the bounds check: a refused arc extrudes nothing, and its line is the better message.
  if (print.layers.empty()) throw GcodeError("no layers found (no slicer markers and no extrusion)");
}

// What a layer's scan covers. A stepped scan: everything printed so far (the study's method). A sweep: across its
// passes, only what this layer printed (the rest is as the earlier scans saw it), which is what makes it cheap on
// tall, narrowing parts; along them, everything printed so far, since a pass is cheap to lengthen (a mm costs
// 1 / speed) and the old material's edges at its ends are what shows a layer shift along the scan axis: the
// layers printed after the head lost its steps are scanned by the same head and look right to it; only what was
// printed before the shift looks moved.
BedBox scan_region(const Layer& layer, const ScanPlanOptions& plan) {
  if (plan.method != ScanMethod::kSweep || layer.bbox.empty()) return layer.bbox_so_far;
  BedBox region = layer.bbox;
  if (plan.scan_axis == BedAxis::kX) {
    region.min_x = std::min(region.min_x, layer.bbox_so_far.min_x);
    region.max_x = std::max(region.max_x, layer.bbox_so_far.max_x);
  } else {
    region.min_y = std::min(region.min_y, layer.bbox_so_far.min_y);
    region.max_y = std::max(region.max_y, layer.bbox_so_far.max_y);
  }
  return region;
}

}  // namespace

std::string InjectionResult::summary() const {
  std::ostringstream out;
  std::size_t references = 0;
  for (const PlannedScan& scan : scans) references += scan.layer.is_reference() ? 1 : 0;
  out << analysis.layers.size() << " layers ("
      << (analysis.source == LayerSource::kMarkers ? std::string(to_string(analysis.dialect)) + " markers"
                                                   : std::string("geometry"))
      << "), " << scans.size() << " scans" << (references > 0 ? " incl. reference" : "") << ", ";
  if (pass_count > 0) {
    const SweepSpeed& speed = scans.front().block.sweep_speed;
    out << pass_count << " passes at " << format_trimmed(speed.speed_mm_s, 1) << " mm/s, "
        << format_trimmed(speed.spacing_mm, 2) << " mm apart";
    if (step_count > 0) out << ", " << step_count << " steps";
  } else {
    out << step_count << " steps";
  }
  if (!skipped.empty()) out << ", " << skipped.size() << " layers skipped";
  if (budget) out << "; " << budget->summary();
  return out.str();
}

InjectionResult inject_scans(std::string_view text, const MachineProfile& profile, const InjectionOptions& options) {
  if (const std::string problems = options.plan.check(); !problems.empty()) {
    throw ConfigError("scan_plan: " + problems);
  }
  if (options.plan.schedule.overhead_budget > 0) {
    // The layers are chosen from the whole file's costs first; then exactly those are injected.
    BudgetPlan plan = plan_scan_budget(text, profile, options, options.plan.schedule.overhead_budget);
    InjectionOptions chosen = options;
    chosen.plan.schedule = plan.schedule();
    InjectionResult result = inject_scans(text, profile, chosen);
    result.budget = std::move(plan);
    return result;
  }
  InjectionResult result;
  AnalysisOptions analysis_options = options.analysis;
  analysis_options.keep_segments = false;
  result.analysis = analyze_print(text, profile, analysis_options);
  const PrintAnalysis& print = result.analysis;
  refuse_unsafe(print, options);

  // Which layers, and where their blocks go: a layer's scan precedes the next layer's first line.
  struct Request {
    ScanRequest scan;
    std::size_t before_line;
  };
  std::map<std::size_t, Request> requests;
  const int layer_count = static_cast<int>(print.layers.size());
  if (options.plan.reference_scan) {
    ScanRequest reference;
    reference.layer = ScanLayer::reference();
    reference.layer_z_mm = 0.0;
    reference.region = print.print_bbox;
    reference.top_z_mm = print.prime_top_z_mm;
    requests[print.layers[0].start_line] = {reference, print.layers[0].start_line};
  }
  double last_scanned_z = 0.0;
  int scan_number = 0;
  for (const Layer& layer : print.layers) {
    if (!options.plan.schedule.selects(layer.index, layer_count, layer.z_mm, last_scanned_z)) continue;
    if (options.plan.schedule.skip_unchanged && layer.segment_count == 0) {
      result.skipped.push_back(ScanLayer::layer(layer.index).label() +
                               ": deposited nothing (region unchanged), not scanned");
      continue;
    }
    std::size_t before = layer.index + 1 < layer_count ? print.layers[layer.index + 1].start_line : print.end_line;
    before = std::max(before, layer.last_extrusion_line + 1);
    if (requests.count(before) > 0) {
      result.skipped.push_back(ScanLayer::layer(layer.index).label() +
                               ": shares its boundary with another scan, not scanned");
      continue;
    }
    ScanRequest request;
    request.layer = ScanLayer::layer(layer.index);
    request.layer_z_mm = layer.z_mm;
    request.region = scan_region(layer, options.plan);
    request.top_z_mm = layer.top_z_so_far_mm;
    request.scan_number = scan_number++;
    requests[before] = {request, before};
    if (std::isfinite(layer.z_mm)) last_scanned_z = layer.z_mm;
  }

  const bool crlf = [&] {
    const std::size_t newline = text.find('\n');
    return newline != std::string_view::npos && newline > 0 && text[newline - 1] == '\r';
  }();
  const char* eol = crlf ? "\r\n" : "\n";
  const bool final_newline = !text.empty() && text.back() == '\n';
  std::string& out = result.output;
  out.reserve(text.size() + requests.size() * 4096);

  Machine machine(profile);
  Line line;
  LineSplitter splitter(text);
  std::string_view view;
  std::size_t number = 0;
  auto emit_block_if_due = [&](std::size_t line_number) {
    const auto it = requests.find(line_number);
    if (it == requests.end()) return;
    const ScanRequest& request = it->second.scan;
    const MachineState& state = machine.state();
    if (!state.all_homed()) {
      throw GcodeError(at_line(line_number) + request.layer.label() +
                       ": the axes are not homed here (no G28 before it); refusing to move the head");
    }
    if (!state.xyz_known() || !state.position_known[kE]) {
      const std::size_t lost = machine.position_lost_line();
      throw GcodeError(at_line(line_number) + request.layer.label() + ": the head position is unknown" +
                       (lost > 0 ? " (since line " + std::to_string(lost) + ")" : std::string()) +
                       "; refusing to move the head");
    }
    ScanBlock block = plan_scan_block(state, request, profile, options.plan, print.uses_firmware_retraction);
    if (!block.valid) {
      result.skipped.push_back(request.layer.label() + ": " + block.problem + ", not scanned");
      return;
    }
    for (const std::string& block_line : block.lines) {
      out += block_line;
      out += eol;
    }
    PlannedScan planned;
    if (block.method == ScanMethod::kSweep) {
      ScanPlanOptions stepped = options.plan;
      stepped.method = ScanMethod::kStepped;
      ScanBlock twin = plan_scan_block(state, request, profile, stepped, print.uses_firmware_retraction);
      if (twin.valid) planned.fallback = std::move(twin);
    }
    planned.layer = request.layer;
    planned.before_line = line_number;
    planned.layer_z_mm = request.layer_z_mm;
    planned.scan_z_mm = block.scan_z_mm;
    planned.step_count = block.steps.size();
    planned.clipped = block.clipped;
    planned.block = std::move(block);
    result.step_count += planned.step_count;
    result.pass_count += planned.block.passes.size();
    result.scans.push_back(std::move(planned));
  };
  while (splitter.next(view, number)) {
    emit_block_if_due(number);
    parse_line(view, line, options.analysis.parse);
    machine.execute(line, number);
    out.append(view);
    if (number < print.line_count || final_newline) out += eol;
  }
  if (requests.count(number + 1) > 0) {
    if (!final_newline && !text.empty()) out += eol;
    emit_block_if_due(number + 1);
  }
  return result;
}

namespace {

// verify_injection's walk: the original and the injected file side by side, each run through its own Machine.
// Between two original lines the injected file may hold @layerscan blocks; each must be a self-contained scan
// that leaves the machine state as it found it.
class NeutralityWalk {
 public:
  static constexpr double kTolerance = 1e-6;

  NeutralityWalk(std::string_view injected, const MachineProfile& profile, const ScanPlanOptions& plan,
                 NeutralityReport& report)
      : profile_(profile), plan_(plan), report_(report), reference_(profile), candidate_(profile) {
    LineSplitter splitter(injected);
    std::string_view view;
    std::size_t number = 0;
    while (splitter.next(view, number)) injected_lines_.push_back(view);
    report_.lowest_clearance_mm = std::numeric_limits<double>::infinity();
  }

  void problem(std::string text) {
    if (report_.problems.size() < 50) report_.problems.push_back(std::move(text));
  }

  // Every original line must come through unchanged, and run the same in both machines.
  void walk(std::string_view original) {
    LineSplitter splitter(original);
    std::string_view view;
    std::size_t number = 0;
    while (splitter.next(view, number)) {
      run_blocks(number);
      if (j_ >= injected_lines_.size() || injected_lines_[j_] != view) {
        problem("original line " + std::to_string(number) + " is missing or changed in the injected file");
        break;
      }
      ++j_;
      parse_line(view, line_);
      const Move& move = reference_.execute(line_, number);
      if ((move.kind == Move::Kind::kLinear || move.kind == Move::Kind::kArc) && move.e_filament_mm > 0 &&
          (move.from[kX] != move.to[kX] || move.from[kY] != move.to[kY] || move.kind == Move::Kind::kArc)) {
        top_z_ = have_top_ ? std::max({top_z_, move.from[kZ], move.to[kZ]}) : std::max(move.from[kZ], move.to[kZ]);
        have_top_ = true;
      }
      candidate_.execute(line_, number);
    }
    run_blocks(number + 1);
    if (j_ < injected_lines_.size()) problem("injected file has extra lines after the original's end");
    const std::string final_differences = describe_differences(reference_.state(), candidate_.state());
    if (!final_differences.empty()) problem("end of file: state differs: " + final_differences);
  }

  std::size_t scanned_layer_count() const { return scanned_layers_.size(); }

 private:
  // The blocks at the injected file's current line, before the original's line before_line.
  void run_blocks(std::size_t before_line) {
    while (j_ < injected_lines_.size()) {
      parse_line(injected_lines_[j_], other_);
      const auto begin = marker_field(other_, "layer");
      if (!(other_.kind == LineKind::kHostCommand && other_.name == kMarkerCommand &&
            other_.arguments.rfind("begin", 0) == 0 && begin)) {
        return;
      }
      run_block(std::string(*begin), before_line);
    }
  }

  // One block, from its begin marker (the current line) to its end marker.
  void run_block(const std::string& layer, std::size_t before_line) {
    ++report_.block_count;
    const std::size_t declared_steps =
        static_cast<std::size_t>(std::atoll(std::string(marker_field(other_, "steps").value_or("0")).c_str()));
    const std::size_t declared_passes =
        static_cast<std::size_t>(std::atoll(std::string(marker_field(other_, "passes").value_or("0")).c_str()));
    std::size_t snapshots = 0;
    std::size_t sweeps = 0;
    const std::size_t block_start = j_ + 1;
    ++j_;
    bool closed = false;
    const MachineState& resume = reference_.state();
    while (j_ < injected_lines_.size()) {
      parse_line(injected_lines_[j_], other_);
      const std::size_t injected_number = j_ + 1;
      ++j_;
      if (other_.kind == LineKind::kHostCommand && other_.name == kMarkerCommand) {
        if (other_.arguments.rfind("end", 0) == 0) {
          closed = true;
          break;
        }
        if (other_.arguments.rfind("snapshot", 0) == 0) {
          ++snapshots;
          check_snapshot_marker(layer, injected_number);
        }
        if (other_.arguments.rfind("sweep ", 0) == 0) {
          ++sweeps;
          check_sweep_marker(layer, injected_number);
        }
        continue;
      }
      if (other_.kind == LineKind::kInvalid) {
        problem("injected line " + std::to_string(injected_number) + ": block line is not valid G-code");
      }
      const Move& move = candidate_.execute(other_, injected_number);
      if (move.kind != Move::Kind::kNone) check_block_move(move, injected_number, resume);
    }
    if (!closed) problem("injected line " + std::to_string(block_start) + ": block without @layerscan end");
    if (snapshots + sweeps == 0 || snapshots != declared_steps || sweeps != declared_passes) {
      problem("injected line " + std::to_string(block_start) + ": " + std::to_string(snapshots) +
              " snapshot markers for " + std::to_string(declared_steps) + " steps, " + std::to_string(sweeps) +
              " sweep markers for " + std::to_string(declared_passes) + " passes");
    }
    report_.snapshot_count += snapshots;
    report_.pass_count += sweeps;
    if (layer != "reference" && snapshots + sweeps > 0) scanned_layers_.insert(layer);
    const std::string differences = describe_differences(reference_.state(), candidate_.state());
    if (!differences.empty()) {
      problem("original line " + std::to_string(before_line) + ": state differs after the block: " + differences);
    }
  }

  // A snapshot marker (in other_) names its block's layer, its step and the position.
  void check_snapshot_marker(const std::string& layer, std::size_t injected_number) {
    if (marker_field(other_, "layer") != std::string_view(layer)) {
      problem("injected line " + std::to_string(injected_number) + ": snapshot marker of another layer");
    }
    if (!marker_field(other_, "step") || !marker_field(other_, "x") || !marker_field(other_, "z")) {
      problem("injected line " + std::to_string(injected_number) + ": snapshot marker without step/position");
    }
  }

  // A sweep marker (in other_) names its block's layer, its pass, where it starts and where it goes.
  void check_sweep_marker(const std::string& layer, std::size_t injected_number) {
    if (marker_field(other_, "layer") != std::string_view(layer)) {
      problem("injected line " + std::to_string(injected_number) + ": sweep marker of another layer");
    }
    for (const char* key : {"pass", "x", "y", "z", "to_x", "to_y", "speed", "accel"}) {
      if (!marker_field(other_, key)) {
        problem("injected line " + std::to_string(injected_number) + ": sweep marker without " + key + "=");
      }
    }
  }

  // A block's move stays on the bed and below max Z, does not extrude, keeps its clearance above the print in
  // XY (a ramp from or onto the resume point at its high end), and goes down only onto the resume point.
  void check_block_move(const Move& move, std::size_t injected_number, const MachineState& resume) {
    const bool xy = move.from[kX] != move.to[kX] || move.from[kY] != move.to[kY];
    for (int axis = 0; axis < 2; ++axis) {
      const double where = move.to[axis];
      if (where < profile_.bed_min_mm[axis] - kTolerance || where > profile_.bed_max_mm[axis] + kTolerance) {
        problem("injected line " + std::to_string(injected_number) + ": scan move leaves the bed");
      }
    }
    if (move.to[kZ] > profile_.max_z_mm + kTolerance) {
      problem("injected line " + std::to_string(injected_number) + ": scan move above max Z");
    }
    if (move.e_filament_mm > 0 && xy) {
      problem("injected line " + std::to_string(injected_number) + ": the block extrudes while moving");
    }
    if (xy) {
      // A ramp (the lift on the way out, the descent on the way back) has its low end where the print left the
      // head, as slicers' own ramping z-hops do; the clearance counts from its high end.
      const bool ramp = at_resume(move.from, resume) != at_resume(move.to, resume);
      const double lowest = ramp ? std::max(move.from[kZ], move.to[kZ]) : std::min(move.from[kZ], move.to[kZ]);
      const double clearance = have_top_ ? lowest - top_z_ : lowest;
      report_.lowest_clearance_mm = std::min(report_.lowest_clearance_mm, clearance);
      if (have_top_ && clearance < plan_.min_clearance_mm - 1e-3) {
        problem("injected line " + std::to_string(injected_number) + ": XY move only " + format_fixed(clearance, 3) +
                " mm above the print");
      }
    } else if (move.to[kZ] < move.from[kZ]) {
      // The only way down is straight down onto where the print left the head.
      const double resume_x = resume.machine(kX);
      const double resume_y = resume.machine(kY);
      if (std::abs(move.to[kX] - resume_x) > kTolerance || std::abs(move.to[kY] - resume_y) > kTolerance ||
          move.to[kZ] < resume.machine(kZ) - kTolerance) {
        problem("injected line " + std::to_string(injected_number) + ": lowers Z away from the resume point");
      }
    }
  }

  static bool at_resume(const std::array<double, 4>& at, const MachineState& resume) {
    return std::abs(at[kX] - resume.machine(kX)) <= kTolerance && std::abs(at[kY] - resume.machine(kY)) <= kTolerance &&
           std::abs(at[kZ] - resume.machine(kZ)) <= kTolerance;
  }

  const MachineProfile& profile_;
  const ScanPlanOptions& plan_;
  NeutralityReport& report_;
  std::vector<std::string_view> injected_lines_;
  Machine reference_;  // runs the original
  Machine candidate_;  // runs the injected file
  Line line_;
  Line other_;
  std::size_t j_ = 0;   // index into injected_lines_
  double top_z_ = 0.0;  // highest extrusion so far (priming included)
  bool have_top_ = false;
  std::set<std::string> scanned_layers_;
};

// The layers themselves, original against injected: same count, Z, segments and E, and the same priming.
void compare_layers(std::string_view original, std::string_view injected, const MachineProfile& profile,
                    NeutralityReport& report, NeutralityWalk& walk) {
  const PrintAnalysis a = analyze_print(original, profile, AnalysisOptions{{}, {}, false});
  const PrintAnalysis b = analyze_print(injected, profile, AnalysisOptions{{}, {}, false});
  report.layer_count = a.layers.size();
  if (a.layers.size() != b.layers.size()) {
    walk.problem("layer count differs: " + std::to_string(a.layers.size()) + " vs " + std::to_string(b.layers.size()));
  } else {
    for (std::size_t i = 0; i < a.layers.size(); ++i) {
      const Layer& x = a.layers[i];
      const Layer& y = b.layers[i];
      if (x.segment_count != y.segment_count || x.fingerprint != y.fingerprint || x.extruded_mm != y.extruded_mm ||
          !(x.z_mm == y.z_mm || (std::isnan(x.z_mm) && std::isnan(y.z_mm)))) {
        walk.problem("layer " + std::to_string(i) + ": extrusion differs after injection");
      }
    }
  }
  if (a.prime_segment_count != b.prime_segment_count) walk.problem("priming differs after injection");
}

}  // namespace

NeutralityReport verify_injection(std::string_view original, std::string_view injected, const MachineProfile& profile,
                                  const ScanPlanOptions& plan) {
  NeutralityReport report;
  NeutralityWalk walk(injected, profile, plan, report);
  walk.walk(original);
  compare_layers(original, injected, profile, report, walk);
  report.scanned_layer_count = walk.scanned_layer_count();
  if (!std::isfinite(report.lowest_clearance_mm)) report.lowest_clearance_mm = 0.0;
  report.neutral = report.problems.empty();
  return report;
}

}  // namespace layerscan::gcode
