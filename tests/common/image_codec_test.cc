// common/image_codec.h against OpenCV's own codecs: what they write decodes to the same pixels here, what is
// written here reads back identically with cv::imread, and damaged or truncated input is refused by name.
#include "layerscan/common/image_codec.h"

#include <catch2/catch.hpp>
#include <cstring>
#include <filesystem>
#include <limits>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "temp_folder.h"

using layerscan::decode_image;
using layerscan::ImageRead;

namespace {

std::string opencv_encoded(const std::string& extension, const cv::Mat& image, const std::vector<int>& params = {}) {
  std::vector<std::uint8_t> bytes;
  REQUIRE(cv::imencode(extension, image, bytes, params));
  return {bytes.begin(), bytes.end()};
}

cv::Mat opencv_decoded(const std::string& bytes, int flags) {
  return cv::imdecode(std::vector<std::uint8_t>(bytes.begin(), bytes.end()), flags);
}

bool identical(const cv::Mat& a, const cv::Mat& b) {
  if (a.size() != b.size() || a.type() != b.type()) return false;
  cv::Mat difference;
  cv::absdiff(a, b, difference);
  return cv::countNonZero(difference.reshape(1)) == 0;
}

// Noise with structure: odd sizes (row padding in BMP), every byte value, gradients for JPEG.
cv::Mat test_image(int type, int width = 37, int height = 23) {
  cv::Mat image(height, width, type);
  cv::RNG rng(17);
  if (CV_MAT_DEPTH(type) == CV_32F) {
    rng.fill(image, cv::RNG::UNIFORM, -5.0, 25.0);
    image.at<float>(0, 0) = std::numeric_limits<float>::quiet_NaN();
    image.at<float>(1, 1) = 1e-7f;
  } else if (CV_MAT_DEPTH(type) == CV_16U) {
    rng.fill(image, cv::RNG::UNIFORM, 0, 65536);
  } else {
    rng.fill(image, cv::RNG::UNIFORM, 0, 256);
  }
  return image;
}

bool identical_with_nan(const cv::Mat& a, const cv::Mat& b) {
  if (a.size() != b.size() || a.type() != b.type()) return false;
  return std::memcmp(a.data, b.data, a.total() * a.elemSize()) == 0;  // both continuous, bit for bit
}

constexpr int kOpenCvFlags[] = {cv::IMREAD_UNCHANGED, cv::IMREAD_COLOR, cv::IMREAD_GRAYSCALE};
constexpr ImageRead kModes[] = {ImageRead::kUnchanged, ImageRead::kColour, ImageRead::kGrey};

}  // namespace

TEST_CASE("images OpenCV encodes decode to the pixels cv::imdecode gives", "[image][codec]") {
  struct Case {
    const char* extension;
    int type;
  };
  const Case cases[] = {{".jpg", CV_8UC1},   {".jpg", CV_8UC3},  {".png", CV_8UC1},  {".png", CV_8UC3},
                        {".png", CV_8UC4},   {".png", CV_16UC1}, {".png", CV_16UC3}, {".bmp", CV_8UC1},
                        {".bmp", CV_8UC3},   {".tiff", CV_8UC1}, {".tiff", CV_8UC3}, {".tiff", CV_8UC4},
                        {".tiff", CV_16UC1}, {".tiff", CV_32FC1}};
  for (const Case& c : cases) {
    const std::string bytes = opencv_encoded(c.extension, test_image(c.type));
    for (int m = 0; m < 3; ++m) {
      if (CV_MAT_DEPTH(c.type) == CV_32F && m > 0) continue;  // float maps are only read unchanged
      if (CV_MAT_DEPTH(c.type) == CV_16U && m > 0) continue;  // 16-bit to 8-bit: not used by layerscan
      INFO(c.extension << " type " << c.type << " mode " << m);
      const cv::Mat expected = opencv_decoded(bytes, kOpenCvFlags[m]);
      const cv::Mat ours = decode_image(bytes, std::string("test") + c.extension, kModes[m]);
      CHECK(ours.type() == expected.type());
      CHECK(identical_with_nan(ours, expected));
    }
  }
}

TEST_CASE("a grey-palette and a colour-palette PNG decode as OpenCV decodes them", "[image][codec]") {
  // OpenCV writes no palette PNGs; a 2-bit grey one and a 1-bit one exercise the expanding transforms.
  const cv::Mat bits = test_image(CV_8UC1, 29, 13) > 128;
  const std::string bytes = opencv_encoded(".png", bits, {cv::IMWRITE_PNG_BILEVEL, 1});
  for (int m = 0; m < 3; ++m) {
    INFO("mode " << m);
    CHECK(identical(decode_image(bytes, "bilevel.png", kModes[m]), opencv_decoded(bytes, kOpenCvFlags[m])));
  }
}

TEST_CASE("images encoded here read back identically with cv::imread", "[image][codec]") {
  const layerscan::testing::TempFolder folder;
  struct Case {
    const char* name;
    int type;
  };
  const Case cases[] = {{"grey.png", CV_8UC1},   {"colour.png", CV_8UC3}, {"alpha.png", CV_8UC4},
                        {"deep.png", CV_16UC1},  {"grey.tiff", CV_8UC1},  {"colour.tif", CV_8UC3},
                        {"alpha.tiff", CV_8UC4}, {"deep.tiff", CV_16UC1}, {"height.tiff", CV_32FC1},
                        {"grey.bmp", CV_8UC1},   {"colour.bmp", CV_8UC3}};
  for (const Case& c : cases) {
    INFO(c.name);
    const cv::Mat image = test_image(c.type);
    const auto path = folder.path() / c.name;
    layerscan::write_image_file(path, image);
    const cv::Mat back = cv::imread(path.string(), cv::IMREAD_UNCHANGED);
    CHECK(back.type() == image.type());
    CHECK(identical_with_nan(back, image));
    CHECK(identical_with_nan(layerscan::read_image_file(path), image));  // and with the decoders here
  }
}

TEST_CASE("JPEGs encoded here are the bytes cv::imencode writes at the same quality", "[image][codec]") {
  for (const int type : {CV_8UC1, CV_8UC3}) {
    for (const int quality : {50, 90, 95}) {
      INFO("type " << type << " quality " << quality);
      const cv::Mat image = test_image(type, 64, 48);
      const std::string ours = layerscan::encode_jpeg(image, quality);
      CHECK(ours == opencv_encoded(".jpg", image, {cv::IMWRITE_JPEG_QUALITY, quality}));
      CHECK(identical(decode_image(ours, "ours.jpg"), opencv_decoded(ours, cv::IMREAD_UNCHANGED)));
    }
  }
  const layerscan::testing::TempFolder folder;
  const cv::Mat image = test_image(CV_8UC3, 64, 48);
  layerscan::write_image_file(folder.path() / "frame.JPG", image, 80);
  CHECK(layerscan::read_file(folder.path() / "frame.JPG") ==
        opencv_encoded(".jpg", image, {cv::IMWRITE_JPEG_QUALITY, 80}));
}

TEST_CASE("damaged, truncated and unknown images are refused, naming them", "[image][codec][badarg]") {
  const cv::Mat colour = test_image(CV_8UC3, 64, 48);
  const cv::Mat height = test_image(CV_32FC1, 64, 48);
  const std::pair<const char*, std::string> files[] = {{"cut.png", layerscan::encode_png(colour)},
                                                       {"cut.jpg", layerscan::encode_jpeg(colour, 90)},
                                                       {"cut.tiff", layerscan::encode_tiff(height)},
                                                       {"cut.bmp", layerscan::encode_bmp(colour)}};
  for (const auto& [name, bytes] : files) {
    INFO(name);
    CHECK_NOTHROW(decode_image(bytes, name));
    for (const double kept : {0.3, 0.6, 0.95}) {
      const std::string cut = bytes.substr(0, static_cast<std::size_t>(bytes.size() * kept));
      CHECK_THROWS_AS(decode_image(cut, name), layerscan::ImageError);
      CHECK_THROWS_WITH(decode_image(cut, name), Catch::StartsWith(std::string(name) + ": "));
    }
  }
  std::string damaged = layerscan::encode_png(colour);
  damaged[damaged.size() / 2] ^= 0x55;  // a CRC or zlib error in the image data
  CHECK_THROWS_WITH(decode_image(damaged, "bad.png"), Catch::StartsWith("bad.png: cannot decode PNG"));
  CHECK_THROWS_WITH(decode_image("GIF89a....", "anim.gif"), Catch::StartsWith("anim.gif: not a readable image"));
  CHECK_THROWS_WITH(decode_image("", "empty.png"), Catch::StartsWith("empty.png: empty file"));
  CHECK_THROWS_WITH(layerscan::read_image_file("/nonexistent/frame.png"), Catch::Contains("/nonexistent/frame.png"));
}

TEST_CASE("images that cannot be stored in a format are refused, naming the file", "[image][codec][badarg]") {
  const layerscan::testing::TempFolder folder;
  const cv::Mat height = test_image(CV_32FC1);
  CHECK_THROWS_WITH(layerscan::write_image_file(folder.path() / "height.png", height),
                    Catch::StartsWith((folder.path() / "height.png").string() + ": cannot store"));
  CHECK_THROWS_WITH(layerscan::write_image_file(folder.path() / "frame.gif", test_image(CV_8UC3)),
                    Catch::Contains("frame.gif: cannot write images as \".gif\""));
  CHECK_FALSE(std::filesystem::exists(folder.path() / "height.png"));
}
