// Small STL files built in memory for tests: boxes as triangles, written as ASCII (any line ending) or binary.
#pragma once

#include <array>
#include <string>
#include <vector>

namespace layerscan::testing {

using StlVertex = std::array<double, 3>;
using StlFacet = std::array<StlVertex, 3>;

// An axis-aligned box as 12 outward-facing triangles.
std::vector<StlFacet> box_facets(StlVertex low, StlVertex high);

std::string ascii_stl(const std::vector<StlFacet>& facets, const std::string& newline = "\n");
std::string binary_stl(const std::vector<StlFacet>& facets);

}  // namespace layerscan::testing
