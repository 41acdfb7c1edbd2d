#include "layerscan/inspect/model.h"

#include <CGAL/AABB_face_graph_triangle_primitive.h>
#include <CGAL/AABB_traits.h>
#include <CGAL/AABB_tree.h>
#include <CGAL/Exact_predicates_inexact_constructions_kernel.h>
#include <CGAL/Polygon_mesh_processing/measure.h>
#include <CGAL/Polygon_mesh_processing/orient_polygon_soup.h>
#include <CGAL/Polygon_mesh_processing/orientation.h>
#include <CGAL/Polygon_mesh_processing/polygon_soup_to_polygon_mesh.h>
#include <CGAL/Polygon_mesh_processing/repair_polygon_soup.h>
#include <CGAL/Polygon_mesh_processing/self_intersections.h>
#include <CGAL/Polygon_mesh_slicer.h>
#include <CGAL/Surface_mesh.h>

#include <spdlog/spdlog.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstring>
#include <fstream>
#include <sstream>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/inspect/height_map.h"

namespace layerscan::inspect {

namespace {

using Kernel = CGAL::Exact_predicates_inexact_constructions_kernel;
using Point = Kernel::Point_3;
using Mesh = CGAL::Surface_mesh<Point>;
using Primitive = CGAL::AABB_face_graph_triangle_primitive<Mesh>;
using Tree = CGAL::AABB_tree<CGAL::AABB_traits<Kernel, Primitive>>;
namespace PMP = CGAL::Polygon_mesh_processing;

using Triangle = std::array<std::array<double, 3>, 3>;

// ---- STL reading (our own, for messages that name the file and line) ----

constexpr std::uint64_t kBinaryHeaderBytes = 84;
constexpr std::uint64_t kBinaryTriangleBytes = 50;

std::uint64_t binary_size(std::uint32_t count) { return kBinaryHeaderBytes + kBinaryTriangleBytes * count; }

// Printable ASCII and line breaks only, as an ASCII STL's start is (a binary one's triangle count rarely is).
bool looks_like_text(std::string_view bytes) {
  return std::all_of(bytes.begin(), bytes.end(), [](char c) {
    const auto byte = static_cast<unsigned char>(c);
    return (byte >= 0x20 && byte < 0x7F) || byte == '\t' || byte == '\r' || byte == '\n';
  });
}

// Binary when the size matches the header's count exactly; otherwise binary (and then truncated or padded) unless
// the start reads as the text of an ASCII STL. Files shorter than a binary header go to the ASCII reader.
bool looks_binary(const std::string& bytes, std::uint32_t& count) {
  if (bytes.size() < kBinaryHeaderBytes) return false;
  std::memcpy(&count, bytes.data() + 80, 4);
  if (bytes.size() == binary_size(count)) return true;
  const std::string_view start(bytes.data(), kBinaryHeaderBytes);
  return !looks_like_text(start);
}

FileError too_many_triangles(const std::string& origin, std::size_t count, std::size_t max_triangles) {
  return FileError(origin + ": " + std::to_string(count) + " triangles, more than the " +
                   std::to_string(max_triangles) + " allowed (raise the limit, or simplify the model)");
}

std::vector<Triangle> read_binary(const std::string& bytes, std::uint32_t count, const std::string& origin,
                                  std::size_t max_triangles) {
  // The header's count against the file size and the cap, before anything is reserved.
  if (bytes.size() != binary_size(count)) {
    const std::string expected = std::to_string(binary_size(count)) + " bytes for " + std::to_string(count) +
                                 " triangles, got " + std::to_string(bytes.size());
    if (bytes.size() < binary_size(count)) throw FileError(origin + ": truncated binary STL: expected " + expected);
    throw FileError(origin + ": binary STL longer than its header says (expected " + expected +
                    "): trailing data or a corrupt triangle count");
  }
  if (count > max_triangles) {
    throw too_many_triangles(origin, count, max_triangles);
  }
  std::vector<Triangle> triangles;
  triangles.reserve(count);
  for (std::uint32_t i = 0; i < count; ++i) {
    const char* record = bytes.data() + 84 + 50ull * i;
    Triangle triangle;
    for (int v = 0; v < 3; ++v) {
      for (int c = 0; c < 3; ++c) {
        float value;
        std::memcpy(&value, record + 12 + 12 * v + 4 * c, 4);
        if (!std::isfinite(value)) {
          throw FileError(origin + ": triangle " + std::to_string(i + 1) + " has a coordinate that is not a number");
        }
        triangle[static_cast<std::size_t>(v)][static_cast<std::size_t>(c)] = value;
      }
    }
    triangles.push_back(triangle);
  }
  return triangles;
}

std::vector<Triangle> read_ascii(const std::string& bytes, const std::string& origin, std::size_t max_triangles) {
  std::istringstream stream(bytes);
  std::string line;
  int line_number = 0;
  std::vector<Triangle> triangles;
  Triangle current{};
  int vertices = -1;  // -1: outside a facet
  bool saw_solid = false;
  const auto fail = [&](const std::string& problem) -> void {
    throw FileError(origin + ":" + std::to_string(line_number) + ": " + problem);
  };
  while (std::getline(stream, line)) {
    ++line_number;
    if (!line.empty() && line.back() == '\r') line.pop_back();  // CRLF files
    std::istringstream words(line);
    std::string keyword;
    if (!(words >> keyword)) continue;
    std::transform(keyword.begin(), keyword.end(), keyword.begin(), [](unsigned char c) { return std::tolower(c); });
    if (!saw_solid) {
      if (keyword != "solid") fail("not an STL file (neither binary STL nor ASCII starting with \"solid\")");
      saw_solid = true;
    } else if (keyword == "facet") {
      if (vertices != -1) fail("\"facet\" inside another facet");
      vertices = 0;
    } else if (keyword == "vertex") {
      if (vertices < 0) fail("\"vertex\" outside a facet");
      if (vertices >= 3) fail("a facet with more than three vertices");
      auto& vertex = current[static_cast<std::size_t>(vertices)];
      std::string x, y, z;
      if (!(words >> x >> y >> z)) fail("\"vertex\" needs three coordinates");
      const std::string* texts[3] = {&x, &y, &z};
      for (int c = 0; c < 3; ++c) {
        char* end = nullptr;
        const double value = std::strtod(texts[c]->c_str(), &end);
        if (end == texts[c]->c_str() || *end != '\0' || !std::isfinite(value)) {
          fail("\"" + *texts[c] + "\" is not a number");
        }
        vertex[static_cast<std::size_t>(c)] = value;
      }
      ++vertices;
    } else if (keyword == "endfacet") {
      if (vertices != 3)
        fail("a facet needs exactly three vertices, this one has " + std::to_string(std::max(vertices, 0)));
      if (triangles.size() == max_triangles) {
        fail("more than " + std::to_string(max_triangles) + " triangles (raise the limit, or simplify the model)");
      }
      triangles.push_back(current);
      vertices = -1;
    } else if (keyword == "endsolid") {
      if (vertices != -1) fail("\"endsolid\" inside a facet");
      return triangles;
    } else if (keyword != "outer" && keyword != "endloop" && keyword != "solid") {
      fail("unexpected \"" + keyword + "\"");
    }
  }
  if (vertices != -1) fail("the file ends inside a facet (truncated?)");
  if (!saw_solid) throw FileError(origin + ": empty file");
  return triangles;  // a missing endsolid is tolerated, as slicers do
}

// Logs each stage of loading a large model (CGAL's steps take seconds each at a million triangles).
class LoadProgress {
 public:
  LoadProgress(const std::string& origin, const ModelLoadOptions& options) : origin_(origin), options_(options) {}

  // Starts logging once the model is known to be large.
  void triangles(std::size_t count) {
    count_ = count;
    enabled_ = count >= options_.progress_triangles;
  }
  void stage(const char* what) const {
    if (enabled_) spdlog::info("{}: {} triangles: {} ({:.1f} s)", origin_, count_, what, seconds());
  }

 private:
  double seconds() const { return std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count(); }

  const std::string& origin_;
  const ModelLoadOptions& options_;
  std::chrono::steady_clock::time_point start_ = std::chrono::steady_clock::now();
  std::size_t count_ = 0;
  bool enabled_ = false;
};

}  // namespace

std::string ModelLoadOptions::check() const {
  if (!(max_extent_mm > 0)) return "model load options: max_extent_mm must be > 0";
  if (max_triangles < 1) return "model load options: max_triangles must be >= 1";
  return {};
}

std::string ModelReport::brief() const {
  std::ostringstream text;
  text.precision(4);
  text << file << ": " << (binary ? "binary" : "ASCII") << " STL, " << triangles_kept << " triangles";
  if (triangles_kept != triangles_read) text << " (" << triangles_read << " read)";
  text << ", " << (max_mm - min_mm).x() << " x " << (max_mm - min_mm).y() << " x " << (max_mm - min_mm).z() << " mm";
  if (closed) text << ", closed, " << volume_mm3 << " mm3";
  for (const auto& warning : warnings) text << "; " << warning;
  return text.str();
}

struct Model::Impl {
  ModelReport report;
  Mesh model_mesh;  // as read, in model coordinates
  Mesh mesh;        // placed on the bed
  std::unique_ptr<Tree> tree;

  void rebuild_tree() {
    tree = std::make_unique<Tree>(faces(mesh).first, faces(mesh).second, mesh);
    tree->accelerate_distance_queries();
  }
};

Model::Model(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
Model::Model(Model&&) noexcept = default;
Model& Model::operator=(Model&&) noexcept = default;
Model::~Model() = default;

Model Model::load_stl(const std::filesystem::path& path, const ModelLoadOptions& options) {
  // A binary STL over the triangle cap is refused from its header and size, before the file is read.
  std::error_code error;
  const std::uintmax_t size = std::filesystem::file_size(path, error);
  if (!error && size >= kBinaryHeaderBytes) {
    std::ifstream in(path, std::ios::binary);
    std::string header(kBinaryHeaderBytes, '\0');
    std::uint32_t count = 0;
    if (in.read(header.data(), static_cast<std::streamsize>(header.size()))) {
      std::memcpy(&count, header.data() + 80, 4);
      if (size == binary_size(count) && count > options.max_triangles) {
        throw too_many_triangles(path.string(), count, options.max_triangles);
      }
    }
  }
  return parse_stl(read_file(path), path.string(), options);
}

Model Model::parse_stl(const std::string& bytes, const std::string& origin, const ModelLoadOptions& options) {
  if (const std::string problem = options.check(); !problem.empty()) throw ConfigError(problem);
  auto impl = std::make_unique<Impl>();
  ModelReport& report = impl->report;
  report.file = origin;
  if (bytes.empty()) throw FileError(origin + ": empty file");

  std::uint32_t count = 0;
  std::vector<Triangle> triangles;
  LoadProgress progress(origin, options);
  report.binary = looks_binary(bytes, count);
  if (report.binary && bytes.size() == binary_size(count) && count <= options.max_triangles) {
    progress.triangles(count);
    progress.stage("reading");
  }
  triangles = report.binary ? read_binary(bytes, count, origin, options.max_triangles)
                            : read_ascii(bytes, origin, options.max_triangles);
  report.triangles_read = triangles.size();
  if (triangles.empty()) throw FileError(origin + ": the STL holds no triangles");
  progress.triangles(triangles.size());
  {
    // The extent before any CGAL work: a model no printer could hold is refused while it is cheap to.
    std::array<double, 3> low = triangles.front()[0];
    std::array<double, 3> high = low;
    for (const auto& triangle : triangles) {
      for (const auto& vertex : triangle) {
        for (std::size_t c = 0; c < 3; ++c) {
          low[c] = std::min(low[c], vertex[c]);
          high[c] = std::max(high[c], vertex[c]);
        }
      }
    }
    const double size[3] = {high[0] - low[0], high[1] - low[1], high[2] - low[2]};
    if (std::max({size[0], size[1], size[2]}) > options.max_extent_mm) {
      std::ostringstream message;
      message.precision(10);
      message << origin << ": the model is " << size[0] << " x " << size[1] << " x " << size[2]
              << " mm, larger than any printer (at most " << options.max_extent_mm
              << " mm along an axis): is it in micrometres, or scaled by mistake?";
      throw FileError(message.str());
    }
  }

  // Polygon soup -> repaired, oriented, manifold mesh.
  progress.stage("merging points, removing degenerate and duplicate triangles");
  std::vector<Point> points;
  std::vector<std::vector<std::size_t>> polygons;
  points.reserve(triangles.size() * 3);
  for (const auto& triangle : triangles) {
    std::vector<std::size_t> polygon;
    for (const auto& vertex : triangle) {
      polygon.push_back(points.size());
      points.emplace_back(vertex[0], vertex[1], vertex[2]);
    }
    polygons.push_back(std::move(polygon));
  }
  const std::size_t points_before = points.size();
  PMP::repair_polygon_soup(points, polygons);
  report.points_merged = points_before - points.size();
  report.triangles_kept = polygons.size();
  if (polygons.empty()) throw FileError(origin + ": every triangle is degenerate");
  progress.stage("orienting the faces");
  const std::size_t points_before_orient = points.size();
  const bool manifold = PMP::orient_polygon_soup(points, polygons);
  report.non_manifold_points = points.size() - points_before_orient;
  if (!manifold) {
    report.warnings.push_back("non-manifold: " + std::to_string(report.non_manifold_points) +
                              " vertices were duplicated to separate the surface sheets");
  }
  progress.stage("building the mesh");
  PMP::polygon_soup_to_polygon_mesh(points, polygons, impl->model_mesh);

  Mesh& mesh = impl->model_mesh;
  report.closed = CGAL::is_closed(mesh);
  if (!report.closed) {
    report.warnings.push_back("the surface is open (has holes): it has no inside");
    if (options.require_closed) {
      throw FileError(origin +
                      ": the model's surface is open (has holes); layerscan needs a closed solid to know "
                      "where material belongs. Repair it (e.g. in PrusaSlicer) and try again");
    }
  } else {
    if (!PMP::is_outward_oriented(mesh)) {
      PMP::reverse_face_orientations(mesh);
      report.orientation_fixed = true;
    }
    report.volume_mm3 = PMP::volume(mesh);
  }
  if (options.check_self_intersections) {
    progress.stage("checking for self-intersections");
    report.self_intersecting = PMP::does_self_intersect(mesh);
    if (report.self_intersecting) {
      report.warnings.push_back("the surface intersects itself: heights near the intersections may be wrong");
    }
  }
  const auto box = CGAL::Polygon_mesh_processing::bbox(mesh);
  report.min_mm = {box.xmin(), box.ymin(), box.zmin()};
  report.max_mm = {box.xmax(), box.ymax(), box.zmax()};
  impl->mesh = mesh;
  progress.stage("building the search tree");
  impl->rebuild_tree();
  progress.stage("loaded");
  return Model(std::move(impl));
}

const ModelReport& Model::report() const { return impl_->report; }

void Model::place(const Eigen::Vector3d& centre_mm, double rotation_deg) {
  const auto& report = impl_->report;
  const Eigen::Vector3d model_centre = 0.5 * (report.min_mm + report.max_mm);
  const double angle = rotation_deg * M_PI / 180.0;
  const double c = std::cos(angle);
  const double s = std::sin(angle);
  impl_->mesh = impl_->model_mesh;
  for (const auto vertex : impl_->mesh.vertices()) {
    const Point& p = impl_->mesh.point(vertex);
    const double x = p.x() - model_centre.x();
    const double y = p.y() - model_centre.y();
    impl_->mesh.point(vertex) =
        Point(centre_mm.x() + c * x - s * y, centre_mm.y() + s * x + c * y, p.z() - report.min_mm.z() + centre_mm.z());
  }
  impl_->rebuild_tree();
}

Eigen::Vector3d Model::placed_min_mm() const {
  const auto box = CGAL::Polygon_mesh_processing::bbox(impl_->mesh);
  return {box.xmin(), box.ymin(), box.zmin()};
}

Eigen::Vector3d Model::placed_max_mm() const {
  const auto box = CGAL::Polygon_mesh_processing::bbox(impl_->mesh);
  return {box.xmax(), box.ymax(), box.zmax()};
}

std::optional<double> Model::top_at(double x_mm, double y_mm, double z_printed_mm) const {
  const Mesh& mesh = impl_->mesh;
  const auto box = impl_->tree->bbox();
  if (x_mm < box.xmin() || x_mm > box.xmax() || y_mm < box.ymin() || y_mm > box.ymax()) return std::nullopt;
  // A vertical ray from below. Each crossing enters (face normal down) or leaves (normal up) the solid.
  const Kernel::Ray_3 ray(Point(x_mm, y_mm, box.zmin() - 1.0), Kernel::Vector_3(0, 0, 1));
  std::vector<Tree::Intersection_and_primitive_id<Kernel::Ray_3>::Type> hits;
  impl_->tree->all_intersections(ray, std::back_inserter(hits));
  std::vector<std::pair<double, int>> crossings;  // (z, +1 enter / -1 leave)
  for (const auto& hit : hits) {
    const Point* point = boost::get<Point>(&hit.first);
    if (point == nullptr) continue;  // the ray runs inside a vertical face: no crossing there
    const auto normal = PMP::compute_face_normal(hit.second, mesh);
    if (std::abs(normal.z()) < 1e-12) continue;
    crossings.emplace_back(point->z(), normal.z() < 0 ? +1 : -1);
  }
  std::sort(crossings.begin(), crossings.end());
  // A ray through a shared edge or vertex crosses several faces at one point: count that crossing once.
  crossings.erase(std::unique(crossings.begin(), crossings.end(),
                              [](const auto& a, const auto& b) {
                                return a.second == b.second && std::abs(a.first - b.first) < 1e-7;
                              }),
                  crossings.end());
  std::optional<double> top;
  int depth = 0;
  double entered_at = 0.0;
  for (const auto& [z, direction] : crossings) {
    if (direction > 0) {
      if (depth++ == 0) entered_at = z;
    } else if (depth > 0 && --depth == 0) {
      if (entered_at < z_printed_mm) top = std::max(top.value_or(-1e300), std::min(z, z_printed_mm));
    }
  }
  return top;
}

cv::Mat1f Model::expected_heights(const Eigen::Vector2d& origin_mm, double cell_mm, int columns, int rows,
                                  double z_printed_mm) const {
  check_grid_size(columns, rows, "expected heights of " + impl_->report.file);
  cv::Mat1f heights(rows, columns, std::numeric_limits<float>::quiet_NaN());
  for (int row = 0; row < rows; ++row) {
    for (int column = 0; column < columns; ++column) {
      const auto top = top_at(origin_mm.x() + column * cell_mm, origin_mm.y() + row * cell_mm, z_printed_mm);
      if (top) heights(row, column) = static_cast<float>(*top);
    }
  }
  return heights;
}

std::vector<std::vector<Eigen::Vector2d>> Model::slice(double z_mm) const {
  CGAL::Polygon_mesh_slicer<Mesh, Kernel> slicer(impl_->mesh);
  std::vector<std::vector<Point>> polylines;
  slicer(Kernel::Plane_3(0, 0, 1, -z_mm), std::back_inserter(polylines));
  std::vector<std::vector<Eigen::Vector2d>> result;
  for (const auto& polyline : polylines) {
    std::vector<Eigen::Vector2d> outline;
    for (const auto& point : polyline) outline.emplace_back(point.x(), point.y());
    result.push_back(std::move(outline));
  }
  return result;
}

}  // namespace layerscan::inspect
