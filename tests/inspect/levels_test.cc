#include <catch2/catch.hpp>

#include <random>

#include "layerscan/common/error.h"
#include "layerscan/inspect/levels.h"

using layerscan::inspect::find_levels;
using layerscan::inspect::HeightSample;

TEST_CASE("levels of a staircase are found with their areas", "[levels]") {
  std::mt19937 random(5);
  std::normal_distribution<double> noise(0.0, 0.04);
  std::vector<HeightSample> samples;
  const double heights[] = {0.0, 4.69, 9.63, 14.55};
  const int counts[] = {5000, 1200, 900, 600};
  for (int level = 0; level < 4; ++level) {
    for (int i = 0; i < counts[level]; ++i) samples.push_back({heights[level] + noise(random), 0.1});
  }
  // Sparse samples on the risers between levels are not levels.
  for (double h = 0.2; h < 14.5; h += 0.05) samples.push_back({h, 0.1});

  const auto levels = find_levels(samples);
  REQUIRE(levels.size() == 4);
  for (int level = 0; level < 4; ++level) {
    INFO("level " << level);
    CHECK(levels[static_cast<std::size_t>(level)].height_mm == Approx(heights[level]).margin(0.01));
    CHECK(levels[static_cast<std::size_t>(level)].area_mm2 == Approx(counts[level] * 0.1).epsilon(0.05));
    CHECK(levels[static_cast<std::size_t>(level)].spread_mm == Approx(0.04).margin(0.01));
  }
}

TEST_CASE("a level that was not measured is absent", "[levels]") {
  std::vector<HeightSample> samples;
  for (int i = 0; i < 1000; ++i) samples.push_back({0.001 * (i % 7), 0.1});
  for (int i = 0; i < 1000; ++i) samples.push_back({9.63 + 0.001 * (i % 5), 0.1});
  const auto levels = find_levels(samples);
  REQUIRE(levels.size() == 2);
  CHECK(levels[1].height_mm == Approx(9.63).margin(0.01));
  CHECK(find_levels({}).empty());
}

TEST_CASE("level options are validated", "[levels]") {
  layerscan::inspect::LevelOptions options;
  options.bin_mm = 0;
  CHECK_THROWS_AS(find_levels({{1.0, 1.0}}, options), layerscan::DataError);
}
