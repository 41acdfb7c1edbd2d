#include <spdlog/sinks/ostream_sink.h>
#include <spdlog/spdlog.h>

#include <catch2/catch.hpp>
#include <cmath>
#include <sstream>

#include "layerscan/common/error.h"
#include "layerscan/inspect/model.h"
#include "stl_builder.h"
#include "temp_folder.h"

using layerscan::FileError;
using layerscan::inspect::Model;

namespace {

using layerscan::testing::ascii_stl;
using layerscan::testing::binary_stl;
using Vertex = layerscan::testing::StlVertex;
using Facet = layerscan::testing::StlFacet;

std::vector<Facet> box(Vertex low, Vertex high) { return layerscan::testing::box_facets(low, high); }

std::filesystem::path shared_model(const std::string& name) {
  const auto shared = layerscan::testing::shared_data_dir();
  return shared.empty() ? shared : shared / "models" / name;
}

}  // namespace

TEST_CASE("a box in ASCII (CRLF) and binary STL gives the same solid", "[model]") {
  const auto facets = box({0, 0, 0}, {20, 10, 5});
  for (const auto& bytes : {ascii_stl(facets, "\r\n"), ascii_stl(facets, "\n"), binary_stl(facets)}) {
    Model model = Model::parse_stl(bytes, "box.stl");
    const auto& report = model.report();
    INFO(report.brief());
    CHECK(report.triangles_kept == 12);
    CHECK(report.closed);
    CHECK_FALSE(report.self_intersecting);
    CHECK(report.volume_mm3 == Approx(1000.0));
    model.place({110, 110, 0}, 0.0);
    CHECK(model.top_at(110, 110, 100).value() == Approx(5.0));
    CHECK(model.top_at(110, 110, 2.4).value() == Approx(2.4));  // printed up to 2.4 mm
    CHECK(model.top_at(119.9, 114.9, 100).value() == Approx(5.0));
    CHECK_FALSE(model.top_at(121, 110, 100));
    CHECK_FALSE(model.top_at(110, 110, -1.0));  // nothing printed yet
  }
}

TEST_CASE("inside-out faces are re-oriented, rotation places the footprint", "[model]") {
  auto facets = box({0, 0, 0}, {20, 10, 5});
  for (auto& facet : facets) std::swap(facet[1], facet[2]);
  Model model = Model::parse_stl(binary_stl(facets), "flipped.stl");
  CHECK(model.report().orientation_fixed);
  CHECK(model.report().volume_mm3 == Approx(1000.0));
  model.place({50, 50, 0}, 90.0);
  CHECK(model.placed_max_mm().x() - model.placed_min_mm().x() == Approx(10.0));
  CHECK(model.placed_max_mm().y() - model.placed_min_mm().y() == Approx(20.0));
  CHECK(model.top_at(50, 59, 10).value() == Approx(5.0));
  CHECK_FALSE(model.top_at(59, 50, 10));
}

TEST_CASE("slicing gives the footprint at a height", "[model]") {
  Model model = Model::parse_stl(binary_stl(box({0, 0, 0}, {20, 10, 5})), "box.stl");
  const auto outlines = model.slice(2.5);
  REQUIRE(outlines.size() == 1);
  double area = 0.0;  // shoelace
  const auto& outline = outlines.front();
  for (std::size_t i = 0; i + 1 < outline.size(); ++i) {
    area += outline[i].x() * outline[i + 1].y() - outline[i + 1].x() * outline[i].y();
  }
  CHECK(std::abs(area) / 2.0 == Approx(200.0));
  CHECK(model.slice(7.0).empty());
}

TEST_CASE("bad STL files are refused with the file and line", "[model][badarg]") {
  CHECK_THROWS_WITH(Model::parse_stl("", "empty.stl"), Catch::Contains("empty.stl: empty file"));
  CHECK_THROWS_WITH(Model::parse_stl("hello, I am a text file\n", "notes.stl"),
                    Catch::Contains("notes.stl:1: not an STL file"));
  CHECK_THROWS_WITH(Model::parse_stl("solid x\nendsolid x\n", "nothing.stl"), Catch::Contains("holds no triangles"));
  const std::string cube = ascii_stl(box({0, 0, 0}, {1, 1, 1}), "\n");
  CHECK_THROWS_WITH(Model::parse_stl(cube.substr(0, cube.find("endloop", cube.size() / 2)), "cut.stl"),
                    Catch::Contains("cut.stl:") && Catch::Contains("truncated"));
  std::string bad_number = cube;
  bad_number.replace(bad_number.find("vertex 0 0 0"), 12, "vertex 0 0 x1");
  CHECK_THROWS_WITH(Model::parse_stl(bad_number, "nan.stl"), Catch::Contains("nan.stl:4: \"x1\" is not a number"));

  auto open = box({0, 0, 0}, {1, 1, 1});
  open.pop_back();
  CHECK_THROWS_WITH(Model::parse_stl(binary_stl(open), "open.stl"),
                    Catch::Contains("open.stl: the model's surface is open"));
  layerscan::inspect::ModelLoadOptions lenient;
  lenient.require_closed = false;
  CHECK_FALSE(Model::parse_stl(binary_stl(open), "open.stl", lenient).report().closed);
  CHECK_THROWS_AS(Model::load_stl("/nonexistent/part.stl"), FileError);
}

TEST_CASE("two boxes touching along an edge are reported non-manifold", "[model][badarg]") {
  auto facets = box({0, 0, 0}, {1, 1, 1});
  const auto second = box({1, 1, 0}, {2, 2, 1});
  facets.insert(facets.end(), second.begin(), second.end());
  Model model = Model::parse_stl(binary_stl(facets), "pair.stl");
  INFO(model.report().brief());
  CHECK(model.report().non_manifold_points > 0);
  REQUIRE_FALSE(model.report().warnings.empty());
  CHECK_THAT(model.report().warnings.front(), Catch::Contains("non-manifold"));
  CHECK(model.report().volume_mm3 == Approx(2.0));
}

TEST_CASE("the shared models load and answer top heights", "[model][real]") {
  if (shared_model("box.stl").empty()) {
    WARN("skipped: ../shared/data is absent, the shared STL models were not loaded");
    return;
  }
  for (const char* name :
       {"pyramid.stl", "box.stl", "cylinder.stl", "cone.stl", "sphere.stl", "torus.stl", "M3_hex_nut.stl"}) {
    INFO(name);
    Model model = Model::load_stl(shared_model(name));
    INFO(model.report().brief());
    CHECK(model.report().closed);
    CHECK(model.report().volume_mm3 > 0.0);
  }
  Model pyramid = Model::load_stl(shared_model("pyramid.stl"));
  pyramid.place({110, 110, 0}, 0.0);
  const double height = pyramid.placed_max_mm().z();
  const double half_base = (pyramid.placed_max_mm().x() - pyramid.placed_min_mm().x()) / 2.0;
  // A square pyramid: the top falls linearly from the apex to the base edge.
  for (const double offset : {0.0, 3.0, 6.5, 10.0}) {
    CHECK(pyramid.top_at(110 + offset, 110, 100).value() == Approx(height * (1.0 - offset / half_base)).margin(1e-6));
  }
  Model torus = Model::load_stl(shared_model("torus.stl"));
  torus.place({110, 110, 0}, 0.0);
  CHECK_FALSE(torus.top_at(110, 110, 100));  // the hole
  const double outer = (torus.placed_max_mm().x() - torus.placed_min_mm().x()) / 2.0;
  const double tube_centre = 110 + outer - torus.placed_max_mm().z() / 2.0;
  CHECK(torus.top_at(tube_centre, 110, 100).value() == Approx(torus.placed_max_mm().z()).margin(0.05));
}

// Issue 15, case 11: a model scaled x1e6 (micrometres read as mm) made OpenCV try to allocate 2.2 PB.
TEST_CASE("a model larger than any machine is refused at load, naming the file", "[model][badarg]") {
  CHECK_THROWS_WITH(Model::parse_stl(binary_stl(box({0, 0, 0}, {30e6, 20e6, 6e6})), "huge.stl"),
                    Catch::Contains("huge.stl") && Catch::Contains("30000000") && Catch::Contains("larger than"));
  CHECK_NOTHROW(Model::parse_stl(binary_stl(box({0, 0, 0}, {300, 200, 60})), "big.stl"));
}

TEST_CASE("expected heights refuse a grid beyond the cell cap before allocating", "[model][badarg]") {
  Model model = Model::parse_stl(binary_stl(box({0, 0, 0}, {20, 10, 5})), "box.stl");
  CHECK_THROWS_AS(model.expected_heights({0, 0}, 0.001, 1000000, 1000000, 10.0), layerscan::DataError);
  CHECK_THROWS_AS(model.expected_heights({0, 0}, 0.1, -5, 10, 10.0), layerscan::DataError);
  CHECK(model.expected_heights({0, 0}, 1.0, 30, 20, 10.0).total() == 600u);
}

// Issue 15, case 12: a cut binary STL fell through to the ASCII reader: "not an STL file".
TEST_CASE("a truncated binary STL is reported as truncated, with the sizes", "[model][badarg]") {
  const std::string bytes = binary_stl(box({0, 0, 0}, {20, 10, 5}));  // 84 + 12 * 50 = 684 bytes
  REQUIRE(bytes.size() == 684);
  CHECK_THROWS_WITH(Model::parse_stl(bytes.substr(0, 500), "cut.stl"),
                    Catch::Contains("cut.stl: truncated binary STL: expected 684 bytes for 12 triangles, got 500"));
  // Its header may start with "solid", as some exporters write it.
  std::string solid_header = bytes;
  solid_header.replace(0, 5, "solid");
  CHECK_THROWS_WITH(Model::parse_stl(solid_header.substr(0, 300), "cut.stl"),
                    Catch::Contains("truncated binary STL: expected 684 bytes for 12 triangles, got 300"));
  CHECK_THROWS_WITH(Model::parse_stl(bytes + "extra", "long.stl"),
                    Catch::Contains("long.stl: binary STL longer than its header says") && Catch::Contains("got 689"));
  // Issue 15, case 7: the header's count is checked against the file size before anything is reserved.
  std::string claims_millions = bytes;
  const std::uint32_t five_million = 5000000;
  claims_millions.replace(80, 4, reinterpret_cast<const char*>(&five_million), 4);
  CHECK_THROWS_WITH(Model::parse_stl(claims_millions, "claims.stl"),
                    Catch::Contains("expected 250000084 bytes for 5000000 triangles, got 684"));
  // Text that is not an STL is still called that.
  CHECK_THROWS_WITH(Model::parse_stl(std::string(200, 'x') + "\n", "text.stl"), Catch::Contains("not an STL file"));
}

// Issue 15, case 7: a 5 M-triangle STL took minutes and 3 GB without a word.
TEST_CASE("a model over the triangle cap is refused, a large one logs its loading stages", "[model][badarg]") {
  const auto facets = box({0, 0, 0}, {20, 10, 5});
  layerscan::inspect::ModelLoadOptions capped;
  capped.max_triangles = 11;
  CHECK_THROWS_WITH(Model::parse_stl(binary_stl(facets), "many.stl", capped),
                    Catch::Contains("many.stl: 12 triangles, more than the 11 allowed"));
  CHECK_THROWS_WITH(Model::parse_stl(ascii_stl(facets), "many.stl", capped),
                    Catch::Contains("many.stl:") && Catch::Contains("more than 11 triangles"));

  std::ostringstream log;
  const auto previous = spdlog::default_logger();
  spdlog::set_default_logger(
      std::make_shared<spdlog::logger>("test", std::make_shared<spdlog::sinks::ostream_sink_mt>(log)));
  CHECK_NOTHROW(Model::parse_stl(binary_stl(facets), "small.stl"));  // below progress_triangles: quiet
  layerscan::inspect::ModelLoadOptions verbose;
  verbose.progress_triangles = 12;
  CHECK_NOTHROW(Model::parse_stl(binary_stl(facets), "large.stl", verbose));
  spdlog::set_default_logger(previous);
  CHECK_THAT(log.str(), !Catch::Contains("small.stl"));
  CHECK_THAT(log.str(), Catch::Contains("large.stl: 12 triangles: reading") &&
                            Catch::Contains("large.stl: 12 triangles: checking for self-intersections") &&
                            Catch::Contains("large.stl: 12 triangles: loaded"));
}
