// The job's image-processing thread. The job thread hands it each frame as it is taken and the end of each scan
// block; the worker turns frames into a layer height map and, at a block's end, compares the layer with what
// should be there (model and toolpaths), finds defects and records the layer (JobRecorder). The print never
// waits for it.
#pragma once

#include <atomic>
#include <condition_variable>
#include <deque>
#include <functional>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <variant>
#include <vector>

#include "job_recorder.h"
#include "layerscan/gcode/toolpath.h"
#include "layerscan/inspect/in_situ.h"
#include "layerscan/inspect/layer_inspector.h"
#include "layerscan/inspect/model.h"

namespace layerscan::daemon {

struct PrintJobSettings;

// One frame of a scan block, at the camera's pose when it was taken.
struct FrameItem {
  ScanLayer layer = ScanLayer::reference();
  int step = 0;
  cv::Mat image;
  inspect::ScanPose pose;
  double spacing_mm = 0.0;  // between the block's profiles along the scan axis; 0: the plan's step_mm
};
// The end of a scan block, with what the job thread saw of it.
struct ScanEndItem {
  ScanLayer layer = ScanLayer::reference();
  double scan_seconds = 0.0;
  double estimated_s = 0.0;  // the block's kinematic estimate (LayerResult::estimated_scan_seconds)
  int frames = 0;
  int frames_failed = 0;
  std::string failure;             // the first camera or position problem of the block
  std::vector<std::string> notes;  // how it was scanned (a sweep's spacing, blur and timing; a stepped re-run)
};

class InspectionWorker {
 public:
  // What the worker reads (all must outlive it).
  struct Inputs {
    const PrintJobSettings& settings;
    const gcode::PrintAnalysis& analysis;  // of the original file, with its extrusion segments
    const inspect::Model* model;           // nullptr: layers are judged against the toolpaths
    const inspect::InSituScanner& scanner;
    std::function<void(const inspect::LayerResult&)> layer_done;  // called on the worker thread
  };
  // Starts the thread. `bed`: a stored bed reference (else the reference scan's, once it is done).
  InspectionWorker(Inputs inputs, JobRecorder& recorder, std::optional<inspect::BedReference> bed);
  ~InspectionWorker();  // finish()
  InspectionWorker(const InspectionWorker&) = delete;
  InspectionWorker& operator=(const InspectionWorker&) = delete;

  void push(FrameItem frame) { push_item(std::move(frame)); }
  void push(ScanEndItem end) { push_item(std::move(end)); }
  // Processes what is queued, then ends the thread (idempotent). The accessors below are meant for after it.
  void finish();

  // A layer showed a defect since the last take (any thread).
  bool take_defect_found() { return defect_found_.exchange(false); }
  bool defect_found() const { return defect_found_; }
  double scan_seconds() const { return scan_seconds_total_; }
  const std::string& failure() const { return failure_; }  // the first inspection error ("" none)
  // A setup problem the layers showed (a flipped camera image: LayerResult::setup_error), "" none. Read after
  // finish().
  const std::string& setup_error() const { return setup_error_; }
  const inspect::LayerInspector* inspector() const { return inspector_ ? &*inspector_ : nullptr; }

 private:
  using WorkItem = std::variant<FrameItem, ScanEndItem>;
  void push_item(WorkItem item);
  void work();
  void process(FrameItem& item);
  void finish_scan(const ScanEndItem& item);
  void finish_reference(const ScanEndItem& item, bool have_frames);
  void rasterize_up_to(int layer);
  inspect::GridGeometry grid_for_layer(const ScanLayer& layer, int& rows, int& columns) const;
  inspect::LayerInspectorOptions inspector_options() const;

  Inputs in_;
  JobRecorder& recorder_;

  std::mutex mutex_;  // the queue
  std::condition_variable ready_;
  std::deque<WorkItem> queue_;
  bool no_more_work_ = false;

  // Only the worker thread touches these while it runs.
  std::optional<inspect::BedReference> bed_;
  std::vector<Eigen::Vector3d> reference_points_;
  std::optional<inspect::SurfaceSampler> sampler_;
  std::optional<ScanLayer> sampler_layer_;  // the layer the sampler holds
  int frames_processed_in_layer_ = 0;
  int frames_unreadable_in_layer_ = 0;
  std::optional<inspect::ToolpathRaster> raster_;
  int raster_layers_ = 0;  // layers 0..raster_layers_-1 are in the raster
  // The layer pipeline, made on the first scanned layer; it keeps the part's solid-surface baseline and the defect
  // tracks across layers.
  std::optional<inspect::LayerInspector> inspector_;
  std::atomic<bool> defect_found_{false};
  double scan_seconds_total_ = 0.0;
  std::string failure_;
  std::string setup_error_;

  std::thread thread_;  // last: started once everything above is ready
};

}  // namespace layerscan::daemon
