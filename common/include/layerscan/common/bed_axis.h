// The bed axes a scan steps along: the head moves along the scan axis and the laser line lies across it. One
// type for the scan plan (gcode/), the surface sampler and the judgement (inspect/) and the profiles, which spell
// it "x" or "y".
#pragma once

#include <cstdint>
#include <optional>
#include <string_view>

namespace layerscan {

enum class BedAxis : std::uint8_t { kX, kY };

// 0 for X, 1 for Y: the index into (x, y) pairs such as Eigen::Vector2d or std::array<double, 2>.
constexpr int index_of(BedAxis axis) { return axis == BedAxis::kX ? 0 : 1; }
// The other bed axis (across the scan axis when given the scan axis).
constexpr BedAxis across(BedAxis axis) { return axis == BedAxis::kX ? BedAxis::kY : BedAxis::kX; }
// "x" or "y", as profiles spell it.
constexpr std::string_view to_string(BedAxis axis) { return axis == BedAxis::kX ? "x" : "y"; }
// "x"/"X" or "y"/"Y"; nullopt otherwise.
constexpr std::optional<BedAxis> parse_bed_axis(std::string_view text) {
  if (text == "x" || text == "X") return BedAxis::kX;
  if (text == "y" || text == "Y") return BedAxis::kY;
  return std::nullopt;
}

}  // namespace layerscan
