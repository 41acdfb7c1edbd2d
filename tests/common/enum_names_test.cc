#include "layerscan/common/enum_names.h"

#include <catch2/catch.hpp>

namespace {

enum class Colour { kRed, kGreen, kBlue, kUnnamed };
constexpr layerscan::EnumNames<Colour, 3> kColourNames{
    {{{Colour::kRed, "red"}, {Colour::kGreen, "green"}, {Colour::kBlue, "blue"}}}};

}  // namespace

TEST_CASE("EnumNames turns values into names and back", "[enum_names]") {
  CHECK(kColourNames.name(Colour::kRed) == "red");
  CHECK(kColourNames.name(Colour::kBlue) == "blue");
  CHECK(kColourNames.value("green") == Colour::kGreen);
  CHECK(kColourNames.value("Green") == std::nullopt);  // exact names only
  CHECK(kColourNames.value("") == std::nullopt);
  for (const auto& [value, name] : kColourNames.entries) CHECK(kColourNames.value(name) == value);
  static_assert(kColourNames.name(Colour::kGreen) == "green");
  static_assert(kColourNames.value("blue") == Colour::kBlue);
}

TEST_CASE("EnumNames: a value without a name, the alternatives, one-to-one tables", "[enum_names]") {
  CHECK(kColourNames.name(Colour::kUnnamed).empty());
  CHECK(kColourNames.alternatives() == "red, green or blue");
  CHECK(layerscan::EnumNames<Colour, 1>{{{{Colour::kRed, "red"}}}}.alternatives() == "red");
  static_assert(kColourNames.one_to_one());
  static_assert(!layerscan::EnumNames<Colour, 2>{{{{Colour::kRed, "red"}, {Colour::kGreen, "red"}}}}.one_to_one());
  static_assert(!layerscan::EnumNames<Colour, 2>{{{{Colour::kRed, "red"}, {Colour::kRed, "rouge"}}}}.one_to_one());
}
