// In-situ inspection: the snapshots of a scan taken during the print, with the camera's real pose for each,
// become a bed-coordinate height map of what is printed, which is compared with what should be there.
//
//   InSituScanner scanner = InSituScanner::from_profile(profile);
//   SurfaceSampler sampler(lattice.grid_for(region), step_mm, scan_axis);
//   for (frame, pose) : sampler.add(frame_points(frame, pose, scanner).points_mm);
//   BedReference bed = BedReference::fit(reference_points);       // the bare bed, scanned before layer 0
//   cv::Mat1f measured = sampler.heights(bed);                     // height above the bed, NaN unmeasured
//   ExpectedLayer expected = expected_for_layer(model, toolpaths, sampler, z_printed, layer_height);
//
// Frames: camera_frame.h defines them (bed X, Y, Z up; the camera looking straight down, at rotation 0 its
// columns along +X and its rows along -Y). The laser sheet is a plane fixed in the camera frame, so triangulation
// is valid at any camera height: the camera rides with the head.
//
// Sampling: a snapshot gives one profile across the scan axis; profiles are `step_mm` apart along it. A grid
// cell takes the profile sample nearest to it along the scan axis (within half a step) and the mean of that
// profile's samples across it: the measurement is never interpolated between profiles. The expected surface is
// evaluated at the very position that was sampled, so measured and expected see the same point.
#pragma once

#include <Eigen/Core>
#include <functional>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/common/bed_axis.h"
#include "layerscan/inspect/calibration_file.h"
#include "layerscan/inspect/camera_frame.h"
#include "layerscan/inspect/deviation.h"
#include "layerscan/inspect/laser_line.h"
#include "layerscan/inspect/scanner_profile.h"
#include "layerscan/inspect/triangulation.h"

namespace layerscan::inspect {

class Model;

struct InSituScanner {
  LaserTriangulator triangulator;  // camera intrinsics + laser plane in the camera frame
  CameraMount mount;               // how the camera sits over the bed (bed_from_camera)
  LineExtractionOptions extraction;
  int median_rows = 9;          // median of the line position over this many rows (odd; 1 = off)
  double min_height_mm = -5.0;  // points outside [min, max] above the bed are implausible and dropped
  double max_height_mm = 300.0;

  std::string check() const;
  // The study's geometry as a camera + plane (the sheet meets the bed on the optical axis at distance D).
  static InSituScanner from_profile(const ScannerProfile& profile);
  // The camera and the laser sheet a calibration determined (calibration_file.h) replace the profile's; sections
  // the calibration does not have leave the scanner as it was.
  void apply(const Calibration& calibration);
};

struct ScanPose {
  double camera_x_mm = 0.0;  // optical axis on the bed
  double camera_y_mm = 0.0;
  double camera_height_mm = 80.0;  // above the bed

  Eigen::Vector3d camera_in_bed_mm() const { return {camera_x_mm, camera_y_mm, camera_height_mm}; }
};

struct FramePoints {
  std::vector<Eigen::Vector3d> points_mm;  // bed coordinates
  int rows = 0;                            // image rows
  int rows_with_line = 0;                  // rows where the laser line was found
  int rows_rejected = 0;                   // found but implausible (behind the camera, outside the height range)
};

// Line extraction + triangulation of one snapshot. Throws DataError for an empty or wrongly sized frame.
FramePoints frame_points(const cv::Mat& frame, const ScanPose& pose, const InSituScanner& scanner);
// The laser line of each row where it was found, as (column, row) with the column un-mirrored (CameraMount).
// Throws DataError for an empty frame or one of another size than the scanner's camera.
std::vector<Eigen::Vector2d> line_pixels(const cv::Mat& frame, const InSituScanner& scanner);

// A lattice of cells shared by every layer of a job (cell centres at multiples of cell_mm), so maps of
// different layers and the reference line up cell for cell.
struct GridLattice {
  double cell_mm = 0.2;
  // The grid covering [min, max] (bed mm), aligned to the lattice; `rows`/`columns` receive its size.
  GridGeometry grid_for(const Eigen::Vector2d& min_mm, const Eigen::Vector2d& max_mm, int& rows, int& columns) const;
};

// The bare bed as the reference scan measured it: a robust plane plus a coarse map of what the plane misses.
// Heights of later scans are taken relative to it, which also cancels a constant error in the camera height.
class BedReference {
 public:
  BedReference() = default;
  // Fits the points of the reference scan (bed mm). Throws DataError when there are too few (< 100) or they
  // are not a plane (robust spread > 1 mm).
  static BedReference fit(const std::vector<Eigen::Vector3d>& points_mm, double map_cell_mm = 2.0);
  static BedReference from_json(const nlohmann::json& json, const std::string& origin);  // DataError naming origin
  nlohmann::json to_json() const;

  bool valid() const { return valid_; }
  double height_at(double x_mm, double y_mm) const;  // plane + local correction
  double spread_mm() const { return spread_mm_; }    // robust spread of the bed about the fit
  double tilt_mm_per_100mm() const;                  // slope magnitude of the plane
  std::size_t point_count() const { return point_count_; }
  std::string brief() const;

 private:
  bool valid_ = false;
  Eigen::Vector3d plane_{0, 0, 0};  // z = a + b x + c y
  double spread_mm_ = 0.0;
  std::size_t point_count_ = 0;
  Eigen::Vector2d map_origin_mm_{0, 0};
  double map_cell_mm_ = 2.0;
  cv::Mat1f correction_mm_;  // median residual per coarse cell, NaN where the reference saw nothing
};

// Collects the profiles of one scan onto a grid (see "Sampling" above). A cell between two profiles whose
// heights differ by more than `edge_mm` lies on an edge the sampling cannot place (somewhere between them), and a
// profile group that itself spans more than `edge_mm` in height is a vertical wall seen side-on: such cells stay
// unmeasured rather than taking a height that belongs to neither side.
class SurfaceSampler {
 public:
  SurfaceSampler(const GridGeometry& grid, int rows, int columns, double step_mm, BedAxis scan_axis,
                 double edge_mm = 1.0);
  void add(const std::vector<Eigen::Vector3d>& points_mm);

  const GridGeometry& grid() const { return grid_; }
  int rows() const { return rows_; }
  int columns() const { return columns_; }
  // Height above the bed (reference subtracted when given, else Z as triangulated); NaN where unmeasured.
  cv::Mat1f heights(const BedReference* bed = nullptr) const;
  // Bed position of each measured cell's sample (x, y); NaN where unmeasured.
  cv::Mat2f sample_positions() const;
  std::size_t point_count() const { return point_count_; }
  std::size_t edge_cells() const;  // cells left unmeasured because they lie on an edge or a wall

 private:
  struct Sample {
    float along_mm, x_mm, y_mm, z_mm;
  };
  struct Group {  // the samples of one profile in one line of cells across the scan
    double along_mm = 0, x_mm = 0, y_mm = 0, z_mm = 0, min_z_mm = 0, max_z_mm = 0;
  };
  void resolve() const;

  GridGeometry grid_;
  int rows_ = 0;
  int columns_ = 0;
  double step_mm_ = 1.0;
  BedAxis scan_axis_ = BedAxis::kX;
  double edge_mm_ = 1.0;
  std::size_t point_count_ = 0;
  std::vector<std::vector<Sample>> lines_;  // per cell index across the scan axis
  // Resolved lazily: z, x, y of the chosen group per cell (NaN unmeasured) and the edge count.
  mutable bool resolved_ = false;
  mutable cv::Mat1f z_mm_, x_mm_, y_mm_;
  mutable std::size_t edge_cells_ = 0;
};

// What the G-code laid so far: per cell of a fine lattice, the top of the highest bead that covers it.
class ToolpathRaster {
 public:
  ToolpathRaster(const GridGeometry& grid, int rows, int columns);
  // A bead from a to b (bed mm) whose top is at top_z_mm, width_mm wide (a capsule).
  void add_segment(const Eigen::Vector2d& a_mm, const Eigen::Vector2d& b_mm, double top_z_mm, double width_mm);
  // NaN where nothing was laid.
  double top_at(double x_mm, double y_mm) const;
  const GridGeometry& grid() const { return grid_; }

 private:
  GridGeometry grid_;
  cv::Mat1f top_mm_;
};

struct ExpectedLayer {
  cv::Mat1f expected_mm;  // NaN: no material expected (bare bed around the part)
  cv::Mat1b footprint;    // 255: the model's part at this height
  cv::Mat1b not_judged;   // 255: not judged at all (samples the scan cannot place: on outlines)
  cv::Mat1b excess_only;  // 255: checked for excess only (sparse infill and its gaps)
  // Measured cells whose sample lies off the model but within ExpectedLayerOptions::beyond_wall_mm of a wall facing
  // the scan axis: the sample's signed distance from that wall along the axis (> 0: on the wall's + side). NaN
  // elsewhere. Material there is what a layer shift along the scan axis leaves (compare_layer).
  cv::Mat1f beyond_wall_mm;
  // The same across the scan axis: off a wall facing the other axis, the distance along that one. Registration
  // finds most shifts across the scan axis; on a small part the ledge is all it leaves to see.
  cv::Mat1f beyond_wall_across_mm;
  // Measured cells whose sample lies on the model: the slope of its surface along the scan axis there (mm of height
  // per mm along), NaN where the model ends within 0.1 mm either side. On slopes a shift s along the axis reads
  // as a deviation of -slope * s (compare_layer).
  cv::Mat1f model_slope;
  int model_cells = 0;
  int toolpath_only_cells = 0;  // material the G-code laid outside the model (brim, skirt, supports)
  // Cells whose sample lies where the toolpaths laid the part's top at this layer, however thin: walls and
  // sparse-infill lines included, which the cell-by-cell judgement leaves out (too thin to judge, or on an edge).
  // compare_layer judges missing material there by depth against the highest reading nearby (ComparisonMaps).
  cv::Mat1b laid_top;
};

struct ExpectedLayerOptions {
  // A cell whose toolpaths end lower than the model's top by more than this is a gap the slicer left (sparse
  // infill): not judged. Taken as max(tolerance, 1.5 layer heights).
  double gap_tolerance_mm = 0.3;
  // Samples this close along the scan axis to a step of the model's surface (an outline, the edge of a lower
  // top) are not judged: the scan places them only to within about half a step there (across it, to within
  // a cell), and either side would be a false defect.
  double edge_tolerance_mm = 0.4;
  BedAxis scan_axis = BedAxis::kX;  // the head steps along it
  // A cell is judged only where the toolpaths lay the top as a surface at least this wide: solid layers and
  // bands of perimeters, not the lone lines of sparse infill.
  double solid_width_mm = 1.0;
  // How far off a wall beyond_wall_mm (along the scan axis) and beyond_wall_across_mm are looked for (0: not at all).
  double beyond_wall_mm = 3.0;
};

// Expected surface after printing up to `z_printed_mm`, at the positions the sampler measured (cell centres
// where a cell was not measured). The model gives outer walls and top surfaces; the toolpaths say where the
// slicer laid material inside (so infill gaps are not defects) and outside (brim, skirt).
ExpectedLayer expected_for_layer(const Model& model, const ToolpathRaster& toolpaths, const GridGeometry& grid,
                                 const cv::Mat2f& sample_positions, double z_printed_mm, double layer_height_mm,
                                 const ExpectedLayerOptions& options = {});

// Without a model: the surface the G-code's own toolpaths describe. Cells the toolpaths never covered inside
// the printed region (closed gaps of up to `gap_close_mm`) are checked for excess only; outside it the bare bed
// is expected. The options' edge and solid-width rules apply to the toolpaths' top as they do to the model's:
// near a step along the scan axis nothing is judged, and where the top is not laid wide (sparse infill) only
// excess is.
ExpectedLayer expected_from_toolpaths(const ToolpathRaster& toolpaths, const GridGeometry& grid,
                                      const cv::Mat2f& sample_positions, double layer_height_mm,
                                      const ExpectedLayerOptions& options = {}, double gap_close_mm = 3.0);

}  // namespace layerscan::inspect
