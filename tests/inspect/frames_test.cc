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

namespace {

std::uint32_t crc32(const std::string& bytes) {
  std::uint32_t crc = 0xFFFFFFFFu;
  for (const char c : bytes) {
    crc ^= static_cast<unsigned char>(c);
    for (int k = 0; k < 8; ++k) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
  }
  return ~crc;
}

std::string big_endian(std::uint32_t value) {
  return {static_cast<char>(value >> 24), static_cast<char>(value >> 16), static_cast<char>(value >> 8),
          static_cast<char>(value)};
}

std::string png_chunk(const std::string& type, const std::string& data) {
  return big_endian(static_cast<std::uint32_t>(data.size())) + type + data + big_endian(crc32(type + data));
}

// A PNG whose header claims width x height (8-bit RGB) but whose pixel data is a few bytes of junk: decoding it
// fails, so a size error proves the header was read first.
std::string png_claiming(std::uint32_t width, std::uint32_t height) {
  const std::string header = big_endian(width) + big_endian(height) + std::string("\x08\x02\x00\x00\x00", 5);
  return std::string("\x89PNG\r\n\x1a\n", 8) + png_chunk("IHDR", header) + png_chunk("IDAT", "junk") +
         png_chunk("IEND", "");
}

// A real JPEG of a noisy 64 x 48 picture (its entropy-coded data is a few kB).
std::string noisy_jpeg() {
  cv::Mat image(48, 64, CV_8UC3);
  cv::randu(image, cv::Scalar::all(0), cv::Scalar::all(255));
  std::vector<std::uint8_t> bytes;
  REQUIRE(cv::imencode(".jpg", image, bytes));
  return {bytes.begin(), bytes.end()};
}

}  // namespace

// Issue 15, case 7: a 20000 x 20000 frame was decoded (12 s, 1.3 GB) before its size was refused.
TEST_CASE("frames: the size is read from the header and refused before decoding", "[frames][badarg]") {
  layerscan::testing::TempFolder folder;
  layerscan::write_file_atomically(folder / "huge.png", png_claiming(20000, 20000));
  CHECK_THROWS_WITH(load_frame(folder / "huge.png"),
                    Catch::Contains("huge.png: 20000x20000 pixels") && Catch::Contains("not decoded"));
  layerscan::write_file_atomically(folder / "wrong.png", png_claiming(800, 600));
  CHECK_THROWS_WITH(load_frame(folder / "wrong.png", {640, 480}),
                    Catch::Contains("wrong.png: frame is 800x600, expected 640x480"));
  // A JPEG's size comes from its SOF marker (here: a header without any image data).
  const std::string jpeg_header(
      "\xFF\xD8\xFF\xC0\x00\x11\x08\x4E\x20\x4E\x20\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01"
      "\xFF\xD9",
      23);
  layerscan::write_file_atomically(folder / "huge.jpg", jpeg_header);
  CHECK_THROWS_WITH(load_frame(folder / "huge.jpg"),
                    Catch::Contains("huge.jpg: 20000x20000 pixels") && Catch::Contains("not decoded"));
}

// Issue 15, case 12: libjpeg warned on stderr without the file's name, and the damaged frame was used.
TEST_CASE("frames: a JPEG with corrupt data is refused, naming the file and the damage", "[frames][badarg]") {
  layerscan::testing::TempFolder folder;
  const std::string good = noisy_jpeg();
  layerscan::write_file_atomically(folder / "good.jpg", good);
  const cv::Mat decoded = load_frame(folder / "good.jpg");
  CHECK(decoded.size() == cv::Size(64, 48));
  // Bit for bit what OpenCV decodes.
  const cv::Mat reference = cv::imdecode(std::vector<std::uint8_t>(good.begin(), good.end()), cv::IMREAD_UNCHANGED);
  CHECK(cv::norm(decoded, reference, cv::NORM_INF) == 0.0);

  const std::size_t scan = good.find("\xFF\xDA");
  REQUIRE(scan != std::string::npos);
  REQUIRE(good.size() > scan + 1200);
  // Entropy-coded data missing in the middle; the end marker is still there.
  std::string cut = good;
  cut.erase(scan + 200, 600);
  layerscan::write_file_atomically(folder / "cut_middle.jpg", cut);
  CHECK_THROWS_WITH(load_frame(folder / "cut_middle.jpg"),
                    Catch::Contains("cut_middle.jpg: corrupt JPEG data") && Catch::Contains("frame refused"));
  // Junk between the image data and the end marker.
  std::string padded = good;
  padded.insert(padded.size() - 2, "\x01\x02\x03\x04\x05");
  layerscan::write_file_atomically(folder / "junk.jpg", padded);
  CHECK_THROWS_WITH(load_frame(folder / "junk.jpg"), Catch::Contains("junk.jpg: corrupt JPEG data"));
}

TEST_CASE("frames: the study's JPEGs decode bit for bit as OpenCV decodes them", "[frames][real]") {
  const auto scans = layerscan::testing::shared_data_dir() / "scans";
  if (layerscan::testing::shared_data_dir().empty() || !std::filesystem::is_directory(scans)) {
    WARN("skipped: ../shared/data/scans is absent");
    return;
  }
  int compared = 0;
  for (const auto& entry : std::filesystem::recursive_directory_iterator(scans)) {
    if (entry.path().extension() != ".jpg") continue;
    INFO(entry.path());
    const cv::Mat ours = load_frame(entry.path());
    const cv::Mat opencv = cv::imread(entry.path().string(), cv::IMREAD_UNCHANGED);
    REQUIRE(ours.size() == opencv.size());
    REQUIRE(ours.type() == opencv.type());
    CHECK(cv::norm(ours, opencv, cv::NORM_INF) == 0.0);
    ++compared;
  }
  CHECK(compared >= 195);
}
