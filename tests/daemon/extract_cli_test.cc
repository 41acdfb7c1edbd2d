// `layerscan extract` end to end: the frame readers' checks apply to the images it is given (issue 15, case 12).
#include <catch2/catch.hpp>

#include <opencv2/imgcodecs.hpp>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "temp_folder.h"

using layerscan::testing::run_command;
using layerscan::testing::shell_quoted;
using layerscan::testing::TempFolder;

namespace {

const std::string kLayerscan = LAYERSCAN_BINARY_PATH;

// A red vertical stripe at column 100 on a noisy dark background, as JPEG.
std::string stripe_jpeg() {
  cv::Mat3b frame(120, 200, cv::Vec3b(8, 8, 8));
  cv::randu(frame, cv::Scalar(0, 0, 0), cv::Scalar(24, 24, 24));
  for (int row = 0; row < frame.rows; ++row) {
    for (int column = 96; column <= 104; ++column) frame(row, column)[2] = 250;
  }
  std::vector<std::uint8_t> bytes;
  REQUIRE(cv::imencode(".jpg", frame, bytes, {cv::IMWRITE_JPEG_QUALITY, 95}));
  return std::string(bytes.begin(), bytes.end());
}

}  // namespace

TEST_CASE("extract: finds the line in a good JPEG and refuses a corrupt one by name", "[cli][badarg]") {
  TempFolder folder;
  const std::string good = stripe_jpeg();
  layerscan::write_file_atomically(folder / "good.jpg", good);
  std::string output;
  REQUIRE(run_command(kLayerscan + " extract --json " + shell_quoted(folder / "good.jpg"), output) == 0);
  CHECK_THAT(output, Catch::Contains("\"valid_rows\":120"));

  // Entropy-coded data cut out of the middle; the end marker is still there. cv::imread used it with a warning.
  const std::size_t scan = good.find("\xFF\xDA");
  REQUIRE(scan != std::string::npos);
  REQUIRE(good.size() > scan + 800);
  std::string cut = good;
  cut.erase(scan + 200, 400);
  layerscan::write_file_atomically(folder / "cut.jpg", cut);
  const int status = run_command(kLayerscan + " extract " + shell_quoted(folder / "cut.jpg"), output);
  CHECK(status != 0);
  CHECK(status != 2);  // a clear error, not an internal one
  CHECK_THAT(output, Catch::Contains("cut.jpg: corrupt JPEG data"));

  // A header claiming 20000 x 20000 is refused before decoding.
  std::string huge = good;
  const std::size_t sof = huge.find("\xFF\xC0");
  REQUIRE(sof != std::string::npos);
  huge[sof + 5] = static_cast<char>(0x4E);  // height 0x4E20 = 20000
  huge[sof + 6] = static_cast<char>(0x20);
  huge[sof + 7] = static_cast<char>(0x4E);  // width
  huge[sof + 8] = static_cast<char>(0x20);
  layerscan::write_file_atomically(folder / "huge.jpg", huge);
  CHECK(run_command(kLayerscan + " extract " + shell_quoted(folder / "huge.jpg"), output) != 0);
  CHECK_THAT(output, Catch::Contains("huge.jpg: 20000x20000 pixels"));
}
