// The V4L2 camera's device-free parts (printer/v4l2.h): format choice, MJPEG and YUYV buffers to BGR frames,
// exposure times from driver timestamps, a stream's buffers as snapshots, the exposure from the driver's controls,
// and the open errors. No camera exists here: the ioctl path (capture, the capture thread) is not exercised.
#include "layerscan/printer/v4l2.h"

#include <catch2/catch.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "temp_folder.h"

using namespace layerscan::printer;
using std::chrono::steady_clock;

namespace {

bool identical(const cv::Mat& a, const cv::Mat& b) {
  if (a.size() != b.size() || a.type() != b.type()) return false;
  cv::Mat difference;
  cv::absdiff(a, b, difference);
  return cv::countNonZero(difference.reshape(1)) == 0;
}

cv::Mat noise(int type, int width, int height) {
  cv::Mat image(height, width, type);
  cv::RNG rng(4);
  rng.fill(image, cv::RNG::UNIFORM, 0, 256);
  cv::GaussianBlur(image, image, {5, 5}, 0);  // JPEG-friendly
  return image;
}

}  // namespace

TEST_CASE("V4L2 format choice prefers MJPEG, then YUYV", "[camera][v4l2]") {
  const std::uint32_t h264 = V4L2_PIX_FMT_H264;
  CHECK(choose_pixel_format({kV4l2Yuyv, kV4l2Mjpeg}) == kV4l2Mjpeg);
  CHECK(choose_pixel_format({h264, kV4l2Yuyv}) == kV4l2Yuyv);
  CHECK(choose_pixel_format({kV4l2Yuyv, kV4l2Jpeg}) == kV4l2Jpeg);
  CHECK_FALSE(choose_pixel_format({h264}));
  CHECK_FALSE(choose_pixel_format({}));
  CHECK(fourcc_name(kV4l2Mjpeg) == "MJPG");
  CHECK(fourcc_name(kV4l2Yuyv) == "YUYV");
}

TEST_CASE("MJPEG buffers decode to the frame cv::imdecode gives, damaged ones are refused by device",
          "[camera][v4l2]") {
  const cv::Mat frame = noise(CV_8UC3, 64, 48);
  std::vector<std::uint8_t> encoded;
  REQUIRE(cv::imencode(".jpg", frame, encoded, {cv::IMWRITE_JPEG_QUALITY, 85}));
  std::string bytes(encoded.begin(), encoded.end());
  const V4l2Format format{kV4l2Mjpeg, 64, 48, 0};
  // Drivers hand over the buffer's `bytesused`, which may run past the end marker with padding.
  const cv::Mat decoded = decode_v4l2_frame(format, bytes + std::string(100, '\0'), "v4l2:/dev/video9");
  CHECK(identical(decoded, cv::imdecode(encoded, cv::IMREAD_COLOR)));

  CHECK_THROWS_AS(decode_v4l2_frame(format, bytes.substr(0, bytes.size() / 2), "v4l2:/dev/video9"),
                  layerscan::CameraError);
  CHECK_THROWS_WITH(decode_v4l2_frame(format, bytes.substr(0, bytes.size() / 2), "v4l2:/dev/video9"),
                    Catch::StartsWith("v4l2:/dev/video9: "));
  CHECK_THROWS_WITH(decode_v4l2_frame(format, std::string(4096, '\0'), "v4l2:/dev/video9"),
                    Catch::StartsWith("v4l2:/dev/video9: not a readable image"));
  CHECK_THROWS_WITH(decode_v4l2_frame({kV4l2Mjpeg, 640, 480, 0}, bytes, "v4l2:/dev/video9"),
                    Catch::Contains("the JPEG frame is 64x48, the device was set to 640x480"));
  CHECK_THROWS_WITH(decode_v4l2_frame({V4L2_PIX_FMT_H264, 64, 48, 0}, bytes, "v4l2:/dev/video9"),
                    Catch::Contains("cannot decode H264 frames"));
}

TEST_CASE("YUYV buffers decode with cv::cvtColor, honouring the driver's line pitch", "[camera][v4l2]") {
  const int width = 34, height = 10;
  const cv::Mat packed = noise(CV_8UC2, width, height);
  cv::Mat expected;
  cv::cvtColor(packed, expected, cv::COLOR_YUV2BGR_YUYV);
  const std::string tight(reinterpret_cast<const char*>(packed.data), packed.total() * 2);
  CHECK(identical(decode_v4l2_frame({kV4l2Yuyv, width, height, 2 * width}, tight, "v4l2:cam"), expected));
  CHECK(identical(decode_v4l2_frame({kV4l2Yuyv, width, height, 0}, tight, "v4l2:cam"), expected));

  // Lines padded to 96 bytes; the last line unpadded.
  const std::size_t pitch = 96;
  std::string padded(pitch * (height - 1) + 2 * width, '\x7f');
  for (int row = 0; row < height; ++row) std::memcpy(padded.data() + pitch * row, packed.ptr(row), 2 * width);
  CHECK(identical(decode_v4l2_frame({kV4l2Yuyv, width, height, pitch}, padded, "v4l2:cam"), expected));

  CHECK_THROWS_WITH(
      decode_v4l2_frame({kV4l2Yuyv, width, height, pitch}, padded.substr(0, padded.size() - 1), "v4l2:cam"),
      Catch::StartsWith("v4l2:cam: short YUYV frame"));
}

TEST_CASE("V4L2 exposure times come from monotonic driver timestamps", "[camera][v4l2]") {
  v4l2_buffer buffer{};
  buffer.timestamp.tv_sec = 1234;
  buffer.timestamp.tv_usec = 500000;
  const auto stamp = steady_clock::time_point(std::chrono::duration_cast<steady_clock::duration>(
      std::chrono::seconds(1234) + std::chrono::microseconds(500000)));
  const std::chrono::nanoseconds interval(33'333'333);

  buffer.flags = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_SOE;
  CHECK(exposure_start(buffer, interval) == stamp);
  buffer.flags = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_EOF;  // end of frame: one interval on
  CHECK(exposure_start(buffer, interval) == stamp - std::chrono::duration_cast<steady_clock::duration>(interval));
  buffer.flags = V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN;
  CHECK_FALSE(exposure_start(buffer, interval));
  buffer.flags = V4L2_BUF_FLAG_TIMESTAMP_COPY;
  CHECK_FALSE(exposure_start(buffer, interval));

  // The driver's clock is the one steady_clock reads: a frame stamped now is not in the future or the past.
  timespec now{};
  clock_gettime(CLOCK_MONOTONIC, &now);
  buffer.flags = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_SOE;
  buffer.timestamp.tv_sec = now.tv_sec;
  buffer.timestamp.tv_usec = now.tv_nsec / 1000;
  const auto exposed = exposure_start(buffer, interval);
  REQUIRE(exposed);
  CHECK(std::chrono::abs(steady_clock::now() - *exposed) < std::chrono::seconds(1));
}

TEST_CASE("frames queued before the request are told from fresh ones", "[camera][v4l2]") {
  const auto requested = steady_clock::now();
  const std::chrono::nanoseconds interval(33'333'333);
  const auto instant = std::chrono::microseconds(200);
  const auto waited = std::chrono::milliseconds(25);
  // By timestamp, whatever the wait.
  CHECK_FALSE(exposed_after_request(requested - std::chrono::milliseconds(5), requested, waited, interval));
  CHECK(exposed_after_request(requested + std::chrono::milliseconds(5), requested, instant, interval));
  CHECK(exposed_after_request(requested, requested, instant, interval));
  // Without one: a dequeue that returned at once had a queued frame; one that waited got a new one.
  CHECK_FALSE(exposed_after_request(std::nullopt, requested, instant, interval));
  CHECK(exposed_after_request(std::nullopt, requested, waited, interval));
}

TEST_CASE("V4L2 devices that are not cameras give a clear error", "[camera][v4l2][badarg]") {
  const layerscan::testing::TempFolder folder;
  const auto file = folder.path() / "video0";
  layerscan::write_file_atomically(file, "not a device");
  CHECK_THROWS_WITH(open_camera("v4l2:" + file.string(), CameraOptions{}),
                    Catch::Contains("v4l2:" + file.string() + ": cannot open the device with V4L2") &&
                        Catch::Contains("VIDIOC_QUERYCAP"));
  CHECK_THROWS_WITH(open_v4l2_camera("/dev/null", CameraOptions{}), Catch::StartsWith("v4l2:/dev/null: cannot open"));
  CHECK_THROWS_WITH(open_v4l2_camera(folder.path().string(), CameraOptions{}),
                    Catch::StartsWith("v4l2:" + folder.path().string() + ": cannot open"));
}

TEST_CASE("a V4L2 stream's buffers become snapshots with the driver's exposure times", "[camera][v4l2][stream]") {
  const V4l2Format format{kV4l2Mjpeg, 64, 48, 0};
  const auto jpeg = [](int grey) {
    std::vector<std::uint8_t> encoded;
    REQUIRE(cv::imencode(".jpg", cv::Mat(48, 64, CV_8UC3, cv::Scalar::all(grey)), encoded));
    return std::string(encoded.begin(), encoded.end());
  };
  const steady_clock::time_point started{std::chrono::seconds(500)};
  const std::chrono::nanoseconds interval(33'333'333);
  const auto ms = [](int n) { return std::chrono::milliseconds(n); };
  std::vector<V4l2StreamFrame> frames;
  frames.push_back({jpeg(10), started - ms(20), started + ms(5), 7});  // queued before the stream: dropped
  frames.push_back({jpeg(40), started + ms(13), started + ms(40), 8});
  frames.push_back({jpeg(80).substr(0, 300), started + ms(46), started + ms(75), 9});  // damaged: dropped
  frames.push_back({jpeg(120), std::nullopt, started + ms(110), 10});       // no driver time: a frame interval before
  frames.push_back({jpeg(160), started + ms(146), started + ms(170), 13});  // the driver dropped 11 and 12
  std::uint64_t sequence = 4;
  const V4l2StreamResult result =
      v4l2_stream_snapshots(frames, format, started, interval, "v4l2:/dev/video9", sequence);
  REQUIRE(result.frames.size() == 3);
  CHECK(result.before_start == 1);
  CHECK(result.damaged == 1);
  CHECK(result.driver_dropped == 2);
  CHECK(result.frames[0].exposed_at == started + ms(13));
  CHECK(result.frames[1].exposed_at ==
        started + ms(110) - std::chrono::duration_cast<steady_clock::duration>(interval));
  CHECK(result.frames[2].exposed_at == started + ms(146));
  int grey = 40;
  for (const Snapshot& frame : result.frames) {
    CHECK(std::abs(frame.image.at<cv::Vec3b>(10, 10)[0] - grey) <= 2);
    CHECK(frame.origin == "v4l2:/dev/video9");
    grey += grey == 40 ? 80 : 40;
  }
  CHECK(result.frames[0].captured_at == started + ms(40));
  CHECK(result.frames[0].sequence == 5);
  CHECK(result.frames[2].sequence == 7);
  CHECK(sequence == 7);
}

TEST_CASE("a V4L2 exposure is known only when the driver's is fixed", "[camera][v4l2]") {
  CHECK(v4l2_exposure_s(V4L2_EXPOSURE_MANUAL, 333) == Approx(0.0333));
  CHECK(v4l2_exposure_s(V4L2_EXPOSURE_SHUTTER_PRIORITY, 100) == Approx(0.010));
  CHECK(v4l2_exposure_s(V4L2_EXPOSURE_AUTO, 333) == 0.0);
  CHECK(v4l2_exposure_s(V4L2_EXPOSURE_APERTURE_PRIORITY, 333) == 0.0);
  CHECK(v4l2_exposure_s(std::nullopt, 333) == 0.0);
  CHECK(v4l2_exposure_s(V4L2_EXPOSURE_MANUAL, std::nullopt) == 0.0);
}
