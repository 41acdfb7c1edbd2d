// The readers shared by the job commands: defect thresholds from a profile or a --defects-config file.
#include "layerscan/daemon/job_setup.h"

#include <catch2/catch.hpp>

#include "layerscan/common/error.h"

using namespace layerscan;
using namespace layerscan::daemon;

namespace {

inspect::DefectOptions read(const std::string& text) {
  return defect_options_from_config(parse_config(text, "profile.json")["defects"]);
}

}  // namespace

TEST_CASE("defect thresholds: every field is read, the rest keep their defaults", "[job_setup]") {
  const inspect::DefectOptions defaults;
  const inspect::DefectOptions none = read(R"({"scanner": {}})");
  CHECK(none.min_depth_mm == defaults.min_depth_mm);
  CHECK(none.under_extrusion_mm == defaults.under_extrusion_mm);

  const inspect::DefectOptions options = read(R"({"defects": {
      "min_depth_mm": 0.5, "min_excess_mm": 0.6, "min_area_mm2": 3, "outside_margin_mm": 2, "max_shift_mm": 4,
      "min_shift_mm": 0.4, "max_slope_step_mm": 0.7, "step_clearance_mm": 0.3, "drift_threshold_mm": 0.3,
      "detached_fraction": 0.5, "bed_level_mm": 0.2, "under_extrusion_mm": 0.08, "under_extrusion_window_mm": 3,
      "min_under_extrusion_area_mm2": 12}})");
  CHECK(options.min_depth_mm == 0.5);
  CHECK(options.min_excess_mm == 0.6);
  CHECK(options.min_area_mm2 == 3);
  CHECK(options.outside_margin_mm == 2);
  CHECK(options.max_shift_mm == 4);
  CHECK(options.min_shift_mm == 0.4);
  CHECK(options.max_slope_step_mm == 0.7);
  CHECK(options.step_clearance_mm == 0.3);
  CHECK(options.drift_threshold_mm == 0.3);
  CHECK(options.detached_fraction == 0.5);
  CHECK(options.bed_level_mm == 0.2);
  CHECK(options.under_extrusion_mm == 0.08);
  CHECK(options.under_extrusion_window_mm == 3);
  CHECK(options.min_under_extrusion_area_mm2 == 12);
}

TEST_CASE("defect thresholds: bad fields are named", "[job_setup][badarg]") {
  CHECK_THROWS_WITH(read(R"({"defects": {"min_aera_mm2": 3}})"),
                    Catch::Contains("profile.json: defects.min_aera_mm2: unknown field"));
  CHECK_THROWS_WITH(read(R"({"defects": {"under_extrusion_mm": -1}})"),
                    Catch::Contains("defects.under_extrusion_mm"));
  CHECK_THROWS_WITH(read(R"({"defects": {"min_depth_mm": "deep"}})"), Catch::Contains("defects.min_depth_mm"));
  CHECK_THROWS_AS(read(R"({"defects": {"detached_fraction": 2}})"), ConfigError);
}
