#include "layerscan/common/check.h"

#include <catch2/catch.hpp>

#include "layerscan/common/error.h"

TEST_CASE("LAYERSCAN_CHECK: a failed invariant is an internal error naming the check, not bad input", "[check]") {
  CHECK_NOTHROW([] { LAYERSCAN_CHECK(1 + 1 == 2, "arithmetic"); }());
  try {
    const int cells = 0;
    LAYERSCAN_CHECK(cells > 0, "grid: no cells");
    FAIL("no throw");
  } catch (const layerscan::Error&) {
    FAIL("a failed check must not look like bad input (layerscan::Error)");
  } catch (const layerscan::InternalError& error) {
    CHECK_THAT(error.what(), Catch::StartsWith("internal check failed at check_test.cc:") &&
                                 Catch::Contains("grid: no cells (cells > 0)"));
  }
}
