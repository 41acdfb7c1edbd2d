// Small text helpers shared by the libraries.
#pragma once

#include <string>
#include <string_view>

namespace layerscan {

// `text` without the ASCII white space (space, tab, CR, LF, FF, VT) at either end; a view into `text`.
constexpr std::string_view trim(std::string_view text) {
  constexpr std::string_view kSpace = " \t\r\n\f\v";
  const std::size_t first = text.find_first_not_of(kSpace);
  if (first == std::string_view::npos) return text.substr(text.size());
  return text.substr(first, text.find_last_not_of(kSpace) - first + 1);
}

// `value` in fixed notation with `decimals` digits after the point, as printf's "%.*f" in the C locale:
// format_number(2.5, 2) is "2.50", format_number(0.126, 2) "0.13" (rounded, not truncated).
std::string format_number(double value, int decimals);

// `value` with at most `decimals` digits after the point, trailing zeros and a bare "-0" dropped: "0.125", "-0.2",
// "10" (G-code words, messages). Locale-independent (std::to_chars).
std::string format_trimmed(double value, int decimals);

}  // namespace layerscan
