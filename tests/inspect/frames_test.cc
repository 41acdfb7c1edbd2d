#include <catch2/catch.hpp>

#include <fstream>
#include <opencv2/imgcodecs.hpp>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/inspect/frames.h"
#include "temp_folder.h"

using layerscan::ImageError;
using layerscan::inspect::load_frame;

namespace {

void write_jpeg(const std::filesystem::path& path, cv::Size size) {
  cv::Mat image(size, CV_8UC3, cv::Scalar(10, 20, 200));
  REQUIRE(cv::imwrite(path.string(), image));
}

}  // namespace

TEST_CASE("frames load and report their problems by file name", "[frames]") {
  layerscan::testing::TempFolder folder;
  write_jpeg(folder / "good.jpg", {64, 48});
  CHECK(load_frame(folder / "good.jpg").size() == cv::Size(64, 48));
  CHECK_THROWS_WITH(load_frame(folder / "good.jpg", {640, 480}), Catch::Contains("good.jpg: frame is 64x48"));

  // Truncated JPEG: OpenCV would decode it partially with a warning; we refuse it.
  const std::string bytes = layerscan::read_file(folder / "good.jpg");
  layerscan::write_file_atomically(folder / "cut.jpg", bytes.substr(0, bytes.size() / 2));
  CHECK_THROWS_WITH(load_frame(folder / "cut.jpg"), Catch::Contains("cut.jpg: truncated JPEG"));

  layerscan::write_file_atomically(folder / "empty.jpg", "");
  CHECK_THROWS_WITH(load_frame(folder / "empty.jpg"), Catch::Contains("empty.jpg: empty file"));
  layerscan::write_file_atomically(folder / "text.png", "this is not an image");
  CHECK_THROWS_WITH(load_frame(folder / "text.png"), Catch::Contains("text.png: not a readable image"));
  CHECK_THROWS_AS(load_frame(folder / "missing.jpg"), ImageError);
}

TEST_CASE("scan folders pair by step", "[frames]") {
  layerscan::testing::TempFolder folder;
  CHECK_THROWS_WITH(layerscan::inspect::list_scan_frames(folder.path()), Catch::Contains("no image files"));
  const auto pairing = layerscan::inspect::pair_frames("ref", 65, "scan", 65, false);
  CHECK(pairing.count == 65);
  CHECK(pairing.mismatch.empty());
  CHECK_THROWS_WITH(layerscan::inspect::pair_frames("ref", 65, "scan", 60, false),
                    Catch::Contains("reference ref has 65 frames, scan scan has 60"));
  const auto prefix = layerscan::inspect::pair_frames("ref", 65, "scan", 60, true);
  CHECK(prefix.count == 60);
  CHECK_THAT(prefix.mismatch, Catch::Contains("used the first 60"));
}
