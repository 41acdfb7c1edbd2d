// The job's image-processing thread (inspection_worker.h): frames to height maps, scan blocks to layer results.
#include "inspection_worker.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <limits>

#include "layerscan/common/error.h"
#include "layerscan/daemon/print_job.h"
#include "layerscan/gcode/sweep.h"

namespace layerscan::daemon {

InspectionWorker::InspectionWorker(Inputs inputs, JobRecorder& recorder, std::optional<inspect::BedReference> bed)
    : in_(std::move(inputs)), recorder_(recorder), bed_(std::move(bed)) {
  thread_ = std::thread([this] { work(); });
}

InspectionWorker::~InspectionWorker() { finish(); }

void InspectionWorker::push_item(WorkItem item) {
  {
    std::lock_guard lock(mutex_);
    queue_.push_back(std::move(item));
  }
  ready_.notify_one();
}

void InspectionWorker::finish() {
  {
    std::lock_guard lock(mutex_);
    no_more_work_ = true;
  }
  ready_.notify_one();
  if (thread_.joinable()) thread_.join();
}

void InspectionWorker::work() {
  for (;;) {
    WorkItem item;
    {
      std::unique_lock lock(mutex_);
      ready_.wait(lock, [&] { return !queue_.empty() || no_more_work_; });
      if (queue_.empty()) return;
      item = std::move(queue_.front());
      queue_.pop_front();
    }
    try {
      if (auto* frame = std::get_if<FrameItem>(&item)) {
        process(*frame);
      } else {
        finish_scan(std::get<ScanEndItem>(item));
      }
    } catch (const std::exception& error) {
      // A bad frame or layer never takes down the print: it is reported and skipped.
      spdlog::error("inspection: {}", error.what());
      if (failure_.empty()) failure_ = error.what();
    }
  }
}

inspect::GridGeometry InspectionWorker::grid_for_layer(const ScanLayer& layer, int& rows, int& columns) const {
  const gcode::BedBox& box = layer.is_reference()
                                 ? in_.analysis.print_bbox
                                 : in_.analysis.layers[static_cast<std::size_t>(layer.index())].bbox_so_far;
  const double margin = in_.settings.defects.outside_margin_mm + 2.0;
  inspect::GridLattice lattice{in_.settings.cell_mm};
  return lattice.grid_for({box.min_x - margin, box.min_y - margin}, {box.max_x + margin, box.max_y + margin}, rows,
                          columns);
}

inspect::LayerInspectorOptions InspectionWorker::inspector_options() const {
  const PrintJobSettings& settings = in_.settings;
  inspect::LayerInspectorOptions options;
  const gcode::ScanPlanOptions& plan = settings.injection.plan;
  options.expected.scan_axis = plan.scan_axis;
  // A sample within this of a step in the model cannot say which side it belongs to: a stepped scan places its
  // profiles to within a fraction of the step; a sweep's may also stray with its pass's timing, as far as the
  // timing check lets it (speed x delay_tolerance_s; the speed is the fastest the plan may choose).
  const double sweep_placement_mm =
      plan.method == gcode::ScanMethod::kSweep
          ? gcode::choose_sweep_speed(plan.sweep, plan.step_mm, std::numeric_limits<double>::infinity()).speed_mm_s *
                plan.sweep.delay_tolerance_s
          : 0.0;
  options.expected.edge_tolerance_mm = std::max(0.4, plan.step_mm * 0.4) + sweep_placement_mm;
  options.defects = settings.defects;
  // Likewise the ledge a shift along the scan axis leaves off the walls: samples just beyond a wall that a sweep
  // placed that far off read the part's height too.
  options.defects.min_ledge_mm += sweep_placement_mm;
  options.defects.scan_step_mm = plan.step_mm;
  options.defects.scan_axis = options.expected.scan_axis;
  // The part's solid surface against the model on the first layer that had one and no defect, its bottom layers
  // as a rule: a whole top that reads lower than that is under-extruded. Kept, not followed: an under-extrusion
  // grows a few hundredths of a mm a layer (DefectOptions::surface_baseline_mm).
  options.defects.surface_baseline_mm = std::numeric_limits<double>::quiet_NaN();
  options.bed_drift_limit_mm = settings.reference_drift_limit_mm;
  return options;
}

void InspectionWorker::process(FrameItem& item) {
  if (item.layer != sampler_layer_) {
    sampler_layer_ = item.layer;
    frames_processed_in_layer_ = frames_unreadable_in_layer_ = 0;
    int rows = 0, columns = 0;
    const inspect::GridGeometry grid = grid_for_layer(item.layer, rows, columns);
    const gcode::ScanPlanOptions& plan = in_.settings.injection.plan;
    sampler_.emplace(grid, rows, columns, item.spacing_mm > 0 ? item.spacing_mm : plan.step_mm, plan.scan_axis);
  }
  inspect::FramePoints points;
  try {
    points = inspect::frame_points(item.image, item.pose, in_.scanner);
  } catch (const DataError& error) {
    ++frames_unreadable_in_layer_;
    spdlog::warn("{} step {}: {}", item.layer.label(), item.step, error.what());
    return;
  }
  ++frames_processed_in_layer_;
  if (item.layer.is_reference()) {
    reference_points_.insert(reference_points_.end(), points.points_mm.begin(), points.points_mm.end());
  }
  sampler_->add(points.points_mm);
}

void InspectionWorker::finish_reference(const ScanEndItem& item, bool have_frames) {
  if (!have_frames)
    throw DataError("reference scan: no frame could be processed" +
                    (item.failure.empty() ? std::string() : " (" + item.failure + ")"));
  bed_ = inspect::BedReference::fit(reference_points_);
  recorder_.record_reference(*bed_);
  spdlog::info("reference bed scan: {}", bed_->brief());
  reference_points_.clear();
  reference_points_.shrink_to_fit();
  sampler_.reset();
}

// What the G-code laid, up to `layer`, in the raster the expected surface is read from.
void InspectionWorker::rasterize_up_to(int layer) {
  const gcode::PrintAnalysis& analysis = in_.analysis;
  if (!raster_) {
    int rows = 0, columns = 0;
    inspect::GridLattice fine{std::min(0.1, in_.settings.cell_mm / 2.0)};
    const inspect::GridGeometry grid = grid_for_layer(ScanLayer::reference(), rows, columns);
    const Eigen::Vector2d high = grid.centre_of(rows - 1, columns - 1);
    const inspect::GridGeometry raster_grid = fine.grid_for(grid.origin_mm, high, rows, columns);
    raster_.emplace(raster_grid, rows, columns);
  }
  for (; raster_layers_ <= layer; ++raster_layers_) {
    const gcode::Layer& added = analysis.layers[static_cast<std::size_t>(raster_layers_)];
    for (std::size_t i = added.segment_begin; i < added.segment_end && i < analysis.segments.size(); ++i) {
      const gcode::Segment& segment = analysis.segments[i];
      // The bead's flat top only: its rounded flanks are where the sheet reads a lower height.
      const double width = segment.width_mm > 0 ? segment.width_mm : 0.45;
      raster_->add_segment({segment.from[0], segment.from[1]}, {segment.to[0], segment.to[1]}, segment.to[2],
                           std::max(0.1, width - 2.0 * in_.settings.bead_flank_mm));
    }
  }
}

void InspectionWorker::finish_scan(const ScanEndItem& item) {
  scan_seconds_total_ += item.scan_seconds;
  const bool have_frames = sampler_ && sampler_layer_ == item.layer && frames_processed_in_layer_ > 0;
  if (item.layer.is_reference()) {
    finish_reference(item, have_frames);
    return;
  }
  inspect::LayerResult result;
  result.id = item.layer;
  const gcode::Layer& layer = in_.analysis.layers[static_cast<std::size_t>(item.layer.index())];
  result.z_mm = layer.top_z_so_far_mm;
  result.frames = item.frames;
  result.frames_failed = item.frames_failed + (have_frames ? frames_unreadable_in_layer_ : 0);
  result.scan_seconds = item.scan_seconds;
  result.estimated_scan_seconds = item.estimated_s;
  result.notes.insert(result.notes.end(), item.notes.begin(), item.notes.end());
  if (!item.failure.empty()) result.notes.push_back(item.failure);
  if (!have_frames) {
    result.scanned = false;
    result.unscanned_reason = item.failure.empty() ? "no frame could be processed" : item.failure;
    recorder_.record_layer(result);
    if (in_.layer_done) in_.layer_done(result);
    return;
  }
  result.scanned = true;
  const inspect::MeasuredSurface measured{sampler_->grid(), sampler_->heights(bed_ ? &*bed_ : nullptr),
                                          sampler_->sample_positions()};
  if (!bed_) result.notes.push_back("no bed reference: heights are relative to the nominal bed plane");

  // What should be there: the model up to this layer, and where the G-code laid material.
  rasterize_up_to(item.layer.index());
  if (!inspector_) inspector_.emplace(inspector_options());
  const inspect::ExpectedLayer expected =
      inspector_->expected_surface(in_.model, *raster_, measured, result.z_mm, std::max(layer.height_mm, 0.05));
  const std::vector<bool> fresh = inspector_->inspect(measured, expected, result);
  if (!result.setup_error.empty() && setup_error_.empty()) {
    setup_error_ = result.setup_error;
    spdlog::error("{}: {}; its layers are not judged", item.layer.label(), setup_error_);
  }
  recorder_.record_defects(result, fresh);
  if (!result.comparison.defects.empty()) defect_found_ = true;
  recorder_.record_layer(result);
  if (in_.layer_done) in_.layer_done(result);
  sampler_.reset();
  sampler_layer_.reset();
}

}  // namespace layerscan::daemon
