// The part's model: an STL file (binary or ASCII), checked and repaired with CGAL, placed on the bed, and asked
// what the print should look like up to a given height.
//
//   Model model = Model::load_stl("part.stl");           // throws FileError naming the file (and line)
//   model.place(Eigen::Vector3d{110, 110, 0}, 0.0);      // where the G-code prints it
//   auto top = model.top_at(x, y, z_printed);            // expected surface height of the truncated model
//
// CGAL stays inside model.cc: including this header costs no CGAL compile time.
#pragma once

#include <Eigen/Core>
#include <filesystem>
#include <memory>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

namespace layerscan::inspect {

struct ModelReport {
  std::string file;
  bool binary = false;
  std::size_t triangles_read = 0;
  std::size_t triangles_kept = 0;       // after removing degenerate and duplicate triangles
  std::size_t points_merged = 0;        // duplicate vertices welded
  std::size_t non_manifold_points = 0;  // vertices duplicated to make the surface manifold
  bool closed = false;                  // watertight: needed for inside/outside questions
  bool self_intersecting = false;
  bool orientation_fixed = false;   // the faces were re-oriented so normals point outwards
  Eigen::Vector3d min_mm{0, 0, 0};  // bounding box in model coordinates (before placement)
  Eigen::Vector3d max_mm{0, 0, 0};
  double volume_mm3 = 0.0;            // of the closed surface
  std::vector<std::string> warnings;  // what a user should know (non-manifold, open, self-intersecting)

  std::string brief() const;
};

struct ModelLoadOptions {
  bool check_self_intersections = true;
  bool require_closed = true;  // an open surface has no inside: refuse it
  // A model larger than this along any axis is refused: no printer is, and a model in micrometres (x1000) or
  // scaled by mistake would ask for grids of petabytes.
  double max_extent_mm = 2000.0;
  // More triangles are refused before the CGAL work (5 million took minutes and 3 GB): a print's STL rarely has a
  // million. The profile's inspection.max_model_triangles, or replay --max-triangles, changes it.
  std::size_t max_triangles = 2000000;
  // From this many triangles on, each loading stage is logged (spdlog info), as it takes seconds.
  std::size_t progress_triangles = 200000;

  std::string check() const;
};

class Model {
 public:
  // Reads and checks an STL. Throws FileError naming the file for unreadable, empty, malformed (with the line for
  // ASCII) or truncated files (binary: 84 + 50 bytes per triangle), for more than max_triangles or a size beyond
  // max_extent_mm, and for open surfaces when require_closed.
  static Model load_stl(const std::filesystem::path& path, const ModelLoadOptions& options = {});
  // The same from bytes in memory; `origin` names them in messages.
  static Model parse_stl(const std::string& bytes, const std::string& origin, const ModelLoadOptions& options = {});

  Model(Model&&) noexcept;
  Model& operator=(Model&&) noexcept;
  ~Model();

  const ModelReport& report() const;

  // Placement on the bed: rotate about the model's own Z axis through the centre of its bounding box, then put
  // that centre at (centre_mm.x, centre_mm.y) and the model's bottom at centre_mm.z.
  void place(const Eigen::Vector3d& centre_mm, double rotation_deg);
  // Bounding box after placement.
  Eigen::Vector3d placed_min_mm() const;
  Eigen::Vector3d placed_max_mm() const;

  // Expected surface height at bed point (x, y) of the model printed up to `z_printed_mm`: the top of the
  // material below that height on the vertical line through the point; nullopt where there is no material.
  std::optional<double> top_at(double x_mm, double y_mm, double z_printed_mm) const;

  // top_at over a grid: cell (row, column) centre at origin + (column, row) * cell_mm; NaN where no material.
  // Throws DataError for a grid beyond kMaxGridCells (height_map.h) or of negative size.
  cv::Mat1f expected_heights(const Eigen::Vector2d& origin_mm, double cell_mm, int columns, int rows,
                             double z_printed_mm) const;

  // The cross-section at height z (closed polylines in bed XY mm), e.g. a layer's footprint at mid-layer.
  std::vector<std::vector<Eigen::Vector2d>> slice(double z_mm) const;

 private:
  struct Impl;
  explicit Model(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace layerscan::inspect
