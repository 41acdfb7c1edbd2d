#include "layerscan/common/scan_layer.h"

#include <catch2/catch.hpp>
#include <sstream>

using namespace layerscan;

TEST_CASE("scan layer: the reference and printed layers, and their spellings at the edges", "[common][layer]") {
  const ScanLayer reference = ScanLayer::reference();
  const ScanLayer seventh = ScanLayer::layer(7);
  CHECK(reference.is_reference());
  CHECK_FALSE(seventh.is_reference());
  CHECK(seventh.index() == 7);
  CHECK(reference.label() == "reference scan");
  CHECK(seventh.label() == "layer 7");
  std::ostringstream logged;
  logged << seventh;
  CHECK(logged.str() == "layer 7");

  // The @layerscan marker and the HTTP API: "reference" or the index, both ways.
  CHECK(reference.marker_value() == "reference");
  CHECK(seventh.marker_value() == "7");
  CHECK(ScanLayer::parse("reference") == reference);
  CHECK(ScanLayer::parse("7") == seventh);
  CHECK(ScanLayer::parse("0") == ScanLayer::layer(0));
  for (const char* text : {"", "-1", "7x", " 7", "Reference", "2147483648"}) {
    INFO(text);
    CHECK_FALSE(ScanLayer::parse(text).has_value());
  }

  // report.json: -1 is the reference.
  CHECK(reference.json_index() == -1);
  CHECK(seventh.json_index() == 7);
  CHECK(ScanLayer::from_json_index(-1) == reference);
  CHECK(ScanLayer::from_json_index(7) == seventh);
  CHECK_FALSE(ScanLayer::from_json_index(-2).has_value());

  // The reference comes first.
  CHECK(reference < ScanLayer::layer(0));
  CHECK(ScanLayer::layer(0) < seventh);
  CHECK(reference != ScanLayer::layer(0));
}

TEST_CASE("scan layer: a negative layer index or the reference's index is a bug, not input", "[common][layer]") {
  CHECK_THROWS_AS(ScanLayer::layer(-1), InternalError);
  CHECK_THROWS_AS(ScanLayer::reference().index(), InternalError);
}
