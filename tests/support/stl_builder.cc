#include "stl_builder.h"

#include <cstdint>
#include <sstream>

namespace layerscan::testing {

std::vector<StlFacet> box_facets(StlVertex low, StlVertex high) {
  const auto corner = [&](int i) {
    return StlVertex{(i & 1) ? high[0] : low[0], (i & 2) ? high[1] : low[1], (i & 4) ? high[2] : low[2]};
  };
  const int quads[6][4] = {{0, 2, 3, 1}, {4, 5, 7, 6}, {0, 1, 5, 4}, {2, 6, 7, 3}, {0, 4, 6, 2}, {1, 3, 7, 5}};
  std::vector<StlFacet> facets;
  for (const auto& quad : quads) {
    facets.push_back({corner(quad[0]), corner(quad[1]), corner(quad[2])});
    facets.push_back({corner(quad[0]), corner(quad[2]), corner(quad[3])});
  }
  return facets;
}

std::string ascii_stl(const std::vector<StlFacet>& facets, const std::string& newline) {
  std::ostringstream text;
  text << "solid test" << newline;
  for (const auto& facet : facets) {
    text << "  facet normal 0 0 0" << newline << "    outer loop" << newline;
    for (const auto& v : facet) text << "      vertex " << v[0] << " " << v[1] << " " << v[2] << newline;
    text << "    endloop" << newline << "  endfacet" << newline;
  }
  text << "endsolid test" << newline;
  return text.str();
}

std::string binary_stl(const std::vector<StlFacet>& facets) {
  std::string bytes(80, ' ');
  const auto count = static_cast<std::uint32_t>(facets.size());
  bytes.append(reinterpret_cast<const char*>(&count), 4);
  for (const auto& facet : facets) {
    const float zero[3] = {0, 0, 0};
    bytes.append(reinterpret_cast<const char*>(zero), 12);
    for (const auto& v : facet) {
      const float xyz[3] = {static_cast<float>(v[0]), static_cast<float>(v[1]), static_cast<float>(v[2])};
      bytes.append(reinterpret_cast<const char*>(xyz), 12);
    }
    bytes.append(2, '\0');
  }
  return bytes;
}

}  // namespace layerscan::testing
