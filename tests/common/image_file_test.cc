#include "layerscan/common/image_file.h"

#include <catch2/catch.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <vector>

#include "layerscan/common/error.h"

using layerscan::ImageFormat;
using layerscan::read_image_header;

namespace {

std::string encoded(const std::string& extension, const cv::Mat& image) {
  std::vector<std::uint8_t> bytes;
  REQUIRE(cv::imencode(extension, image, bytes));
  return {bytes.begin(), bytes.end()};
}

}  // namespace

TEST_CASE("image headers give the format and size of what OpenCV writes", "[image]") {
  const cv::Mat colour(23, 37, CV_8UC3, cv::Scalar(1, 2, 3));
  const cv::Mat grey(23, 37, CV_8UC1, cv::Scalar(9));
  const std::pair<const char*, ImageFormat> formats[] = {{".jpg", ImageFormat::kJpeg},
                                                         {".png", ImageFormat::kPng},
                                                         {".bmp", ImageFormat::kBmp},
                                                         {".tiff", ImageFormat::kTiff}};
  for (const auto& [extension, format] : formats) {
    for (const cv::Mat* image : {&colour, &grey}) {
      INFO(extension << " channels " << image->channels());
      const auto header = read_image_header(encoded(extension, *image));
      REQUIRE(header);
      CHECK(header->format == format);
      CHECK(header->width_px == 37);
      CHECK(header->height_px == 23);
    }
  }
}

TEST_CASE("image headers that are cut short or unknown give nothing, never a read past the end", "[image][badarg]") {
  const std::string png = encoded(".png", cv::Mat(5, 7, CV_8UC1, cv::Scalar(0)));
  const std::string jpeg = encoded(".jpg", cv::Mat(5, 7, CV_8UC1, cv::Scalar(0)));
  for (std::size_t length = 0; length < 24; ++length) CHECK_FALSE(read_image_header(png.substr(0, length)));
  const std::size_t sof = jpeg.find("\xFF\xC0");
  REQUIRE(sof != std::string::npos);
  for (std::size_t length = 0; length < sof + 9; ++length) CHECK_FALSE(read_image_header(jpeg.substr(0, length)));
  CHECK(read_image_header(jpeg.substr(0, sof + 9)));
  CHECK_FALSE(read_image_header("GIF89a..."));
  CHECK_FALSE(read_image_header(std::string("\xFF\xD8\xFF\xD9", 4)));  // a JPEG without a frame
}

TEST_CASE("image sizes are bounded before decoding, naming the file", "[image][badarg]") {
  layerscan::ImageHeader header{ImageFormat::kPng, 20000, 20000};
  CHECK_THROWS_AS(layerscan::check_image_size(header, "huge.png"), layerscan::ImageError);
  CHECK_THROWS_WITH(layerscan::check_image_size(header, "huge.png"),
                    Catch::StartsWith("huge.png: 20000x20000 pixels by its header, more than the 100000000"));
  header.width_px = 0;
  CHECK_THROWS_WITH(layerscan::check_image_size(header, "empty.png"), Catch::Contains("empty.png"));
  CHECK_NOTHROW(layerscan::check_image_size({ImageFormat::kJpeg, 640, 480}, "ok.jpg"));
}
