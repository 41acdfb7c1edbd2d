// One table of names per enum, the only place its values turn into the strings that JSON and HTTP carry:
//
//   constexpr EnumNames<Colour, 2> kColourNames{{{Colour::kRed, "red"}, {Colour::kBlue, "blue"}}};
//   kColourNames.name(Colour::kRed)     -> "red"
//   kColourNames.value("blue")          -> Colour::kBlue
//   kColourNames.value("green")         -> nullopt
//
// A value missing from its table is a programming error: name() then returns "" (a unit test per table catches
// it; see tests/common/enum_names_test.cc for the check every table's test can make).
#pragma once

#include <array>
#include <cstddef>
#include <optional>
#include <string>
#include <string_view>
#include <utility>

namespace layerscan {

template <class Enum, std::size_t N>
struct EnumNames {
  std::array<std::pair<Enum, std::string_view>, N> entries;

  constexpr std::string_view name(Enum value) const {
    for (const auto& [entry, text] : entries) {
      if (entry == value) return text;
    }
    return {};
  }
  constexpr std::optional<Enum> value(std::string_view text) const {
    for (const auto& [entry, entry_text] : entries) {
      if (entry_text == text) return entry;
    }
    return std::nullopt;
  }
  // "a, b or c": the accepted names, for error messages.
  std::string alternatives() const {
    std::string out;
    for (std::size_t i = 0; i < N; ++i) {
      if (i > 0) out += i + 1 == N ? " or " : ", ";
      out += entries[i].second;
    }
    return out;
  }
  // Every value has one name and every name one value (for the tables' unit tests).
  constexpr bool one_to_one() const {
    for (std::size_t i = 0; i < N; ++i) {
      for (std::size_t j = i + 1; j < N; ++j) {
        if (entries[i].first == entries[j].first || entries[i].second == entries[j].second) return false;
      }
      if (entries[i].second.empty()) return false;
    }
    return true;
  }
};

}  // namespace layerscan
