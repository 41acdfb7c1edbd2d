#include "layerscan/common/bed_axis.h"

#include <catch2/catch.hpp>

using namespace layerscan;

TEST_CASE("bed axis: index, the axis across, and the profiles' spelling", "[common][axis]") {
  STATIC_REQUIRE(index_of(BedAxis::kX) == 0);
  STATIC_REQUIRE(index_of(BedAxis::kY) == 1);
  STATIC_REQUIRE(across(BedAxis::kX) == BedAxis::kY);
  STATIC_REQUIRE(across(BedAxis::kY) == BedAxis::kX);
  for (BedAxis axis : {BedAxis::kX, BedAxis::kY}) CHECK(parse_bed_axis(to_string(axis)) == axis);
  CHECK(parse_bed_axis("Y") == BedAxis::kY);
  CHECK_FALSE(parse_bed_axis("z").has_value());
  CHECK_FALSE(parse_bed_axis("").has_value());
}
