#include "layerscan/common/text.h"

#include <catch2/catch.hpp>
#include <string>

#include "layerscan/common/version.h"

using layerscan::format_number;
using layerscan::trim;

TEST_CASE("trim drops white space at both ends, and only there", "[text]") {
  CHECK(trim("  G1 X1\t\r\n") == "G1 X1");
  CHECK(trim("\f\vok T:20 \r") == "ok T:20");
  CHECK(trim("a  b") == "a  b");
  CHECK(trim("") == "");
  CHECK(trim(" \t\r\n") == "");
  // A view into the argument: the caller's text must outlive it.
  const std::string text = "  word ";
  const std::string_view trimmed = trim(text);
  CHECK(trimmed.data() == text.data() + 2);
  CHECK(trimmed.size() == 4);
  static_assert(trim(" x ") == "x");
}

TEST_CASE("format_number writes fixed notation with the given decimals", "[text]") {
  CHECK(format_number(2.5, 2) == "2.50");
  CHECK(format_number(0.126, 2) == "0.13");
  CHECK(format_number(-1.04, 1) == "-1.0");
  CHECK(format_number(1234567.0, 0) == "1234567");
  CHECK(format_number(1e20, 1) == "100000000000000000000.0");
  CHECK(format_number(1.7976931348623157e308, 3).size() == 309 + 4);  // no fixed buffer cuts it short
}

TEST_CASE("the version is the project's, from CMake", "[text][version]") {
  CHECK(std::string(layerscan::kVersion) == LAYERSCAN_PROJECT_VERSION);
}

TEST_CASE("format_trimmed drops trailing zeros and a negative zero", "[text]") {
  CHECK(layerscan::format_trimmed(0.125, 3) == "0.125");
  CHECK(layerscan::format_trimmed(-0.2, 3) == "-0.2");
  CHECK(layerscan::format_trimmed(10.0, 1) == "10");
  CHECK(layerscan::format_trimmed(-0.0001, 3) == "0");
  CHECK(layerscan::format_trimmed(2.34567, 2) == "2.35");
}
