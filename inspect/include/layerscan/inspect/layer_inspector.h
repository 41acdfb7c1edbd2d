// The per-layer pipeline of an inspection job, one for every caller (a monitored print, the host bridge, a replay
// checked against its model, the defect benchmark through the print job):
//
//   LayerInspector inspector(options);
//   MeasuredSurface measured{sampler.grid(), sampler.heights(&bed), sampler.sample_positions()};
//   ExpectedLayer expected = inspector.expected_surface(model, toolpaths, measured, z_mm, layer_height_mm);
//   LayerResult layer;                                  // index, z, frames, notes: what the caller knows
//   std::vector<bool> fresh = inspector.inspect(measured, expected, layer);   // comparison, notes, tracks
//   if (!layer.setup_error.empty()) stop_or_warn(layer.setup_error);          // e.g. a flipped camera image
//
// Across layers the inspector keeps the solid surface's baseline (DefectOptions::surface_baseline_mm) and a
// DefectTracker that joins the same defect seen on consecutive scans into one track.
#pragma once

#include <Eigen/Core>
#include <limits>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "layerscan/common/bed_axis.h"
#include "layerscan/common/scan_layer.h"
#include "layerscan/inspect/deviation.h"
#include "layerscan/inspect/grid.h"
#include "layerscan/inspect/in_situ.h"

namespace layerscan::inspect {

class Model;

// One inspected (or skipped) layer: the record the job report writes (job_report.h).
struct LayerResult {
  ScanLayer id = ScanLayer::layer(0);  // the print's layer, or the reference bed scan
  double z_mm = 0.0;                   // the layer's Z (top of the material printed so far)
  bool scanned = false;
  std::string unscanned_reason;  // why not, when !scanned (camera failed, not scheduled, ...)
  int frames = 0;                // snapshots taken
  int frames_failed = 0;         // snapshots that could not be taken or read
  double scan_seconds = 0.0;     // wall time the scan added to the print
  // What the scan block costs a real machine by the kinematic estimate (0: not known): beside scan_seconds, what
  // the plan promised and what the scan took (at a virtual printer's speed-up, the wall time is compressed).
  double estimated_scan_seconds = 0.0;
  GridGeometry grid;
  cv::Mat1f measured_mm;  // NaN where unmeasured
  cv::Mat1f expected_mm;  // NaN where no material expected
  cv::Mat1b not_judged;   // optional: 255 where the cell is not judged (sparse infill gaps)
  LayerComparison comparison;
  std::vector<std::string> notes;  // what the user should know about this layer
  // A setup problem that makes the comparison meaningless, naming the profile field to fix (LayerInspector's image
  // flip check); empty: none. While it is set the layer reports no defects.
  std::string setup_error;
  // Rows x columns of the maps; filled in by the writer when it releases the maps (0 x 0: the layer had none).
  cv::Size grid_size;

  // The maps' size: of measured_mm while it is held, else grid_size.
  cv::Size map_size() const { return measured_mm.empty() ? grid_size : measured_mm.size(); }
};

// What the scan of a layer measured, on its grid.
struct MeasuredSurface {
  GridGeometry grid;
  cv::Mat1f height_mm;            // above the bed; NaN where unmeasured
  cv::Mat2f sample_positions_mm;  // bed (x, y) of each measured cell's sample, NaN unmeasured; empty: cell centres
};

// Cells whose 3 x 3 neighbourhood in the expected map (bed where there is no material) spans more than `step_mm`:
// a vertical wall runs through them, and a measured cell there mixes top and bed, so it cannot be judged.
cv::Mat1b wall_cells(const cv::Mat1f& expected_mm, double step_mm);

// A finished part's expected surface from the heights the model gives on the scan's grid (Model::expected_heights):
// the cells along its vertical walls (wall_cells at wall_step_mm) are not judged; the footprint is where it is above
// the bed. Along the scan axis (grid columns for X, rows for Y) a wall is placed only to within a scan step (the
// sheet climbs a wall face over the steps that straddle it, and a printed edge is rounded): `scan_band_cells` more
// cells on each side of a wall are left out along that axis (the real staircase's step edges read between the
// levels up to 0.9 mm past the model's wall on 1 mm cells).
ExpectedLayer expected_from_heights(const cv::Mat1f& expected_mm, double wall_step_mm, int scan_band_cells = 0,
                                    BedAxis scan_axis = BedAxis::kX);

// The same defect seen on consecutive scans (same type, centroid within DefectTracker's radius) as one entry.
struct DefectTrack {
  int id = 0;  // 1, 2, ... in the order found
  std::string type;
  int first_layer = 0;
  int last_layer = 0;
  int layers = 0;            // scanned layers it was seen on
  std::vector<int> seen_on;  // those layers, in order
  double first_z_mm = 0.0;
  Eigen::Vector2d centroid_mm{0, 0};  // where it was last seen
  double max_area_mm2 = 0.0;
  int largest_on = 0;                              // the layer where its area was largest (its picture)
  std::array<double, 4> extent_mm{0, 0, 0, 0};     // the union of its boxes: xmin, ymin, xmax, ymax
  double worst_deviation_mm = 0.0;                 // signed, largest magnitude
  std::array<double, 4> last_bbox_mm{0, 0, 0, 0};  // the box where it was last seen
};

class DefectTracker {
 public:
  explicit DefectTracker(double radius_mm = 3.0) : radius_mm_(radius_mm) {}
  // Joins the defects of `layer` to the tracks they continue (same type, last seen within the radius or
  // overlapping the box where it was last seen: a clog's low patch wanders over the layers as material is laid
  // around it), or starts new ones; per defect of the layer, whether it started a track. last_ids(): per defect
  // of that layer, the id of its track.
  std::vector<bool> add(const LayerResult& layer);
  const std::vector<int>& last_ids() const { return last_ids_; }
  const std::vector<DefectTrack>& tracks() const { return tracks_; }

 private:
  double radius_mm_;
  std::vector<DefectTrack> tracks_;
  std::vector<int> last_ids_;
};

struct LayerInspectorOptions {
  // Thresholds; scan_step_mm and scan_axis say how the layer was scanned. surface_baseline_mm is where the baseline
  // starts (NaN: taken from the first layer that gives one, surface_baseline_of).
  DefectOptions defects;
  ExpectedLayerOptions expected;  // for expected_surface
  // The bare bed around the part should read 0: when its median (over more than 50 cells) is further off than
  // this, the layer gets a note that the bed reference may have drifted. Infinite: not checked.
  double bed_drift_limit_mm = std::numeric_limits<double>::infinity();
  double track_radius_mm = 3.0;  // DefectTracker
  // Check once per job, at the first layer that can tell (check_image_flip), that the camera image is not flipped
  // left to right against what the profile's camera.mount.mirrored says.
  bool detect_image_flip = true;

  std::string check() const;  // "" or the problem
};

// Whether a layer reads as a camera image flipped left to right would make it read. The laser line runs along the
// image rows and its column gives the height (camera_frame.h, triangulation.h): a flipped image, or a `mirrored`
// set for a camera that does not flip, moves the line the wrong way as the surface rises, and the part reads as a
// pit about as deep as it is high (the bed, scanned with the same camera, still reads 0). So the measured heights
// of the cells where material is expected, taken from the bare bed's median, are compared with the expected heights
// as they are (direct) and sign-reversed (flipped). Missing material reads as the bed, as far from either.
struct ImageFlipCheck {
  int cells = 0;                     // compared: material expected, measured, judged
  double expected_mm = 0.0;          // median expected height over them
  double measured_mm = 0.0;          // median measured height over them, from the bed's median
  double bed_mm = 0.0;               // the bare bed's median they are taken from (0 with 50 or fewer bed cells)
  double direct_residual_mm = 0.0;   // median |measured - expected|
  double flipped_residual_mm = 0.0;  // median |-measured - expected|
  bool conclusive = false;           // at least 100 cells and a median expected height of at least 0.15 mm
  bool flipped = false;              // conclusive, and flipped below half of direct by half the expected height
};
ImageFlipCheck check_image_flip(const cv::Mat1f& measured_mm, const ExpectedLayer& expected);

class LayerInspector {
 public:
  // Throws DataError when options.check() fails (as compare_layer does).
  explicit LayerInspector(LayerInspectorOptions options);

  // The expected surface of an in-situ layer at the positions the scan sampled: the model up to z_printed_mm where
  // there is one (expected_for_layer), else the toolpaths' own surface (expected_from_toolpaths).
  ExpectedLayer expected_surface(const Model* model, const ToolpathRaster& toolpaths, const MeasuredSurface& measured,
                                 double z_printed_mm, double layer_height_mm) const;

  // The layer's record: `layer` (index, z, frames, notes as the caller knows them) receives the grid, the measured
  // and expected maps, what is not judged, the comparison and its notes (the bed's drift); the baseline and the
  // tracks follow it. Returns, per defect of the layer, whether it started a new track. Throws DataError on maps
  // that do not fit.
  std::vector<bool> inspect(const MeasuredSurface& measured, const ExpectedLayer& expected, LayerResult& layer);

  // The setup error the image flip check found (empty: none, or not conclusive yet); every layer from the one it was
  // found on carries it (LayerResult::setup_error) and reports no defects.
  const std::string& setup_error() const { return setup_error_; }
  // The solid surface's baseline the next layer is judged by (NaN: none yet).
  double surface_baseline_mm() const { return surface_baseline_mm_; }
  const DefectTracker& tracker() const { return tracker_; }
  const LayerInspectorOptions& options() const { return options_; }

 private:
  LayerInspectorOptions options_;
  double surface_baseline_mm_;
  DefectTracker tracker_;
  void check_image_flip_once(const MeasuredSurface& measured, const ExpectedLayer& expected);

  bool image_flip_checked_ = false;  // a conclusive layer was checked (once per job)
  std::string setup_error_;
};

}  // namespace layerscan::inspect
