#include "layerscan/inspect/replay.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <exception>
#include <mutex>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <thread>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/common/text.h"
#include "layerscan/inspect/laser_line.h"

namespace layerscan::inspect {

std::string ReplayOptions::check() const {
  if (const auto problem = geometry.check(); !problem.empty()) return problem;
  if (const auto problem = profile.extraction.check(); !problem.empty()) return problem;
  if (const auto problem = profile.drift.check(); !problem.empty()) return problem;
  if (const auto problem = profile.filter.check(); !problem.empty()) return problem;
  if (const auto problem = levels.check(); !problem.empty()) return problem;
  if (threads < 0) return "threads must be >= 0";
  if (!(min_reference_fraction >= 0 && min_reference_fraction <= 1)) return "min_reference_fraction must be in [0, 1]";
  return {};
}

std::vector<HeightLevel> ReplayResult::object_levels() const {
  std::vector<HeightLevel> above;
  for (std::size_t i = 0; i < levels.size(); ++i) {
    if (!bed_level_index || i > *bed_level_index) above.push_back(levels[i]);
  }
  return above;
}

namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) { return std::chrono::duration<double>(Clock::now() - start).count(); }

struct FrameLines {
  LaserLine reference;
  LaserLine scan;
  cv::Mat overlay;
  double decode_s = 0.0;
  double extract_s = 0.0;
};

// Decodes and extracts one frame pair. Runs on worker threads; everything it touches is its own.
FrameLines process_pair(const std::filesystem::path& reference_file, const std::filesystem::path& scan_file,
                        cv::Size frame_size, const ReplayOptions& options) {
  FrameLines lines;
  auto start = Clock::now();
  const cv::Mat reference = load_frame(reference_file, frame_size);
  const cv::Mat scan = load_frame(scan_file, frame_size);
  lines.decode_s = seconds_since(start);
  start = Clock::now();
  lines.reference = extract_laser_line(reference, options.profile.extraction);
  lines.scan = extract_laser_line(scan, options.profile.extraction);
  lines.extract_s = seconds_since(start);
  if (options.keep_overlays) {
    lines.overlay = draw_line_overlay(scan, lines.scan);
    for (std::size_t row = 0; row < lines.reference.rows.size(); ++row) {
      const auto& measurement = lines.reference.rows[row];
      if (measurement.valid) {
        cv::circle(lines.overlay,
                   cv::Point(static_cast<int>(std::lround(measurement.column_px)), static_cast<int>(row)), 0,
                   cv::Scalar(255, 160, 0), cv::FILLED);
      }
    }
  }
  return lines;
}

// Runs `work(i)` for i in [0, count) on `threads` workers; the first exception is rethrown after all stop.
void parallel_for_each(std::size_t count, int threads, const std::function<void(std::size_t)>& work) {
  std::atomic<std::size_t> next{0};
  std::atomic<bool> failed{false};
  std::exception_ptr first_error;
  std::mutex error_mutex;
  const auto worker = [&] {
    while (!failed) {
      const std::size_t i = next++;
      if (i >= count) return;
      try {
        work(i);
      } catch (...) {
        std::lock_guard lock(error_mutex);
        if (!first_error) first_error = std::current_exception();
        failed = true;
      }
    }
  };
  std::vector<std::thread> pool;
  for (int t = 1; t < threads; ++t) pool.emplace_back(worker);
  worker();
  for (auto& thread : pool) thread.join();
  if (first_error) std::rethrow_exception(first_error);
}

// Stage 1: lines of every frame pair (parallel; the slow part), in the columns an unflipped camera would have seen.
std::vector<FrameLines> extract_frame_lines(const std::vector<std::filesystem::path>& reference_files,
                                            const std::vector<std::filesystem::path>& scan_files, std::size_t count,
                                            cv::Size frame_size, const ReplayOptions& options) {
  const CameraMount& mount = options.profile.mount;
  std::vector<FrameLines> lines(count);
  std::mutex progress_mutex;
  std::size_t done = 0;
  const int threads =
      options.threads > 0 ? options.threads : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  parallel_for_each(count, threads, [&](std::size_t i) {
    lines[i] = process_pair(reference_files[i], scan_files[i], frame_size, options);
    if (mount.mirrored) {  // the columns an unflipped camera would have seen (camera_frame.h)
      for (auto* line : {&lines[i].reference, &lines[i].scan}) {
        for (auto& row : line->rows) row.column_px = mount.unmirrored_column_px(row.column_px, frame_size.width);
      }
    }
    std::lock_guard lock(progress_mutex);
    ++done;
    if (options.progress) options.progress(done, count);
  });
  return lines;
}

using Displacements = std::vector<std::vector<std::optional<double>>>;

// Stage 2: displacements, checked per frame; fills in the frames' files and line counts, the decode and extraction
// timings and the warnings. Throws DataError on a reference frame without a line, or a scan mostly without one.
Displacements frame_displacements(const std::vector<FrameLines>& lines,
                                  const std::vector<std::filesystem::path>& reference_files,
                                  const std::vector<std::filesystem::path>& scan_files, const ReplayOptions& options,
                                  ReplayResult& result) {
  const std::size_t count = lines.size();
  const int rows = result.frame_size.height;
  Displacements displacements(count, std::vector<std::optional<double>>(rows));
  result.frames.resize(count);
  int frames_without_line = 0;
  for (std::size_t i = 0; i < count; ++i) {
    auto& frame = result.frames[i];
    frame.reference_file = reference_files[i];
    frame.scan_file = scan_files[i];
    frame.reference_rows = lines[i].reference.valid_count();
    frame.scan_rows = lines[i].scan.valid_count();
    result.timings.decode_s += lines[i].decode_s;
    result.timings.extract_s += lines[i].extract_s;
    if (frame.reference_rows < options.min_reference_fraction * rows) {
      throw DataError(frame.reference_file.string() + ": no usable laser line in this reference frame (" +
                      std::to_string(frame.reference_rows) + " of " + std::to_string(rows) +
                      " rows): check the folder and the extraction settings");
    }
    if (frame.scan_rows == 0) {
      ++frames_without_line;
      result.warnings.push_back(frame.scan_file.string() + ": no laser line found; the frame reads as unmeasured");
    }
    const Profile reference = smooth_mean(to_profile(lines[i].reference), options.profile.filter.reference_window_rows);
    const Profile scan = to_profile(lines[i].scan);
    Profile displacement(static_cast<std::size_t>(rows));
    for (std::size_t row = 0; row < static_cast<std::size_t>(rows); ++row) {
      if (lines[i].scan.rows[row].ambiguous) ++frame.ambiguous_rows;
      if (reference[row] && scan[row]) displacement[row] = *reference[row] - *scan[row];
    }
    displacements[i] = smooth_median(displacement, options.profile.filter.scan_median_rows);
  }
  if (frames_without_line * 2 > static_cast<int>(count)) {
    throw DataError(options.scan_folder.string() + ": no laser line in " + std::to_string(frames_without_line) +
                    " of " + std::to_string(count) +
                    " frames: not a laser scan, or the extraction settings do not fit");
  }
  return displacements;
}

// Stage 3a: drift registration on the bare bed; the frames' drift and the warnings about it.
std::vector<BedRegistration> register_drift(const Displacements& displacements, const ReplayOptions& options,
                                            ReplayResult& result) {
  const auto drift = register_scan_on_bed(displacements, options.profile.drift);
  int interpolated = 0;
  for (std::size_t i = 0; i < displacements.size(); ++i) {
    result.frames[i].drift = drift[i];
    if (drift[i].source == BedRegistration::Source::kInterpolated) ++interpolated;
  }
  if (options.profile.drift.enabled && !drift.empty() &&
      drift.front().source == BedRegistration::Source::kUnavailable) {
    result.warnings.push_back("drift compensation: no frame saw enough bare bed; heights are not re-registered");
  } else if (interpolated > 0) {
    result.warnings.push_back("drift compensation: " + std::to_string(interpolated) +
                              " frame(s) saw too little bare bed; their offset is interpolated from neighbours");
  }
  return drift;
}

// Stage 3b: drift-compensated heights per cell, the point cloud, and the samples the levels are found from.
std::vector<HeightSample> triangulate_heights(const std::vector<FrameLines>& lines, const Displacements& displacements,
                                              const std::vector<BedRegistration>& drift, const ReplayOptions& options,
                                              ReplayResult& result) {
  const std::size_t count = lines.size();
  const int rows = result.frame_size.height;
  const auto& geometry = options.geometry;
  const double max_height = options.max_height_fraction_of_camera_distance * geometry.camera_to_bed_mm;
  const double cx = options.profile.camera.cx_px;
  const double cy = options.profile.camera.cy_px;
  const double focal_mm_scale = geometry.pixels_per_mm * geometry.camera_to_bed_mm;  // px per (mm / mm depth)
  result.heights = StepHeightMap(static_cast<int>(count), rows, options.profile.step_mm);
  std::vector<HeightSample> level_samples;
  for (std::size_t i = 0; i < count; ++i) {
    for (int row = 0; row < rows; ++row) {
      const auto& reference = lines[i].reference.rows[static_cast<std::size_t>(row)];
      const auto& scan = lines[i].scan.rows[static_cast<std::size_t>(row)];
      auto& state = result.heights.state(static_cast<int>(i), row);
      if (!reference.valid) {
        state = static_cast<std::uint8_t>(CellState::kNoReference);
        continue;
      }
      if (!scan.valid) {
        state = static_cast<std::uint8_t>(CellState::kOccluded);
        continue;
      }
      const double corrected =
          *displacements[i][static_cast<std::size_t>(row)] - drift[i].bed_displacement_px(row, rows / 2);
      const double height = geometry.height_mm(corrected);
      if (!std::isfinite(height) || height < options.min_height_mm || height > max_height) {
        state = static_cast<std::uint8_t>(CellState::kRejected);
        continue;
      }
      state = static_cast<std::uint8_t>(CellState::kValid);
      result.heights.height_mm(static_cast<int>(i), row) = static_cast<float>(height);
      result.heights.displacement_px(static_cast<int>(i), row) = static_cast<float>(corrected);
      // Perspective: at height h a pixel spans (D - h) / (k D) mm.
      const double mm_per_px = (geometry.camera_to_bed_mm - height) / focal_mm_scale;
      const double along_scan = static_cast<double>(i) * options.profile.step_mm + (scan.column_px - cx) * mm_per_px;
      const double along_rows = -(row - cy) * mm_per_px;  // rows run along -Y (camera_frame.h)
      result.points_mm.emplace_back(along_scan, along_rows, height);
      level_samples.push_back({height, options.profile.step_mm * mm_per_px});
    }
  }
  return level_samples;
}

// Levels, and which one is the bare bed (the lowest level within 1 mm of zero).
void find_bed_level(const std::vector<HeightSample>& level_samples, const ReplayOptions& options,
                    ReplayResult& result) {
  result.levels = find_levels(level_samples, options.levels);
  for (std::size_t i = 0; i < result.levels.size(); ++i) {
    if (std::abs(result.levels[i].height_mm) <= 1.0) {
      result.bed_level_index = i;
      break;
    }
  }
}

// Flatness of the bare bed away from the object: exclude cells near anything that is not bed.
BedFlatness bed_flatness(const StepHeightMap& heights) {
  const int rows = heights.image_rows();
  cv::Mat1b object_mask(heights.state.size(), static_cast<std::uint8_t>(0));
  for (int i = 0; i < heights.steps(); ++i) {
    for (int row = 0; row < rows; ++row) {
      const auto state = static_cast<CellState>(heights.state(i, row));
      const float height = heights.height_mm(i, row);
      const bool bed_like = state == CellState::kNoReference || (state == CellState::kValid && std::abs(height) < 1.0f);
      if (!bed_like) object_mask(i, row) = 255;
    }
  }
  cv::Mat1b near_object;
  cv::dilate(object_mask, near_object, cv::getStructuringElement(cv::MORPH_RECT, cv::Size(41, 5)));
  std::vector<double> bed_heights;
  for (int i = 0; i < heights.steps(); ++i) {
    for (int row = 0; row < rows; ++row) {
      if (near_object(i, row) == 0 && heights.state(i, row) == static_cast<std::uint8_t>(CellState::kValid)) {
        bed_heights.push_back(heights.height_mm(i, row));
      }
    }
  }
  BedFlatness flatness;
  flatness.stats = robust_stats(bed_heights);
  if (!bed_heights.empty()) {
    for (auto& value : bed_heights) value = std::abs(value);
    const auto p95 = bed_heights.begin() + static_cast<std::ptrdiff_t>(0.95 * (bed_heights.size() - 1));
    std::nth_element(bed_heights.begin(), p95, bed_heights.end());
    flatness.abs_p95_mm = *p95;
  }
  return flatness;
}

}  // namespace

ReplayResult run_replay(const ReplayOptions& options) {
  if (const auto problem = options.check(); !problem.empty()) throw ConfigError("replay options: " + problem);
  if (options.profile.mount.rotation_deg != 0) {
    throw ConfigError(options.profile.source + ": camera.mount.rotation_deg: replay reads folders whose laser line " +
                      "runs along the image rows; only rotation 0 is supported here");
  }
  const auto wall_start = Clock::now();
  ReplayResult result;

  const auto reference_files = list_scan_frames(options.reference_folder);
  const auto scan_files = list_scan_frames(options.scan_folder);
  result.pairing = pair_frames(options.reference_folder, reference_files.size(), options.scan_folder, scan_files.size(),
                               options.allow_count_mismatch);
  if (!result.pairing.mismatch.empty()) result.warnings.push_back(result.pairing.mismatch);
  const std::size_t count = result.pairing.count;
  result.frame_size = load_frame(reference_files.front()).size();

  std::vector<FrameLines> lines = extract_frame_lines(reference_files, scan_files, count, result.frame_size, options);
  const auto triangulate_start = Clock::now();
  const Displacements displacements = frame_displacements(lines, reference_files, scan_files, options, result);
  const std::vector<BedRegistration> drift = register_drift(displacements, options, result);
  const std::vector<HeightSample> level_samples = triangulate_heights(lines, displacements, drift, options, result);
  try {
    result.bed_grid = BedHeightMap::from_points(result.points_mm, options.profile.heightmap.cell_mm);
  } catch (const DataError& error) {
    throw DataError(std::string(error.what()) + " (choose a larger heightmap.cell_mm" +
                    (options.profile.source.empty() ? std::string() : " in " + options.profile.source) + ")");
  }
  find_bed_level(level_samples, options, result);
  result.bed = bed_flatness(result.heights);
  result.timings.triangulate_s = seconds_since(triangulate_start);

  if (options.keep_overlays) {
    for (auto& frame_lines : lines) result.overlays.push_back(std::move(frame_lines.overlay));
  }
  result.timings.wall_s = seconds_since(wall_start);
  return result;
}

namespace {

std::string heights_csv(const StepHeightMap& heights) {
  std::string csv;
  csv.reserve(static_cast<std::size_t>(heights.steps()) * heights.image_rows() * 8);
  for (int step = 0; step < heights.steps(); ++step) {
    for (int row = 0; row < heights.image_rows(); ++row) {
      if (row > 0) csv += ',';
      const float height = heights.height_mm(step, row);
      if (std::isfinite(height)) csv += format_number(height, 4);
    }
    csv += '\n';
  }
  return csv;
}

std::string points_ply(const std::vector<Eigen::Vector3d>& points) {
  std::string ply = "ply\nformat ascii 1.0\ncomment layerscan replay point cloud, millimetres\nelement vertex " +
                    std::to_string(points.size()) +
                    "\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
  for (const auto& point : points) {
    ply += format_number(point.x(), 4) + ' ' + format_number(point.y(), 4) + ' ' + format_number(point.z(), 4) + '\n';
  }
  return ply;
}

void write_image(const std::filesystem::path& path, const cv::Mat& image) { write_image_file(path, image); }

nlohmann::json level_json(const HeightLevel& level) {
  return {{"height_mm", level.height_mm},
          {"spread_mm", level.spread_mm},
          {"area_mm2", level.area_mm2},
          {"cells", level.samples}};
}

}  // namespace

nlohmann::json replay_summary(const ReplayResult& result, const ReplayOptions& options) {
  const auto& heights = result.heights;
  nlohmann::json frames = nlohmann::json::array();
  for (std::size_t i = 0; i < result.frames.size(); ++i) {
    const auto& frame = result.frames[i];
    frames.push_back({{"step", i},
                      {"reference", frame.reference_file.filename().string()},
                      {"scan", frame.scan_file.filename().string()},
                      {"reference_rows", frame.reference_rows},
                      {"scan_rows", frame.scan_rows},
                      {"ambiguous_rows", frame.ambiguous_rows},
                      {"drift_offset_px", frame.drift.offset_px},
                      {"drift_tilt_px_per_row", frame.drift.tilt_px_per_row},
                      {"drift_source", to_string(frame.drift.source)},
                      {"drift_bed_rows", frame.drift.bed_rows}});
  }
  nlohmann::json levels = nlohmann::json::array();
  for (const auto& level : result.object_levels()) levels.push_back(level_json(level));
  const double total = static_cast<double>(heights.state.total());
  nlohmann::json summary = {
      {"reference_folder", options.reference_folder.string()},
      {"scan_folder", options.scan_folder.string()},
      {"frames", result.pairing.count},
      {"frame_size_px", {result.frame_size.width, result.frame_size.height}},
      {"pairing",
       {{"reference_frames", result.pairing.reference_total},
        {"scan_frames", result.pairing.scan_total},
        {"mismatch", result.pairing.mismatch}}},
      {"method", to_string(options.profile.extraction.method)},
      {"channel", to_string(options.profile.extraction.channel)},
      {"filter",
       {{"reference_window_rows", options.profile.filter.reference_window_rows},
        {"scan_median_rows", options.profile.filter.scan_median_rows}}},
      {"profile", {{"name", options.profile.name}, {"file", options.profile.source}}},
      {"calibration",
       {{"model", "reverse-geometry"},
        {"source", options.geometry_source},
        {"camera_to_bed_mm", options.geometry.camera_to_bed_mm},
        {"baseline_mm", options.geometry.baseline_mm},
        {"pixels_per_mm", options.geometry.pixels_per_mm}}},
      {"step_mm", options.profile.step_mm},
      {"cells",
       {{"total", heights.state.total()},
        {"valid", heights.count(CellState::kValid)},
        {"occluded", heights.count(CellState::kOccluded)},
        {"no_reference", heights.count(CellState::kNoReference)},
        {"rejected", heights.count(CellState::kRejected)}}},
      {"valid_fraction", heights.valid_fraction()},
      {"occluded_fraction", total > 0 ? heights.count(CellState::kOccluded) / total : 0.0},
      {"bed",
       {{"median_mm", result.bed.stats.median},
        {"robust_spread_mm", result.bed.stats.spread},
        {"abs_p95_mm", result.bed.abs_p95_mm},
        {"cells", result.bed.stats.count},
        {"note", "valid cells of the bare bed away from the object (cells near non-bed cells excluded)"}}},
      {"levels", levels},
      {"bed_grid",
       {{"file", "heightmap_bed.tiff"},
        {"cell_mm", result.bed_grid.cell_mm},
        {"origin_mm", {result.bed_grid.origin_mm.x(), result.bed_grid.origin_mm.y()}},
        {"size_cells", {result.bed_grid.height_mm.cols, result.bed_grid.height_mm.rows}},
        {"coverage", result.bed_grid.coverage()}}},
      {"points", result.points_mm.size()},
      {"drift", {{"enabled", options.profile.drift.enabled}, {"fit_tilt", options.profile.drift.fit_tilt}}},
      {"timings_s",
       {{"decode", result.timings.decode_s},
        {"extract", result.timings.extract_s},
        {"triangulate", result.timings.triangulate_s},
        {"wall", result.timings.wall_s}}},
      {"warnings", result.warnings},
      {"per_frame", frames},
  };
  return summary;
}

void write_replay_outputs(const ReplayResult& result, const ReplayOptions& options,
                          const std::filesystem::path& out_folder) {
  std::error_code error;
  std::filesystem::create_directories(out_folder, error);
  if (error) throw FileError(out_folder.string() + ": cannot create output folder: " + error.message());

  write_file_atomically(out_folder / "heights.csv", heights_csv(result.heights));
  write_file_atomically(out_folder / "points.ply", points_ply(result.points_mm));

  // Steps across, image rows down, each cell stretched to its physical size (step_mm by 1/k mm).
  const cv::Mat1f steps_across = result.heights.height_mm.t();
  const double row_mm = 1.0 / options.geometry.pixels_per_mm;
  const double pixels_per_mm = 8.0;
  const cv::Mat picture = render_height_image(
      steps_across, options.profile.step_mm * pixels_per_mm, row_mm * pixels_per_mm, robust_colour_scale(steps_across),
      "height (mm): " + std::to_string(result.heights.steps()) + " steps x " +
          std::to_string(result.heights.image_rows()) + " rows, " + to_string(options.profile.extraction.method));
  write_image(out_folder / "heightmap.png", picture);
  if (!result.bed_grid.height_mm.empty()) write_image(out_folder / "heightmap_bed.tiff", result.bed_grid.height_mm);

  if (!result.overlays.empty()) {
    const auto trace_folder = out_folder / "trace";
    std::filesystem::create_directories(trace_folder, error);
    if (error) throw FileError(trace_folder.string() + ": cannot create folder: " + error.message());
    for (std::size_t i = 0; i < result.overlays.size(); ++i) {
      char name[32];
      std::snprintf(name, sizeof(name), "%04zu.png", i);
      write_image(trace_folder / name, result.overlays[i]);
    }
  }
  // Last, so a present summary.json means the folder is complete.
  write_file_atomically(out_folder / "summary.json", replay_summary(result, options).dump(2) + "\n");
}

}  // namespace layerscan::inspect
