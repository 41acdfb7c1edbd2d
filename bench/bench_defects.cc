// Defect benchmark: the virtual printer prints real slicer G-code with print defects injected, the monitoring job
// scans and compares, and the reports are scored against the ground truth the simulator knows (the defective
// height field against a clean twin deposited from the same moves). Prints recall, precision, localisation
// error and detection delay per defect kind, and the false-alarm rate on clean prints of every shared model.
//
// A defect is "present" at a scanned layer when the true deviation reaches the detection thresholds (at least
// 0.4 mm over at least 2 mm2 of a region wider than the 1 mm scan step), for under-extrusion when the surface
// over its box is at least 0.05 mm low on average, and from its layer on for a layer shift or a detached part
// (for a shift also as soon as the head has lost its steps, which may be at the layer change before the scan of
// the layer below). It is "found" when a reported defect's box (grown by 2 mm) holds the true region's centre.
// Precision: a report is true when it is of a present defect or of a smaller true deviation (some cell 0.4 mm
// off, or the surface over an under-extrusion's or a skip's box 0.02 mm low on average). Delay: first found layer
// minus first present layer, in layers.
//
// Placement: missing material and under-extrusion go into the part's top solid layers at the centre of the
// cross-section, what the job judges (it does not judge sparse infill, and one scan pass sees 45 mm across the
// scan axis); a layer shift, a blob and a detachment at mid-height. When the centre is not on the cross-section
// (a torus's hole, where nothing is printed) the defect goes to the cross-section's most interior point.
#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <cmath>
#include <cstdio>
#include <iostream>
#include <limits>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <set>
#include <tuple>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/daemon/job_setup.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/sim/virtual_rig.h"
#include "temp_folder.h"

using namespace layerscan;
using namespace layerscan::daemon;
using namespace layerscan::sim;

namespace {

struct Part {
  std::string name;
  std::filesystem::path gcode;
  std::filesystem::path model;
};

struct Case {
  Part part;
  // skip2, skip4, under30 (top solid layers); clog, clogall, under50 (mid-height, over walls and sparse infill);
  // shift05 (Y), shift05x, shift10x (along the scan axis), blob1, detach
  std::string kind;
  std::string spec;         // for parse_print_defects
  std::vector<int> layers;  // scanned
  int defect_layer = 0;
};

bool is_shift(const std::string& kind) { return kind.rfind("shift", 0) == 0; }
// Defects of the whole part: any report while they are present finds them.
bool is_whole_part(const std::string& kind) { return is_shift(kind) || kind == "detach" || kind == "clogall"; }
// Mid-height material defects: walls and sparse-infill lines, narrower than the targets' 2 x 2 mm one by one.
bool is_mid_height(const std::string& kind) { return kind == "clog" || kind == "clogall"; }

struct Truth {
  bool present = false;  // at least as large as the targets' smallest defect
  Eigen::Vector2d centre{0, 0};
  double area_mm2 = 0;
  bool any = false;  // some true deviation, maybe smaller: a report there is not a false alarm
  Eigen::Vector2d any_centre{0, 0};
};

struct CaseResult {
  Case c;
  bool found = false;
  int first_present = -1;
  int first_found = -1;
  double largest_mm2 = 0;    // the largest true region over the scanned layers
  bool target_size = false;  // the targets' population: at least 2 x 2 mm at some scanned layer
  double localisation_mm = NAN;
  int reported = 0;
  int matched_reports = 0;
  double seconds = 0;
  std::string error;
  std::vector<std::string> trace;  // per scanned layer: the truth and the reports (--verbose)
};

// The true deviation near `region` from the two height fields, at the simulator's resolution. A defect is as
// wide as the targets speak of (2 x 2 mm) only where it is wider than a scan step: the cells 0.4 mm off are opened
// with a 1 mm disc before their area is taken, so the narrow gaps of sparse infill that a skipped layer uncovers
// do not count. Any cell off (before the opening) makes a report there a true one. `lines` (a clog in the middle of
// a print): the cells of walls and infill lines count as they are, without the opening; a hole in a wall is what a
// user sees there.
Truth true_deviation(const sim::DepositionModel& faulty, const sim::DepositionModel& clean,
                     const std::array<double, 4>& region, bool lines = false) {
  Truth truth;
  const double cell = faulty.options().cell_mm;
  const int columns = static_cast<int>((region[2] - region[0]) / cell) + 1;
  const int rows = static_cast<int>((region[3] - region[1]) / cell) + 1;
  if (columns <= 0 || rows <= 0) return truth;
  cv::Mat1b off = cv::Mat1b::zeros(rows, columns);
  for (int r = 0; r < rows; ++r) {
    for (int c = 0; c < columns; ++c) {
      const double x = region[0] + c * cell, y = region[1] + r * cell;
      if (std::abs(faulty.height_at(x, y) - clean.height_at(x, y)) >= 0.4) off(r, c) = 255;
    }
  }
  const auto centre_of = [&](const cv::Mat1b& cells) {
    const cv::Moments moments = cv::moments(cells, true);
    return Eigen::Vector2d(region[0] + moments.m10 / moments.m00 * cell, region[1] + moments.m01 / moments.m00 * cell);
  };
  truth.any = cv::countNonZero(off) > 0;
  if (truth.any) truth.any_centre = centre_of(off);
  const int radius = std::max(1, static_cast<int>(std::lround(0.5 / cell)));
  cv::Mat1b wide = off;
  if (!lines)
    cv::morphologyEx(off, wide, cv::MORPH_OPEN,
                     cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(2 * radius + 1, 2 * radius + 1)));
  const int count = cv::countNonZero(wide);
  truth.area_mm2 = count * cell * cell;
  truth.present = truth.area_mm2 >= 2.0;
  truth.centre = count > 0 ? centre_of(wide) : truth.any_centre;
  return truth;
}

// Under-extrusion leaves grooves, not holes: present while the true surface over the defect's box is at least
// 0.05 mm low on average (30 % of a 0.2 mm layer is 0.06 mm).
Truth true_dip(const sim::DepositionModel& faulty, const sim::DepositionModel& clean,
               const std::array<double, 4>& box) {
  Truth truth;
  const double cell = faulty.options().cell_mm;
  double sum = 0;
  int count = 0;
  for (double y = box[1]; y <= box[3]; y += cell) {
    for (double x = box[0]; x <= box[2]; x += cell) {
      sum += faulty.height_at(x, y) - clean.height_at(x, y);
      ++count;
    }
  }
  const double mean = count > 0 ? sum / count : 0.0;
  truth.present = mean <= -0.05;
  truth.any = mean <= -0.02;
  truth.centre = truth.any_centre = {(box[0] + box[2]) / 2, (box[1] + box[3]) / 2};
  truth.area_mm2 = truth.present ? (box[2] - box[0]) * (box[3] - box[1]) : 0.0;
  return truth;
}

// How the cases are scanned: `scan` "window" scans each case's own layers around its defect (and the clean prints
// every clean_every-th layer); any other value is a `--scan` schedule of the whole print (job_setup.h:
// "profile", "every", "budget:5%", ...), the same for the clean prints. `method`: stepped, sweep or profile.
// `with_model` false: every print is judged against its G-code's toolpaths, as an upload without an STL is.
struct ScanMode {
  std::string scan = "window";
  std::string method = "profile";
  bool with_model = true;
  bool windowed() const { return scan == "window"; }
};

PrintJobSettings settings_for(const ConfigNode& profile, const Part& part, const std::filesystem::path& out,
                              const std::vector<int>& layers, const ScanMode& mode) {
  PrintJobSettings settings = PrintJobSettings::from_config(profile);
  settings.gcode_file = part.gcode;
  if (mode.with_model) settings.model_file = part.model;
  settings.out_folder = out;
  apply_scan_method(mode.method, settings.injection.plan);
  if (mode.windowed()) {
    gcode::ScanSchedule schedule;
    schedule.every_n_layers = 0;
    schedule.include_last = false;
    schedule.layers = layers;
    settings.injection.plan.schedule = schedule;
  } else {
    apply_scan_schedule(mode.scan, settings.injection.plan.schedule);
  }
  return settings;
}

CaseResult run_case(const ConfigNode& profile, const Case& c, const ScanMode& mode, double speedup,
                    const std::filesystem::path& out) {
  CaseResult result;
  result.c = c;
  const auto started = std::chrono::steady_clock::now();
  try {
    VirtualRigOptions options;
    options.defects = sim::parse_print_defects(c.spec);
    options.clean_twin = true;
    options.speedup = speedup;
    VirtualRig rig(profile, options);
    // The region the truth is looked for in: the defect's own box, grown by 5 mm (the whole part for detach/shift).
    std::array<double, 4> region = options.defects.front().region_mm;
    if (c.kind == "blob1") {
      const auto& d = options.defects.front();
      region = {d.centre_mm[0] - d.diameter_mm, d.centre_mm[1] - d.diameter_mm, d.centre_mm[0] + d.diameter_mm,
                d.centre_mm[1] + d.diameter_mm};
    }
    std::map<int, Truth> truths;
    std::map<int, std::vector<inspect::Defect>> reports;
    std::mutex mutex;
    PrintJobHooks hooks_for_case;
    std::array<double, 4> search = region;  // set once the job has analysed the file; read by the hooks
    hooks_for_case.scan_taken = [&](const ScanLayer& scanned) {
      if (scanned.is_reference()) return;
      const int layer = scanned.index();
      const bool dip = c.kind == "under30" || c.kind == "under50";
      Truth truth = dip ? true_dip(rig.deposition(), *rig.clean_deposition(), region)
                        : true_deviation(rig.deposition(), *rig.clean_deposition(), search, is_mid_height(c.kind));
      if (c.kind == "skip2" || c.kind == "skip4") {
        // A skip shallower than the depth threshold so far (its first layer) is still a real dip over its box.
        const Truth dip = true_dip(rig.deposition(), *rig.clean_deposition(), region);
        if (dip.any && !truth.any) {
          truth.any = true;
          truth.any_centre = dip.any_centre;
        }
      }
      if ((is_shift(c.kind) || c.kind == "detach") && layer >= c.defect_layer) truth.present = true;
      // The head has lost its steps (at the layer change, before this layer's scan): the scan sees the part shifted.
      const auto offset = rig.deposition().head_offset_mm();
      if (is_shift(c.kind) && (offset[0] != 0.0 || offset[1] != 0.0)) truth.present = true;
      std::lock_guard lock(mutex);
      truths[layer] = truth;
    };
    hooks_for_case.layer_done = [&](const inspect::LayerResult& layer) {
      std::lock_guard lock(mutex);
      reports[layer.id.index()] = layer.comparison.defects;
    };
    PrintJobSettings settings = settings_for(profile, c.part, out, c.layers, mode);
    settings.printer_time_scale = rig.sweep_speedup();  // the sweeps' timing runs on the printer's clock
    PrintJob hooked(settings, hooks_for_case);
    if (is_shift(c.kind) || c.kind == "detach" || c.kind == "clogall") {
      const auto& layer = hooked.injection().analysis.layers[static_cast<std::size_t>(c.defect_layer)];
      search = {layer.bbox.min_x - 3, layer.bbox.min_y - 3, layer.bbox.max_x + 3, layer.bbox.max_y + 3};
    } else {
      search = {region[0] - 5, region[1] - 5, region[2] + 5, region[3] + 5};
    }
    JobControl control;
    const PrintJobResult run = hooked.run(rig.port(), rig.camera(), control);
    if (run.summary.state != "finished") throw Error("job " + run.summary.state + ": " + run.summary.message);
    for (const auto& [layer, truth] : truths) {
      const auto& found = reports[layer];
      result.reported += static_cast<int>(found.size());
      char line[160];
      std::snprintf(line, sizeof line, "layer %d: truth %s %.1f mm2 at (%.1f, %.1f); %zu reported", layer,
                    truth.present ? "present" : "absent", truth.area_mm2, truth.centre.x(), truth.centre.y(),
                    found.size());
      result.trace.emplace_back(line);
      for (const auto& defect : found) {
        std::snprintf(line, sizeof line, "    %s at (%.1f, %.1f) box %.1f/%.1f/%.1f/%.1f %.1f mm2 %+.2f mm",
                      inspect::to_string(defect.type).c_str(), defect.centroid_mm.x(), defect.centroid_mm.y(),
                      defect.bbox_mm[0], defect.bbox_mm[1], defect.bbox_mm[2], defect.bbox_mm[3], defect.area_mm2,
                      defect.max_deviation_mm);
        result.trace.emplace_back(line);
      }
      if (truth.present && result.first_present < 0) result.first_present = layer;
      result.largest_mm2 = std::max(result.largest_mm2, truth.area_mm2);
      const auto holds = [](const Eigen::Vector2d& at, const inspect::Defect& defect) {
        return at.x() >= defect.bbox_mm[0] - 2 && at.x() <= defect.bbox_mm[2] + 2 && at.y() >= defect.bbox_mm[1] - 2 &&
               at.y() <= defect.bbox_mm[3] + 2;
      };
      for (const auto& defect : found) {
        const bool whole_part = is_whole_part(c.kind);
        const bool finds = (truth.present && holds(truth.centre, defect)) || (whole_part && truth.present);
        // A report of a real deviation, if smaller than the targets' smallest, is no false alarm.
        const bool real = finds || (truth.any && (whole_part || holds(truth.any_centre, defect)));
        if (real) ++result.matched_reports;
        if (finds) {
          if (result.first_found < 0) {
            result.first_found = layer;
            result.found = true;
            result.localisation_mm = whole_part ? 0.0 : (defect.centroid_mm - truth.centre).norm();
          }
        }
      }
    }
    // Shifts and detachments are whole-part defects; under-extrusion is a dip over its 5 x 5 mm box.
    result.target_size = result.first_present >= 0 && (is_whole_part(c.kind) || c.kind == "under30" ||
                                                       c.kind == "under50" || result.largest_mm2 >= 4.0);
  } catch (const Error& error) {
    result.error = error.what();
  }
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
  return result;
}

// Where a defect goes on a layer: `centre` when the layer's cross-section (its extrusion with the gaps of sparse
// infill closed) holds it, else the most interior point of the cross-section (the middle of a torus's band rather
// than its hole), ties going to the point nearest `centre`.
Eigen::Vector2d interior_point(const gcode::PrintAnalysis& analysis, int layer_index, const Eigen::Vector2d& centre) {
  const gcode::Layer& layer = analysis.layers[static_cast<std::size_t>(layer_index)];
  constexpr double kCell = 0.1;
  const double x0 = layer.bbox.min_x - 2, y0 = layer.bbox.min_y - 2;
  const int columns = static_cast<int>((layer.bbox.max_x - layer.bbox.min_x + 4) / kCell) + 1;
  const int rows = static_cast<int>((layer.bbox.max_y - layer.bbox.min_y + 4) / kCell) + 1;
  if (columns <= 0 || rows <= 0 || columns > 20000 || rows > 20000) return centre;
  cv::Mat1b laid = cv::Mat1b::zeros(rows, columns);
  const auto pixel = [&](const std::array<double, 3>& p) {
    return cv::Point(static_cast<int>(std::lround((p[0] - x0) / kCell)),
                     static_cast<int>(std::lround((p[1] - y0) / kCell)));
  };
  for (std::size_t i = layer.segment_begin; i < layer.segment_end && i < analysis.segments.size(); ++i) {
    const gcode::Segment& segment = analysis.segments[i];
    const double width = segment.width_mm > 0 ? segment.width_mm : 0.45;
    cv::line(laid, pixel(segment.from), pixel(segment.to), 255,
             std::max(1, static_cast<int>(std::lround(width / kCell))));
  }
  const int close = static_cast<int>(std::lround(8.0 / kCell));
  cv::morphologyEx(laid, laid, cv::MORPH_CLOSE, cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(close, close)));
  const cv::Point at_centre(static_cast<int>(std::lround((centre.x() - x0) / kCell)),
                            static_cast<int>(std::lround((centre.y() - y0) / kCell)));
  if (at_centre.inside(cv::Rect(0, 0, columns, rows)) && laid(at_centre) != 0) return centre;
  cv::Mat1f distance;
  cv::distanceTransform(laid, distance, cv::DIST_L2, 5);
  double best_score = -1e9;
  Eigen::Vector2d best = centre;
  for (int r = 0; r < rows; ++r) {
    for (int c = 0; c < columns; ++c) {
      if (laid(r, c) == 0) continue;
      const Eigen::Vector2d at(x0 + c * kCell, y0 + r * kCell);
      // Within 0.5 mm of the deepest distance counts as a tie.
      const double score = std::floor(distance(r, c) * kCell / 0.5) - 1e-3 * (at - centre).norm();
      if (score > best_score) {
        best_score = score;
        best = at;
      }
    }
  }
  return best;
}

// Where the line at `y` first meets the layer's extrusion coming from -X (the layer's left edge if it meets none):
// the part's outer wall, for a defect that takes walls and infill together.
double left_edge(const gcode::PrintAnalysis& analysis, int layer_index, double y) {
  const gcode::Layer& layer = analysis.layers[static_cast<std::size_t>(layer_index)];
  double edge = std::numeric_limits<double>::infinity();
  for (std::size_t i = layer.segment_begin; i < layer.segment_end && i < analysis.segments.size(); ++i) {
    const auto& from = analysis.segments[i].from;
    const auto& to = analysis.segments[i].to;
    if ((from[1] - y) * (to[1] - y) > 0) continue;  // both ends on one side
    const double dy = to[1] - from[1];
    const double x = std::abs(dy) < 1e-9 ? std::min(from[0], to[0]) : from[0] + (y - from[1]) / dy * (to[0] - from[0]);
    edge = std::min(edge, x);
  }
  return std::isfinite(edge) ? edge : layer.bbox.min_x;
}

std::vector<int> window(int from, int to, int layer_count) {
  std::vector<int> layers;
  for (int l = std::max(0, from); l <= std::min(to, layer_count - 1); ++l) layers.push_back(l);
  return layers;
}

std::string box_spec(double x0, double y0, double x1, double y1) {
  char text[96];
  std::snprintf(text, sizeof text, "box=%.2f/%.2f/%.2f/%.2f", x0, y0, x1, y1);
  return text;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Defect benchmark: recall, precision, localisation and delay on the virtual printer"};
  std::string data_dir = LAYERSCAN_SHARED_DATA_DIR;
  std::string source_dir = LAYERSCAN_SOURCE_DIR;
  double speedup = 3000.0;
  std::string only;
  std::string kinds = "skip2,skip4,under30,clog,clogall,under50,shift05,shift05x,shift10x,blob1,detach";
  bool clean = true;
  int clean_every = 3;
  bool json_output = false;
  std::string clean_faults;
  std::string keep;
  bool verbose = false;
  ScanMode mode;
  std::string config_file = std::string(LAYERSCAN_SOURCE_DIR) + "/configs/ender3-virtual.json";
  app.add_option("--config", config_file, "Printer and scanner profile (its \"defects\" section sets the thresholds)");
  app.add_option("--keep", keep, "Keep the job folders (layer reports) in this folder instead of a temporary one");
  app.add_flag("--verbose", verbose, "Per case and scanned layer: the truth and the reported defects");
  app.add_option("--data", data_dir, "Shared data folder (gcode/ and models/)");
  app.add_option("--speedup", speedup, "Virtual printer speed-up");
  app.add_option("--only", only, "Only parts whose name contains this");
  app.add_option("--kinds", kinds, "Defect kinds to run");
  app.add_option("--clean-every", clean_every,
                 "Clean prints: scan every N-th layer (0: no clean runs; with --scan other than window: any N > 0 "
                 "runs them on that schedule)");
  app.add_option("--scan", mode.scan,
                 "window: each case's layers around its defect; or a schedule of the whole print for the cases "
                 "and the clean prints: profile, every, every:N, budget[:P%], ...");
  app.add_option("--method", mode.method, "stepped, sweep or profile (the profile's scan_plan.method)");
  app.add_flag("--json", json_output, "Print the results as JSON");
  double texture_mm = 0.0;
  app.add_option("--texture", texture_mm,
                 "Real-surface texture the virtual scanner sees: its robust spread in mm (the shared staircase: "
                 "0.046-0.061), virtual_printer.deposition.surface_texture_mm; 0: the profile's")
      ->check(CLI::Range(0.0, 1.0));
  bool no_model = false;
  app.add_flag("--no-model", no_model, "Judge every print against its G-code's toolpaths (an upload without its STL)");
  app.add_option("--clean-faults", clean_faults,
                 "Protocol faults for the clean prints, e.g. the printer-link soak's "
                 "corrupt_in=0.01,corrupt_out=0.01,drop_ok=0.01,dup_ok=0.005,resend_without_ok=0.5,busy_storm=0.002");
  CLI11_PARSE(app, argc, argv);
  std::set<std::string> wanted_kinds;
  for (std::size_t start = 0; start <= kinds.size();) {
    const std::size_t comma = std::min(kinds.find(',', start), kinds.size());
    if (comma > start) wanted_kinds.insert(kinds.substr(start, comma - start));
    start = comma + 1;
  }
  const auto wanted = [&](const std::string& kind) { return wanted_kinds.count(kind) > 0; };
  spdlog::set_level(spdlog::level::err);
  clean = clean_every > 0;
  mode.with_model = !no_model;

  testing::TempFolder temporary;
  if (texture_mm > 0.0) {  // the profile with the texture set, as a user's would carry it
    nlohmann::json textured = nlohmann::json::parse(read_file(config_file));
    textured["virtual_printer"]["deposition"]["surface_texture_mm"] = texture_mm;
    config_file = (temporary.path() / "profile-textured.json").string();
    write_file_atomically(config_file, textured.dump(2));
  }
  const ConfigNode profile = load_config(config_file);
  std::vector<Part> parts{{"demo_step", std::filesystem::path(source_dir) / "daemon/demo/demo_step.gcode",
                           std::filesystem::path(source_dir) / "daemon/demo/demo_step.stl"}};
  const std::filesystem::path shared(data_dir);
  if (std::filesystem::is_directory(shared / "gcode")) {
    const std::vector<std::array<std::string, 2>> shared_parts{
        {"box_prusa_relE_zhop.gcode", "box.stl"},    {"cylinder_prusa_fwretract.gcode", "cylinder.stl"},
        {"pyramid_prusa_absE.gcode", "pyramid.stl"}, {"hexnut_prusa_absE.gcode", "M3_hex_nut.stl"},
        {"torus_prusa_absE.gcode", "torus.stl"},     {"cone_cura.gcode", "cone.stl"},
        {"cylinder_cura.gcode", "cylinder.stl"},     {"sphere_cura_zhop.gcode", "sphere.stl"}};
    for (const auto& [gcode, stl] : shared_parts) {
      parts.push_back(
          {std::filesystem::path(gcode).stem().string(), shared / "gcode" / gcode, shared / "models" / stl});
    }
  } else {
    std::fprintf(stderr, "note: %s is absent; only the bundled demo part is used\n", (shared / "gcode").c_str());
  }
  const std::filesystem::path work = keep.empty() ? temporary.path() : std::filesystem::path(keep);
  if (!keep.empty()) std::filesystem::create_directories(work);
  std::vector<CaseResult> results;
  std::vector<nlohmann::json> clean_results;
  for (const Part& part : parts) {
    if (!only.empty() && part.name.find(only) == std::string::npos) continue;
    // Where to put defects: material defects in the part's top solid layers, at the centre of the cross-section
    // (solid surfaces, in the camera's view); mid-height material defects (a clog over a corner of walls and
    // sparse infill, a clog of whole layers, 50 % under-extrusion over the corner), a shift, a blob and a
    // detachment at mid-height.
    gcode::PrintAnalysis analysis;
    try {
      const ScanMode probe_mode;  // the analysis does not depend on the schedule
      PrintJob probe(settings_for(profile, part, work / "probe", {0}, probe_mode), {});
      gcode::AnalysisOptions with_segments =
          settings_for(profile, part, work / "probe", {0}, probe_mode).injection.analysis;
      with_segments.keep_segments = true;
      analysis = gcode::analyze_print(read_file(part.gcode), gcode::MachineProfile::from_config(profile["machine"]),
                                      with_segments);
      if (analysis.layers.size() != probe.injection().analysis.layers.size()) throw Error("layer count differs");
    } catch (const Error& error) {
      std::fprintf(stderr, "%s: skipped: %s\n", part.name.c_str(), error.what());
      continue;
    }
    const int count = static_cast<int>(analysis.layers.size());
    const int mid = count / 2;
    const int top = std::max(1, count - 4);
    const auto& layer = analysis.layers[static_cast<std::size_t>(mid)];
    const auto& top_layer = analysis.layers[static_cast<std::size_t>(top)];
    const double z = layer.z_mm;
    const double z_top = top_layer.z_mm;
    const double h = top_layer.height_mm > 0 ? top_layer.height_mm : 0.2;
    const Eigen::Vector2d top_centre = interior_point(
        analysis, top,
        {(top_layer.bbox.min_x + top_layer.bbox.max_x) / 2, (top_layer.bbox.min_y + top_layer.bbox.max_y) / 2});
    const Eigen::Vector2d mid_centre = interior_point(
        analysis, mid, {(layer.bbox.min_x + layer.bbox.max_x) / 2, (layer.bbox.min_y + layer.bbox.max_y) / 2});
    const double cx = top_centre.x();
    const double cy = top_centre.y();
    const auto z_range = [&](int layers) {
      char text[64];
      std::snprintf(text, sizeof text, "z=%.3f-%.3f", z_top - 0.01, z_top + (layers - 1) * h + 0.01);
      return std::string(text);
    };
    std::vector<Case> cases;
    // Missing material as deep as the targets ask (>= 0.4 mm): three layers, more where layers are thin, ending
    // where the others end (one layer below the top ones).
    const int skipped = std::max(3, static_cast<int>(std::ceil(0.45 / h - 1e-9)));
    const int skip_top = std::max(1, top + 3 - skipped);
    const auto skip_range = [&]() {
      char text[64];
      const double from = analysis.layers[static_cast<std::size_t>(skip_top)].z_mm;
      std::snprintf(text, sizeof text, "z=%.3f-%.3f", from - 0.01, z_top + 2 * h + 0.01);
      return std::string(text);
    };
    if (wanted("skip2"))
      cases.push_back({part, "skip2", "skip:" + skip_range() + "," + box_spec(cx - 1, cy - 1, cx + 1, cy + 1),
                       window(skip_top - 1, count - 1, count), skip_top});
    if (wanted("skip4"))
      cases.push_back({part, "skip4", "skip:" + skip_range() + "," + box_spec(cx - 2, cy - 2, cx + 2, cy + 2),
                       window(skip_top - 1, count - 1, count), skip_top});
    if (wanted("under30"))
      cases.push_back({part, "under30",
                       "factor:factor=0.7," + z_range(4) + "," + box_spec(cx - 2.5, cy - 2.5, cx + 2.5, cy + 2.5),
                       window(top - 1, count - 1, count), top});
    // The steps are lost when the head comes down to the mid layer: a range, so that the reference scan or a
    // scan block above the print (of a part lower than the scan clearance) does not shift the whole print.
    // Across the scan axis (Y) and along it (X, where the profiles are one 1 mm step apart).
    for (const auto& [kind, dx, dy] :
         {std::tuple{"shift05", 0.0, 0.5}, {"shift05x", 0.5, 0.0}, {"shift10x", 1.0, 0.0}}) {
      if (!wanted(kind)) continue;
      char spec[96];
      std::snprintf(spec, sizeof spec, "shift:z=%.3f-%.3f,dx=%.1f,dy=%.1f", z - 0.01, z + 0.01, dx, dy);
      cases.push_back({part, kind, spec, window(mid - 1, mid + 2, count), mid});
    }
    if (wanted("blob1")) {
      char spec[128];
      std::snprintf(spec, sizeof spec, "blob:z=%.3f,at=%.2f/%.2f,d=2.5,h=1", z - 0.01, mid_centre.x(), mid_centre.y());
      cases.push_back({part, "blob1", spec, window(mid - 1, mid + 1, count), mid});
    }
    if (wanted("detach"))
      cases.push_back({part, "detach",
                       "detach:z=" + gcode::format_fixed(z - 0.01, 3) + "," +
                           box_spec(layer.bbox_so_far.min_x - 1, layer.bbox_so_far.min_y - 1,
                                    layer.bbox_so_far.max_x + 1, layer.bbox_so_far.max_y + 1),
                       window(mid - 1, mid + 1, count), mid});
    // Mid-height: as many layers as make 1.2 mm (a clog the user would see), from the mid layer on; the corner box
    // is 6.5 x 6.5 mm, from 1 mm outside the part's left wall inwards.
    const double h_mid = layer.height_mm > 0 ? layer.height_mm : 0.2;
    const int clogged = std::max(2, static_cast<int>(std::ceil(1.2 / h_mid - 1e-9)));
    char mid_range[64];
    std::snprintf(mid_range, sizeof mid_range, "z=%.3f-%.3f", z - 0.01, z + (clogged - 1) * h_mid + 0.01);
    const double edge = left_edge(analysis, mid, mid_centre.y());
    const std::string corner = box_spec(edge - 1, mid_centre.y() - 3.25, edge + 5.5, mid_centre.y() + 3.25);
    const std::vector<int> mid_window = window(mid - 1, mid + clogged + 1, count);
    if (wanted("clog"))
      cases.push_back({part, "clog", "skip:" + std::string(mid_range) + "," + corner, mid_window, mid});
    if (wanted("clogall"))
      cases.push_back({part, "clogall",
                       "skip:" + std::string(mid_range) + "," +
                           box_spec(layer.bbox_so_far.min_x - 1, layer.bbox_so_far.min_y - 1,
                                    layer.bbox_so_far.max_x + 1, layer.bbox_so_far.max_y + 1),
                       mid_window, mid});
    if (wanted("under50"))
      cases.push_back({part, "under50", "factor:factor=0.5," + std::string(mid_range) + "," + corner, mid_window, mid});
    for (const Case& c : cases) {
      results.push_back(run_case(profile, c, mode, speedup, work / (part.name + "_" + c.kind)));
      const CaseResult& r = results.back();
      std::fprintf(stderr, "%-28s %-8s %s%s (%.0f s)\n", part.name.c_str(), c.kind.c_str(),
                   r.error.empty() ? (r.found ? "found" : "MISSED") : "error: ", r.error.c_str(), r.seconds);
      if (verbose) {
        std::fprintf(stderr, "    %s\n", c.spec.c_str());
        for (const auto& line : r.trace) std::fprintf(stderr, "    %s\n", line.c_str());
      }
    }
    if (clean) {
      std::vector<int> layers;
      for (int l = 0; l < count; l += clean_every) layers.push_back(l);
      const auto started = std::chrono::steady_clock::now();
      nlohmann::json entry{{"part", part.name}, {"layers_scanned", 0}, {"layers_with_alarm", 0}};
      try {
        VirtualRigOptions options;
        options.speedup = speedup;
        options.faults = clean_faults;
        VirtualRig rig(profile, options);
        PrintJobSettings settings = settings_for(profile, part, work / (part.name + "_clean"), layers, mode);
        settings.printer_time_scale = rig.sweep_speedup();
        if (!clean_faults.empty()) {
          settings.client = fast_faulty_link_options();
        }
        PrintJob job(settings, {});
        JobControl control;
        const PrintJobResult run = job.run(rig.port(), rig.camera(), control);
        int alarms = 0;
        const nlohmann::json report = nlohmann::json::parse(read_file(run.folder / "report.json"));
        double worst_median_abs = 0.0;
        double worst_surface = 0.0;  // over the layers with a solid surface of at least 2 x 2 mm
        double lowest_surface = 0.0, highest_surface = 0.0;  // their signed median deviation
        int surface_layers = 0;
        double coverage = 0.0;
        for (const auto& l : report["layers"]) {
          if (!l["defects"].empty()) ++alarms;
          for (const auto& defect : l["defects"]) {
            if (verbose) std::fprintf(stderr, "    clean layer %d: %s\n", l.value("index", -1), defect.dump().c_str());
          }
          worst_median_abs = std::max(worst_median_abs, l.value("median_abs_deviation_mm", 0.0));
          if (l.value("surface_area_mm2", 0.0) >= 4.0) {
            ++surface_layers;
            worst_surface = std::max(worst_surface, l.value("surface_median_abs_deviation_mm", 0.0));
            lowest_surface = std::min(lowest_surface, l.value("surface_median_deviation_mm", 0.0));
            highest_surface = std::max(highest_surface, l.value("surface_median_deviation_mm", 0.0));
          }
          coverage += l.value("coverage", 0.0);
        }
        entry["worst_median_abs_deviation_mm"] = worst_median_abs;
        entry["worst_surface_median_abs_deviation_mm"] = worst_surface;
        entry["surface_median_deviation_range_mm"] = {lowest_surface, highest_surface};
        entry["surface_layers"] = surface_layers;
        entry["mean_coverage"] = report["layers"].empty() ? 0.0 : coverage / report["layers"].size();
        entry["layers_scanned"] = run.layers_scanned;
        entry["layers_with_alarm"] = alarms;
        entry["state"] = run.summary.state;
      } catch (const Error& error) {
        entry["error"] = error.what();
      }
      entry["seconds"] = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
      std::fprintf(stderr, "%-28s clean    %d/%d layers with an alarm (%.0f s)\n", part.name.c_str(),
                   entry["layers_with_alarm"].get<int>(), entry["layers_scanned"].get<int>(),
                   entry["seconds"].get<double>());
      clean_results.push_back(entry);
    }
  }

  // Summary per kind.
  std::map<std::string, std::vector<const CaseResult*>> by_kind;
  for (const auto& r : results) by_kind[r.c.kind].push_back(&r);
  if (json_output) {
    nlohmann::json out{{"cases", nlohmann::json::array()}, {"clean", clean_results}};
    for (const auto& r : results) {
      out["cases"].push_back(
          {{"part", r.c.part.name},
           {"kind", r.c.kind},
           {"spec", r.c.spec},
           {"found", r.found},
           {"first_present", r.first_present},
           {"first_found", r.first_found},
           {"defect_layer", r.c.defect_layer},
           {"largest_mm2", r.largest_mm2},
           {"target_size", r.target_size},
           {"localisation_mm", std::isfinite(r.localisation_mm) ? nlohmann::json(r.localisation_mm) : nlohmann::json()},
           {"reported", r.reported},
           {"matched", r.matched_reports},
           {"error", r.error},
           {"seconds", r.seconds}});
    }
    std::cout << out.dump(2) << "\n";
    return 0;
  }
  std::printf("%-8s %5s %7s %7s %13s %9s %10s %9s %14s\n", "kind", "cases", "present", "recall", "target_recall",
              "precision", "loc_mm", "delay", "late max/mean");
  for (const auto& [kind, list] : by_kind) {
    int found = 0, present = 0, reported = 0, matched = 0, delays = 0, targets = 0, targets_found = 0;
    double localisation = 0, delay = 0;
    int late_max = 0, late_sum = 0, lates = 0;  // first found minus the defect's first layer
    int localised = 0;
    for (const CaseResult* r : list) {
      if (r->first_present >= 0) ++present;
      if (r->found) ++found;
      if (r->target_size) {
        ++targets;
        if (r->found) ++targets_found;
      }
      reported += r->reported;
      matched += r->matched_reports;
      if (std::isfinite(r->localisation_mm)) {
        localisation += r->localisation_mm;
        ++localised;
      }
      if (r->found) {
        late_max = std::max(late_max, r->first_found - r->c.defect_layer);
        late_sum += r->first_found - r->c.defect_layer;
        ++lates;
      }
      if (r->found && r->first_present >= 0) {
        delay = std::max(delay, static_cast<double>(r->first_found - r->first_present));
        ++delays;
      }
    }
    char target_recall[32];
    std::snprintf(target_recall, sizeof target_recall, "%.2f (%d)",
                  targets > 0 ? static_cast<double>(targets_found) / targets : 0.0, targets);
    char late[32] = "-";
    if (lates > 0) std::snprintf(late, sizeof late, "%d / %.1f", late_max, static_cast<double>(late_sum) / lates);
    std::printf("%-8s %5zu %7d %7.2f %13s %9.2f %10.2f %9.0f %14s\n", kind.c_str(), list.size(), present,
                present > 0 ? static_cast<double>(found) / present : 0.0, target_recall,
                reported > 0 ? static_cast<double>(matched) / reported : 1.0,
                localised ? localisation / localised : NAN, delays ? delay : NAN, late);
  }
  int scanned = 0, alarms = 0;
  for (const auto& entry : clean_results) {
    scanned += entry["layers_scanned"].get<int>();
    alarms += entry["layers_with_alarm"].get<int>();
    const auto signed_range = entry.value("surface_median_deviation_range_mm", std::vector<double>{0.0, 0.0});
    std::printf(
        "clean %-28s %3d/%3d scanned layers with a false alarm; worst layer median |dev| %.3f mm, on solid "
        "surfaces %.3f mm (%d layers, signed median %+.3f..%+.3f mm); coverage %.2f%s\n",
        entry["part"].get<std::string>().c_str(), entry["layers_with_alarm"].get<int>(),
        entry["layers_scanned"].get<int>(), entry.value("worst_median_abs_deviation_mm", 0.0),
        entry.value("worst_surface_median_abs_deviation_mm", 0.0), entry.value("surface_layers", 0), signed_range[0],
        signed_range[1], entry.value("mean_coverage", 0.0),
        entry.contains("error") ? (" (" + entry["error"].get<std::string>() + ")").c_str() : "");
  }
  if (scanned > 0)
    std::printf("false alarms: %.1f %% of %d scanned layers of clean prints\n", 100.0 * alarms / scanned, scanned);
  std::printf(
      "recall: present cases found; target_recall: of those at least 2 x 2 mm (0.4 mm off over 4 mm2) at some "
      "scanned layer, and their count; precision: reports that match a true deviation; loc: reported centroid "
      "to true centre; delay: worst first-found minus first-present layer (of the scanned ones); late: first-found "
      "minus the defect's first layer, worst and mean\n");
  return 0;
}
