#include <catch2/catch.hpp>

#include <random>

#include "layerscan/inspect/bed_registration.h"

using layerscan::inspect::BedRegistration;
using layerscan::inspect::DriftOptions;
using layerscan::inspect::register_frame_on_bed;
using layerscan::inspect::register_scan_on_bed;

namespace {

// 480 rows: bed at `offset` (+ tilt), an object block of `object_rows` rows displaced by +40 px, noise 0.2 px.
std::vector<std::optional<double>> frame(double offset, double tilt, int object_rows, unsigned seed) {
  std::mt19937 random(seed);
  std::normal_distribution<double> noise(0.0, 0.2);
  std::vector<std::optional<double>> displacement(480);
  for (int row = 0; row < 480; ++row) {
    if (row < 20) continue;  // no line in the first rows
    const bool object = row >= 100 && row < 100 + object_rows;
    displacement[static_cast<std::size_t>(row)] = offset + tilt * (row - 240) + (object ? 40.0 : 0.0) + noise(random);
  }
  return displacement;
}

}  // namespace

TEST_CASE("the bed offset is found under an object and noise", "[drift]") {
  DriftOptions options;
  for (const int object_rows : {0, 100, 300}) {
    const auto result = register_frame_on_bed(frame(-12.5, 0.0, object_rows, 7), options);
    INFO("object rows " << object_rows);
    REQUIRE(result.source == BedRegistration::Source::kMeasured);
    CHECK(result.offset_px == Approx(-12.5).margin(0.05));
    CHECK(result.bed_rows == Approx(460 - object_rows).margin(10));
    CHECK(result.residual_px == Approx(0.2).margin(0.06));
  }
}

TEST_CASE("a tilted bed line is fitted when asked", "[drift]") {
  DriftOptions options;
  options.fit_tilt = true;
  const auto result = register_frame_on_bed(frame(3.0, 0.004, 120, 3), options);
  REQUIRE(result.source == BedRegistration::Source::kMeasured);
  CHECK(result.offset_px == Approx(3.0).margin(0.05));
  CHECK(result.tilt_px_per_row == Approx(0.004).margin(0.0005));
}

TEST_CASE("a frame with too little bed is not guessed", "[drift]") {
  DriftOptions options;
  options.min_bed_fraction = 0.1;
  // Only 10 measured rows: not enough to call anything the bed. (A frame filled by an object top cannot be told
  // from the bed on its own; register_scan_on_bed catches that from the neighbours, tested below.)
  std::vector<std::optional<double>> displacement(480);
  for (int row = 0; row < 10; ++row) displacement[static_cast<std::size_t>(row)] = 0.0;
  CHECK(register_frame_on_bed(displacement, options).source == BedRegistration::Source::kUnavailable);
  CHECK(register_frame_on_bed({}, options).source == BedRegistration::Source::kUnavailable);
  options.enabled = false;
  CHECK(register_frame_on_bed(frame(5.0, 0, 0, 1), options).source == BedRegistration::Source::kDisabled);
}

TEST_CASE("a scan follows growing drift and interpolates frames without bed", "[drift]") {
  DriftOptions options;
  std::vector<std::vector<std::optional<double>>> frames;
  for (int i = 0; i < 20; ++i) {
    // Frames 8 and 9 are filled by an object top (all rows displaced): their own estimate would be wrong.
    const double drift = -10.0 - 0.3 * i;
    if (i == 8 || i == 9) {
      frames.push_back(frame(drift + 25.0, 0.0, 0, static_cast<unsigned>(i)));
    } else {
      frames.push_back(frame(drift, 0.0, 150, static_cast<unsigned>(i)));
    }
  }
  const auto result = register_scan_on_bed(frames, options);
  REQUIRE(result.size() == 20);
  for (int i = 0; i < 20; ++i) {
    INFO("frame " << i);
    CHECK(result[static_cast<std::size_t>(i)].offset_px == Approx(-10.0 - 0.3 * i).margin(0.1));
  }
  CHECK(result[8].source == BedRegistration::Source::kInterpolated);
  CHECK(result[9].source == BedRegistration::Source::kInterpolated);
  CHECK(result[7].source == BedRegistration::Source::kMeasured);
}
