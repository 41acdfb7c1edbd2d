#include "layerscan/common/scan_layer.h"

#include <charconv>
#include <ostream>

namespace layerscan {

std::optional<ScanLayer> ScanLayer::parse(std::string_view text) {
  if (text == "reference") return reference();
  int index = 0;
  const char* end = text.data() + text.size();
  const auto [stop, error] = std::from_chars(text.data(), end, index);
  if (text.empty() || error != std::errc() || stop != end || index < 0) return std::nullopt;
  return layer(index);
}

std::optional<ScanLayer> ScanLayer::from_json_index(int index) {
  if (index == -1) return reference();
  if (index < 0) return std::nullopt;
  return layer(index);
}

std::ostream& operator<<(std::ostream& out, const ScanLayer& layer) { return out << layer.label(); }

}  // namespace layerscan
