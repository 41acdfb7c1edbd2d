#include "layerscan/common/text.h"

#include <algorithm>
#include <cstdio>

namespace layerscan {

std::string format_number(double value, int decimals) {
  const int length = std::snprintf(nullptr, 0, "%.*f", decimals, value);
  std::string text(static_cast<std::size_t>(std::max(length, 0)), '\0');
  std::snprintf(text.data(), text.size() + 1, "%.*f", decimals, value);
  return text;
}

}  // namespace layerscan
