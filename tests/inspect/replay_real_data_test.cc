// Acceptance on the study's real captures (../shared/data/scans/seed-report-0508): skipped, with a message,
// when the shared data is absent.
#include <catch2/catch.hpp>

#include "layerscan/inspect/replay.h"
#include "temp_folder.h"

using namespace layerscan::inspect;

namespace {

std::filesystem::path scans_dir() {
  const auto shared = layerscan::testing::shared_data_dir();
  return shared.empty() ? shared : shared / "scans" / "seed-report-0508";
}

ReplayOptions study_options(const std::string& scan_folder) {
  ReplayOptions options;
  options.reference_folder = scans_dir() / "05.08.24.Reference_Scan";
  options.scan_folder = scans_dir() / scan_folder;
  options.profile = load_scanner_profile(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "configs/seed-report.json");
  options.geometry = options.profile.geometry;
  return options;
}

}  // namespace

TEST_CASE("real staircase: bare bed reads 0 and the three levels are near the caliper heights", "[replay][real]") {
  if (scans_dir().empty()) {
    WARN("skipped: ../shared/data is absent, the real-scan acceptance was not run");
    return;
  }
  const auto result = run_replay(study_options("1mmscan_stairs"));
  CHECK(result.pairing.count == 65);
  INFO("bed median " << result.bed.stats.median << " spread " << result.bed.stats.spread << " over "
                     << result.bed.stats.count);
  CHECK(std::abs(result.bed.stats.median) <= 0.05);
  CHECK(result.bed.stats.spread <= 0.05);
  CHECK(result.bed.stats.count > 5000);

  const auto levels = result.object_levels();
  for (const auto& level : levels) UNSCOPED_INFO("level " << level.height_mm << " mm, area " << level.area_mm2);
  REQUIRE(levels.size() == 3);
  const double truth[] = {4.69, 9.63, 14.55};
  for (int i = 0; i < 3; ++i) {
    CHECK(levels[static_cast<std::size_t>(i)].height_mm == Approx(truth[i]).margin(0.3));
    CHECK(levels[static_cast<std::size_t>(i)].area_mm2 > 20.0);
  }
  // The laser shadow behind the steps is real: occluded cells exist and are not zero heights.
  CHECK(result.heights.count(CellState::kOccluded) > 100);
}

TEST_CASE("real drift: the earlier bare-bed scan reads 0 mm after compensation, -2 to -3 mm before",
          "[replay][real][drift]") {
  if (scans_dir().empty()) {
    WARN("skipped: ../shared/data is absent, the real drift check was not run");
    return;
  }
  auto options = study_options("1mm_no object");
  options.profile.drift.enabled = false;
  const auto raw = run_replay(options);
  std::vector<double> raw_heights;
  for (const float h : raw.heights.height_mm) {
    if (std::isfinite(h)) raw_heights.push_back(h);
  }
  const auto raw_stats = robust_stats(raw_heights);
  INFO("uncompensated median " << raw_stats.median);
  CHECK(raw_stats.median < -1.8);
  CHECK(raw_stats.median > -3.2);

  options.profile.drift.enabled = true;
  const auto compensated = run_replay(options);
  std::vector<double> heights;
  for (const float h : compensated.heights.height_mm) {
    if (std::isfinite(h)) heights.push_back(h);
  }
  const auto stats = robust_stats(heights);
  INFO("compensated median " << stats.median << " spread " << stats.spread);
  CHECK(std::abs(stats.median) <= 0.02);
  CHECK(stats.spread <= 0.05);
  CHECK(compensated.object_levels().empty());
}
