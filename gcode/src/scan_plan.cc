#include "layerscan/gcode/scan_plan.h"

#include <algorithm>
#include <cmath>
#include <sstream>

#include "layerscan/common/config.h"
#include "layerscan/common/enum_names.h"

namespace layerscan::gcode {
namespace {

constexpr EnumNames<ScanMethod, 2> kScanMethodNames{{{
    {ScanMethod::kStepped, "stepped"},
    {ScanMethod::kSweep, "sweep"},
}}};

// Appending (rather than "F" + string) sidesteps a GCC 12 -Wrestrict false positive.
std::string feed(double mm_s) {
  std::string word = "F";
  word += format_fixed(mm_s * 60.0, 1);
  return word;
}
std::string mm(double value) { return format_fixed(value, 3); }

// Why no block can be planned from this state for this request; nullptr when one can.
const char* scan_precondition_problem(const MachineState& state, const ScanRequest& request) {
  if (!state.all_homed()) return "axes not homed";
  if (!state.xyz_known() || !state.position_known[kE] || !state.offset_known[kX] || !state.offset_known[kY] ||
      !state.offset_known[kZ]) {
    return "head position unknown";
  }
  if (request.region.empty()) return "nothing printed to scan";
  return nullptr;
}

// Scan height: above everything printed, never below where the head already is, never above max Z. Sets
// block.scan_z_mm (rounded to the micrometre, neither lower than wanted nor above max Z), or block.problem.
bool choose_scan_height(const MachineState& state, const ScanRequest& request, const MachineProfile& profile,
                        const ScanPlanOptions& options, ScanBlock& block) {
  const double current_z = state.machine(kZ);
  const double max_z = std::min(profile.max_z_mm, profile.travel_max_mm[kZ]);
  const double clearance = options.method == ScanMethod::kSweep ? options.sweep.clearance_mm : options.clearance_mm;
  double wanted_z = request.top_z_mm + clearance;
  if (options.fixed_camera_height_mm > 0) {
    const double fixed_z = options.fixed_camera_height_mm - options.camera_above_nozzle_mm;
    if (fixed_z >= request.top_z_mm + options.min_clearance_mm) wanted_z = fixed_z;
  }
  double scan_z = std::max(wanted_z, current_z);
  if (scan_z > max_z) {
    if (max_z >= request.top_z_mm + options.min_clearance_mm && max_z >= current_z) {
      scan_z = max_z;
    } else {
      block.problem = "not enough room below max Z to scan above the print";
      return false;
    }
  }
  block.scan_z_mm = std::round(scan_z * 1000.0) / 1000.0;
  if (block.scan_z_mm < scan_z) block.scan_z_mm += 0.001;                              // rounding must not go lower...
  if (block.scan_z_mm > max_z) block.scan_z_mm = std::floor(max_z * 1000.0) / 1000.0;  // ...nor above max Z
  return true;
}

// The strips side by side across the scan axis, one pass each: as many as the region's width needs at
// pass_width_mm each, each centred on its share, as the nozzle's cross-axis position (clamped to the bed, which
// sets block.clipped).
std::vector<double> strip_nozzle_positions(const ScanRequest& request, const MachineProfile& profile,
                                           const ScanPlanOptions& options, ScanBlock& block) {
  const int c = index_of(across(options.scan_axis));
  const double region_min = c == kX ? request.region.min_x : request.region.min_y;
  const double region_max = c == kX ? request.region.max_x : request.region.max_y;
  const double width = region_max - region_min;
  const int passes =
      options.pass_width_mm > 0 ? std::max(1, static_cast<int>(std::ceil(width / options.pass_width_mm - 1e-9))) : 1;
  std::vector<double> positions;
  for (int pass = 0; pass < passes; ++pass) {
    const double nozzle = region_min + width * (pass + 0.5) / passes - options.laser_offset_mm[c];
    const double clamped = std::clamp(nozzle, profile.bed_min_mm[c], profile.bed_max_mm[c]);
    if (clamped != nozzle) block.clipped = true;
    positions.push_back(clamped);
  }
  return positions;
}

// Steps on a global grid: multiples of step_mm, or for every other layer scan (staggered) the points halfway
// between them, so that successive scans sample the scan axis at step_mm / 2 between them. Passes side by side
// across the scan axis, each centred on its share of the region; alternate directions. Steps the nozzle cannot
// reach on the bed are left out (block.clipped).
void plan_scan_steps(const ScanRequest& request, const MachineProfile& profile, const ScanPlanOptions& options,
                     ScanBlock& block) {
  const int a = index_of(options.scan_axis);
  const double phase =
      options.stagger_steps && !request.layer.is_reference() && request.scan_number % 2 != 0 ? 0.5 : 0.0;
  const int c = a == kX ? kY : kX;
  const double region_min[2] = {request.region.min_x, request.region.min_y};
  const double region_max[2] = {request.region.max_x, request.region.max_y};
  const double low = region_min[a] - options.margin_mm;
  const double high = region_max[a] + options.margin_mm;
  const long long first = static_cast<long long>(std::floor(low / options.step_mm - phase + 1e-9));
  const long long last = static_cast<long long>(std::ceil(high / options.step_mm - phase - 1e-9));
  const double bed_min[2] = {profile.bed_min_mm[0], profile.bed_min_mm[1]};
  const double bed_max[2] = {profile.bed_max_mm[0], profile.bed_max_mm[1]};
  const std::vector<double> strips = strip_nozzle_positions(request, profile, options, block);
  for (std::size_t pass = 0; pass < strips.size(); ++pass) {
    const double nozzle_cross = strips[pass];
    for (long long n = 0; n <= last - first && n < 100000; ++n) {
      const long long k = pass % 2 == 0 ? first + n : last - n;
      const double laser = (static_cast<double>(k) + phase) * options.step_mm;
      const double nozzle = laser - options.laser_offset_mm[a];
      if (nozzle < bed_min[a] - 1e-9 || nozzle > bed_max[a] + 1e-9) {
        block.clipped = true;
        continue;
      }
      ScanStep step;
      step.index = static_cast<int>(block.steps.size());
      step.nozzle_mm[a] = nozzle;
      step.nozzle_mm[c] = nozzle_cross;
      step.laser_mm[a] = laser;
      step.laser_mm[c] = nozzle_cross + options.laser_offset_mm[c];
      block.steps.push_back(step);
    }
  }
}

// Passes side by side across the scan axis as for steps, each one straight move along it: the laser over
// [region - margin, region + margin] at constant speed, the ramps (plus lead) outside that where the bed allows
// (a ramp cut short by the bed edge still places its frames: the motion is a known trapezoid). Alternate
// directions. A laser range the nozzle cannot reach is cut to what it can (block.clipped).
void plan_scan_passes(const ScanRequest& request, const MachineProfile& profile, const ScanPlanOptions& options,
                      double max_speed_mm_s, ScanBlock& block) {
  const int a = index_of(options.scan_axis);
  const int c = a == kX ? kY : kX;
  const double region_min[2] = {request.region.min_x, request.region.min_y};
  const double region_max[2] = {request.region.max_x, request.region.max_y};
  const double bed_min[2] = {profile.bed_min_mm[0], profile.bed_min_mm[1]};
  const double bed_max[2] = {profile.bed_max_mm[0], profile.bed_max_mm[1]};
  block.sweep_speed = choose_sweep_speed(options.sweep, options.step_mm, max_speed_mm_s);
  const double speed = block.sweep_speed.speed_mm_s;
  const double acceleration =
      std::min(profile.limits.travel_acceleration_mm_s2, profile.limits.max_acceleration_mm_s2[a]);
  const double lead = speed * speed / (2.0 * acceleration) + options.sweep.lead_mm;
  double laser_low = region_min[a] - options.margin_mm;
  double laser_high = region_max[a] + options.margin_mm;
  const double offset = options.laser_offset_mm[a];
  if (laser_low - offset < bed_min[a] || laser_high - offset > bed_max[a]) {
    laser_low = std::max(laser_low, bed_min[a] + offset);
    laser_high = std::min(laser_high, bed_max[a] + offset);
    block.clipped = true;
  }
  if (laser_high - laser_low < options.step_mm) return;  // nothing left to sweep
  const double start = std::max(bed_min[a], laser_low - offset - lead);
  const double end = std::min(bed_max[a], laser_high - offset + lead);
  const std::vector<double> strips = strip_nozzle_positions(request, profile, options, block);
  for (std::size_t k = 0; k < strips.size(); ++k) {
    const double nozzle_cross = strips[k];
    ScanPass pass;
    pass.index = static_cast<int>(k);
    pass.from_mm[a] = k % 2 == 0 ? start : end;
    pass.to_mm[a] = k % 2 == 0 ? end : start;
    pass.from_mm[c] = pass.to_mm[c] = nozzle_cross;
    pass.speed_mm_s = speed;
    pass.acceleration_mm_s2 = acceleration;
    pass.laser_low_mm = laser_low;
    pass.laser_high_mm = laser_high;
    block.passes.push_back(pass);
  }
  // The reference, a bare bed whose frames hardly depend on where they are placed, runs its passes back as well:
  // they are what the sweep timing check measures the firmware's delay on before a layer depends on it (the
  // first passes are taken unchecked; sweep_timing.h).
  if (request.layer.is_reference()) {
    for (std::size_t k = strips.size(); k-- > 0;) {
      ScanPass back = block.passes[k];
      back.index = static_cast<int>(block.passes.size());
      std::swap(back.from_mm, back.to_mm);
      block.passes.push_back(back);
    }
  }
}

// The retraction the block adds (and undoes at its end): what is not retracted already.
struct BlockRetraction {
  bool firmware = false;  // G10 ... G11
  double mm = 0.0;        // G1 E-mm ... G1 E+mm
};

BlockRetraction write_retraction(const MachineState& state, const MachineProfile& profile,
                                 bool uses_firmware_retraction, std::vector<std::string>& out) {
  BlockRetraction retraction;
  if (uses_firmware_retraction) {
    if (!state.firmware_retracted) {
      out.push_back("G10");
      retraction.firmware = true;
    }
  } else {
    retraction.mm = std::max(0.0, profile.retract_length_mm - state.retracted_mm);
    const std::string retract_text = format_fixed(retraction.mm, 5);
    if (retract_text != "0") {
      retraction.mm = std::stod(retract_text);  // exactly what the firmware (and the model) will read
      out.push_back("G1 E-" + retract_text + " " + feed(profile.retract_feedrate_mm_s));
    } else {
      retraction.mm = 0.0;
    }
  }
  return retraction;
}

// Per step: the move there (the first step of a pass is a travel move, to the start or across to the next
// pass), the settle time, M400 and the snapshot marker.
void write_scan_steps(const MachineState& state, const ScanRequest& request, const ScanPlanOptions& options,
                      const std::string& layer_name, double travel, double step_feed, ScanBlock& block) {
  const int c = index_of(across(options.scan_axis));
  auto logical = [&](int axis, double machine) { return machine - state.offset[axis]; };
  std::vector<std::string>& out = block.lines;
  const std::string scan_z_text = mm(block.scan_z_mm);
  for (const ScanStep& step : block.steps) {
    const bool starts_pass =
        step.index == 0 || step.nozzle_mm[c] != block.steps[static_cast<std::size_t>(step.index) - 1].nozzle_mm[c];
    out.push_back("G1 X" + mm(logical(kX, step.nozzle_mm[0])) + " Y" + mm(logical(kY, step.nozzle_mm[1])) + " " +
                  feed(starts_pass ? travel : step_feed));
    if (options.settle_ms > 0) out.push_back("G4 P" + format_fixed(options.settle_ms, 0));
    out.push_back("M400");
    out.push_back("@layerscan snapshot layer=" + layer_name + " step=" + std::to_string(step.index) +
                  " x=" + mm(step.nozzle_mm[0]) + " y=" + mm(step.nozzle_mm[1]) + " z=" + scan_z_text +
                  " laser_x=" + mm(step.laser_mm[0]) + " laser_y=" + mm(step.laser_mm[1]) +
                  " camera_x=" + mm(step.nozzle_mm[0] + options.camera_offset_mm[0]) +
                  " camera_y=" + mm(step.nozzle_mm[1] + options.camera_offset_mm[1]) + " camera_height=" +
                  mm(block.scan_z_mm + options.camera_above_nozzle_mm) + " layer_z=" + mm(request.layer_z_mm));
  }
}

// The first pass's travel also lifts the head to the scan height (z_word: " Z...", empty when it need not rise),
// at feed_mm_s.
struct Lift {
  std::string z_word;
  double feed_mm_s = 0.0;
};

// Per pass: the travel to its start (the first one with the lift), M400 and the sweep marker (the host synchronises,
// checks the position and starts the stream there), the pass itself at its speed, and the sweep_end marker (the host
// synchronises again: the M400's answer marks the end of the motion).
void write_scan_passes(const MachineState& state, const ScanRequest& request, const ScanPlanOptions& options,
                       const std::string& layer_name, double travel, const Lift& lift, ScanBlock& block) {
  auto logical = [&](int axis, double machine) { return machine - state.offset[axis]; };
  std::vector<std::string>& out = block.lines;
  const std::string scan_z_text = mm(block.scan_z_mm);
  const std::string head = " layer=" + layer_name + " pass=";
  for (const ScanPass& pass : block.passes) {
    const bool first = pass.index == 0;
    out.push_back("G1 X" + mm(logical(kX, pass.from_mm[0])) + " Y" + mm(logical(kY, pass.from_mm[1])) +
                  (first ? lift.z_word : "") + " " + feed(first ? lift.feed_mm_s : travel));
    out.push_back("M400");
    out.push_back("@layerscan sweep" + head + std::to_string(pass.index) + " x=" + mm(pass.from_mm[0]) +
                  " y=" + mm(pass.from_mm[1]) + " z=" + scan_z_text + " to_x=" + mm(pass.to_mm[0]) +
                  " to_y=" + mm(pass.to_mm[1]) + " speed=" + mm(pass.speed_mm_s) +
                  " accel=" + mm(pass.acceleration_mm_s2) + " spacing=" + mm(block.sweep_speed.spacing_mm) +
                  " laser_low=" + mm(pass.laser_low_mm) + " laser_high=" + mm(pass.laser_high_mm) + " camera_height=" +
                  mm(block.scan_z_mm + options.camera_above_nozzle_mm) + " layer_z=" + mm(request.layer_z_mm));
    out.push_back("G1 X" + mm(logical(kX, pass.to_mm[0])) + " Y" + mm(logical(kY, pass.to_mm[1])) + " " +
                  feed(pass.speed_mm_s));
    out.push_back("@layerscan sweep_end" + head + std::to_string(pass.index) + " x=" + mm(pass.to_mm[0]) +
                  " y=" + mm(pass.to_mm[1]) + " z=" + scan_z_text);
  }
}

// Back to where the print left off and as it left it: E exactly, then the modes and the feedrate.
void write_unretract_and_modes(const MachineState& state, const MachineProfile& profile,
                               const BlockRetraction& retraction, std::vector<std::string>& out) {
  if (retraction.firmware) out.push_back("G11");
  if (retraction.mm > 0) {
    out.push_back("G1 E" + format_fixed(retraction.mm, 5) + " " + feed(profile.unretract_feedrate_mm_s));
    // (e - r) + r can differ from e in the last bit: set E back exactly where the file expects it.
    if ((state.position[kE] - retraction.mm) + retraction.mm != state.position[kE]) {
      out.push_back("G92 E" + format_exact(state.position[kE]));
    }
  }
  // Restore the modes exactly (under Marlin's rule G90/G91 also clears our M83 unless the file had its own).
  out.push_back(state.absolute_xyz ? "G90" : "G91");
  const bool restore_e_flag = profile.e_mode_rule != ExtruderModeRule::kMarlin || state.e_override;
  if (restore_e_flag) out.push_back(state.e_relative_flag ? "M83" : "M82");
  if (state.inches) out.push_back("G20");
  const double feedrate_in_units = state.inches ? state.feedrate_mm_min / 25.4 : state.feedrate_mm_min;
  out.push_back("G1 F" + format_exact(feedrate_in_units));
}

}  // namespace

bool ScanSchedule::selects(int layer_index, int layer_count, double z_mm, double last_scanned_z_mm) const {
  if (every_n_layers > 0 && layer_index % every_n_layers == 0) return true;
  if (every_mm > 0 && std::isfinite(z_mm) &&
      std::floor((z_mm + 1e-9) / every_mm) > std::floor((last_scanned_z_mm + 1e-9) / every_mm)) {
    return true;
  }
  if (layer_index < first_layers) return true;
  if (std::find(layers.begin(), layers.end(), layer_index) != layers.end()) return true;
  return include_last && layer_index == layer_count - 1;
}

std::string_view to_string(ScanMethod method) { return kScanMethodNames.name(method); }

PassMotion ScanPass::motion() const {
  return {std::hypot(to_mm[0] - from_mm[0], to_mm[1] - from_mm[1]), speed_mm_s, acceleration_mm_s2};
}

std::string ScanPlanOptions::check() const {
  std::ostringstream problems;
  if (!(clearance_mm > 0)) problems << "clearance_mm must be positive; ";
  if (!(min_clearance_mm > 0 && min_clearance_mm <= clearance_mm && min_clearance_mm <= sweep.clearance_mm)) {
    problems << "min_clearance_mm in (0, clearance] and at most sweep.clearance_mm; ";
  }
  if (!(step_mm >= 0.01)) problems << "step_mm must be at least 0.01; ";
  if (!(camera_above_nozzle_mm >= 0)) problems << "camera_above_nozzle_mm must not be negative; ";
  if (!(fixed_camera_height_mm >= 0)) problems << "fixed_camera_height_mm must not be negative (0 = off); ";
  if (!(margin_mm >= 0)) problems << "margin_mm must not be negative; ";
  if (!(pass_width_mm == 0 || pass_width_mm >= 1)) problems << "pass_width_mm must be 0 (one pass) or at least 1; ";
  if (!(travel_feedrate_mm_s > 0 && step_feedrate_mm_s > 0 && z_feedrate_mm_s > 0)) {
    problems << "feedrates must be positive; ";
  }
  if (settle_ms < 0 || snapshot_time_s < 0) problems << "settle_ms and snapshot_time_s must not be negative; ";
  problems << sweep.check();
  if (schedule.every_n_layers < 0 || schedule.every_mm < 0 || schedule.first_layers < 0 ||
      !(schedule.overhead_budget >= 0)) {
    problems << "schedule values must not be negative; ";
  }
  return problems.str();
}

ScanPlanOptions ScanPlanOptions::from_config(const ConfigNode& node) {
  ScanPlanOptions options;
  options.clearance_mm = node.number_in_or("clearance_mm", 0.1, 200, options.clearance_mm);
  options.min_clearance_mm = node.number_in_or("min_clearance_mm", 0.1, 200, std::min(1.0, options.clearance_mm));
  options.step_mm = node.number_in_or("step_mm", 0.01, 50, options.step_mm);
  options.camera_above_nozzle_mm = node.number_in_or("camera_above_nozzle_mm", 0, 500, options.camera_above_nozzle_mm);
  options.fixed_camera_height_mm = node.number_in_or("fixed_camera_height_mm", 0, 1000, options.fixed_camera_height_mm);
  options.stagger_steps = node.boolean_or("stagger_steps", options.stagger_steps);
  options.scan_axis = *parse_bed_axis(node.choice_or("scan_axis", {"x", "y"}, "x"));
  auto pair = [&](const std::string& key, std::array<double, 2> fallback) {
    if (auto values = node.numbers_if(key)) {
      if (values->size() != 2) node.fail(key, "expected [x, y]");
      return std::array<double, 2>{(*values)[0], (*values)[1]};
    }
    return fallback;
  };
  options.laser_offset_mm = pair("laser_offset_mm", options.laser_offset_mm);
  options.camera_offset_mm = pair("camera_offset_mm", options.camera_offset_mm);
  options.margin_mm = node.number_in_or("margin_mm", 0, 100, options.margin_mm);
  options.pass_width_mm = node.number_in_or("pass_width_mm", 0, 1000, options.pass_width_mm);
  options.travel_feedrate_mm_s = node.number_in_or("travel_feedrate_mm_s", 1, 1000, options.travel_feedrate_mm_s);
  options.step_feedrate_mm_s = node.number_in_or("step_feedrate_mm_s", 1, 1000, options.step_feedrate_mm_s);
  options.z_feedrate_mm_s = node.number_in_or("z_feedrate_mm_s", 0.1, 100, options.z_feedrate_mm_s);
  options.settle_ms = node.number_in_or("settle_ms", 0, 10000, options.settle_ms);
  options.snapshot_time_s = node.number_in_or("snapshot_time_s", 0, 60, options.snapshot_time_s);
  options.reference_scan = node.boolean_or("reference_scan", options.reference_scan);
  options.method = *kScanMethodNames.value(node.choice_or("method", {"stepped", "sweep"}, "stepped"));
  const ConfigNode sweep = node["sweep"];
  options.sweep.frame_rate_hz = sweep.number_in_or("frame_rate_hz", 1, 1000, options.sweep.frame_rate_hz);
  options.sweep.exposure_ms = sweep.number_in_or("exposure_ms", 0, 1000, options.sweep.exposure_ms);
  options.sweep.spacing_mm = sweep.number_in_or("spacing_mm", 0, 50, options.sweep.spacing_mm);
  options.sweep.max_blur_fraction = sweep.number_in_or("max_blur_fraction", 0.01, 1, options.sweep.max_blur_fraction);
  options.sweep.lead_mm = sweep.number_in_or("lead_mm", 0, 50, options.sweep.lead_mm);
  options.sweep.clearance_mm = sweep.number_in_or("clearance_mm", 0.1, 200, options.sweep.clearance_mm);
  options.sweep.max_motion_delay_s =
      sweep.number_in_or("max_motion_delay_ms", 1, 10000, options.sweep.max_motion_delay_s * 1000.0) / 1000.0;
  options.sweep.delay_tolerance_s =
      sweep.number_in_or("delay_tolerance_ms", 0.1, 1000, options.sweep.delay_tolerance_s * 1000.0) / 1000.0;
  const ConfigNode schedule = node["schedule"];
  options.schedule.every_n_layers = static_cast<int>(schedule.integer_in_or("every_n_layers", 0, 1000000, 1));
  options.schedule.every_mm = schedule.number_in_or("every_mm", 0, 1000, 0.0);
  options.schedule.first_layers = static_cast<int>(schedule.integer_in_or("first_layers", 0, 1000000, 0));
  if (auto layers = schedule.numbers_if("layers")) {
    for (double layer : *layers) {
      if (!(layer >= 0 && layer <= 1e6) || layer != std::floor(layer)) {
        schedule.fail("layers", "expected 0-based layer indices");
      }
      options.schedule.layers.push_back(static_cast<int>(layer));
    }
  }
  options.schedule.include_last = schedule.boolean_or("include_last", true);
  options.schedule.skip_unchanged = schedule.boolean_or("skip_unchanged", true);
  options.schedule.overhead_budget = schedule.number_in_or("overhead_budget", 0, 10, 0.0);
  const std::string problems = options.check();
  if (!problems.empty()) node.fail("", problems);
  return options;
}

std::optional<std::string_view> marker_field(const Line& line, std::string_view key) {
  if (line.kind != LineKind::kHostCommand || line.name != kMarkerCommand) return std::nullopt;
  return line.argument(key);
}

ScanBlock plan_scan_block(const MachineState& state, const ScanRequest& request, const MachineProfile& profile,
                          const ScanPlanOptions& options, bool uses_firmware_retraction) {
  ScanBlock block;
  const std::string layer_name = request.layer.marker_value();
  if (const char* problem = scan_precondition_problem(state, request)) {
    block.problem = problem;
    return block;
  }
  if (!choose_scan_height(state, request, profile, options, block)) return block;
  const double travel = std::min(options.travel_feedrate_mm_s,
                                 std::min(profile.limits.max_feedrate_mm_s[kX], profile.limits.max_feedrate_mm_s[kY]));
  block.method = options.method;
  if (options.method == ScanMethod::kSweep) {
    plan_scan_passes(request, profile, options, travel, block);
  } else {
    plan_scan_steps(request, profile, options, block);
  }
  if (block.steps.empty() && block.passes.empty()) {
    block.problem = "the laser cannot reach the printed region from inside the bed";
    return block;
  }

  const double current_z = state.machine(kZ);
  const double step_feed = std::min(options.step_feedrate_mm_s, travel);
  const double z_feed = std::min(options.z_feedrate_mm_s, profile.limits.max_feedrate_mm_s[kZ]);
  auto logical = [&](int axis, double machine) { return machine - state.offset[axis]; };
  std::vector<std::string>& out = block.lines;

  std::string begin = "@layerscan begin layer=" + layer_name + " z=" + mm(request.layer_z_mm) +
                      " steps=" + std::to_string(block.steps.size()) + " scan_z=" + mm(block.scan_z_mm);
  if (block.method == ScanMethod::kSweep) begin += " passes=" + std::to_string(block.passes.size()) + " method=sweep";
  block.coordinate_offset_mm = state.offset;
  if (state.offset != std::array<double, 3>{0, 0, 0}) {
    begin +=
        " offset_x=" + mm(state.offset[kX]) + " offset_y=" + mm(state.offset[kY]) + " offset_z=" + mm(state.offset[kZ]);
  }
  out.push_back(std::move(begin));
  if (state.inches) out.push_back("G21");
  out.push_back("G90");
  out.push_back("M83");  // relative E: the retraction is exact whatever the firmware's float E position is
  const BlockRetraction retraction = write_retraction(state, profile, uses_firmware_retraction, out);
  const bool lifts = block.scan_z_mm > current_z;
  if (block.method == ScanMethod::kSweep) {
    // The lift rides on the travel to the first pass and the descent on the return (a ramping z-hop, as slicers
    // travel): the firmware slows such a move to the Z axis's limit, so the lift costs no time of its own while
    // the travel takes longer than it (at an Ender's 5 mm/s, 2 mm take 0.4 s: 60 mm of travel).
    // (Where the profile's z_feedrate_mm_s is lower than the firmware's limit, the move is slowed to it.)
    const auto ramp_feed = [&](double x0, double y0, double x1, double y1) {
      const double length = std::hypot(std::hypot(x1 - x0, y1 - y0), block.scan_z_mm - current_z);
      return lifts ? std::min(travel, z_feed * length / (block.scan_z_mm - current_z)) : travel;
    };
    const ScanPass& first = block.passes.front();
    const ScanPass& last = block.passes.back();
    const Lift lift{lifts ? " Z" + mm(logical(kZ, block.scan_z_mm)) : "",
                    ramp_feed(state.machine(kX), state.machine(kY), first.from_mm[0], first.from_mm[1])};
    write_scan_passes(state, request, options, layer_name, travel, lift, block);
    out.push_back("G1 X" + format_exact(state.position[kX]) + " Y" + format_exact(state.position[kY]) +
                  (lifts ? " Z" + format_exact(state.position[kZ]) : "") + " " +
                  feed(ramp_feed(last.to_mm[0], last.to_mm[1], state.machine(kX), state.machine(kY))));
  } else {
    if (lifts) out.push_back("G1 Z" + mm(logical(kZ, block.scan_z_mm)) + " " + feed(z_feed));
    write_scan_steps(state, request, options, layer_name, travel, step_feed, block);
    // Return at the scan height, then straight down to where the print left off.
    out.push_back("G1 X" + format_exact(state.position[kX]) + " Y" + format_exact(state.position[kY]) + " " +
                  feed(travel));
    if (lifts) out.push_back("G1 Z" + format_exact(state.position[kZ]) + " " + feed(z_feed));
  }
  write_unretract_and_modes(state, profile, retraction, out);
  out.push_back("@layerscan end layer=" + layer_name);
  block.valid = true;
  return block;
}

}  // namespace layerscan::gcode
