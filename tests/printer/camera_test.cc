#include <catch2/catch.hpp>

#include <httplib.h>

#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <thread>

#include "layerscan/common/error.h"
#include "layerscan/printer/camera.h"
#include "layerscan/sim/snapshot_server.h"
#include "temp_folder.h"

using layerscan::CameraError;
using layerscan::printer::CameraOptions;
using layerscan::printer::open_camera;

namespace {

cv::Mat numbered_frame(int number, cv::Size size = {640, 480}) {
  cv::Mat frame(size, CV_8UC3, cv::Scalar(0, 0, 0));
  cv::putText(frame, std::to_string(number), {50, 200}, cv::FONT_HERSHEY_SIMPLEX, 4.0, cv::Scalar(255, 255, 255), 8);
  frame.at<cv::Vec3b>(0, 0) = cv::Vec3b(static_cast<std::uint8_t>(number), 0, 0);
  return frame;
}

}  // namespace

TEST_CASE("a folder camera takes the frames in natural order and says when they run out", "[camera]") {
  layerscan::testing::TempFolder folder;
  for (const int number : {10, 2, 1}) {
    REQUIRE(cv::imwrite((folder / ("snap" + std::to_string(number) + ".png")).string(), numbered_frame(number)));
  }
  auto camera = open_camera("folder:" + folder.path().string(), CameraOptions{});
  CHECK(camera->describe() == "folder:" + folder.path().string());
  for (const int expected : {1, 2, 10}) {
    const auto snapshot = camera->capture();
    CHECK(snapshot.image.at<cv::Vec3b>(0, 0)[0] == expected);
    CHECK_THAT(snapshot.origin, Catch::EndsWith("snap" + std::to_string(expected) + ".png"));
  }
  CHECK_THROWS_WITH(camera->capture(), Catch::Contains("no more frames (all 3 used)"));

  REQUIRE(cv::imwrite((folder / "snap20.png").string(), numbered_frame(20, {320, 240})));
  auto sized = open_camera("folder:" + folder.path().string(), CameraOptions{});
  for (int i = 0; i < 3; ++i) sized->capture();
  CHECK_THROWS_WITH(sized->capture(), Catch::Contains("snap20.png: frame is 320x240, the profile expects 640x480"));

  CHECK_THROWS_AS(open_camera("folder:/nonexistent/frames", CameraOptions{}), CameraError);
}

TEST_CASE("an HTTP snapshot camera fetches fresh frames from a snapshot server", "[camera][http]") {
  int rendered = 0;
  auto virtual_camera = open_camera("virtual", CameraOptions{}, [&] { return numbered_frame(++rendered); });
  layerscan::sim::SnapshotServer server(*virtual_camera);
  auto camera = open_camera(server.snapshot_url(), CameraOptions{});
  for (int expected = 1; expected <= 3; ++expected) {
    const auto snapshot = camera->capture();
    REQUIRE(snapshot.image.size() == cv::Size(640, 480));
    // JPEG round trip: the marker pixel is close, not exact.
    CHECK(std::abs(snapshot.image.at<cv::Vec3b>(0, 0)[0] - expected) <= 8);
    CHECK(snapshot.sequence == static_cast<std::uint64_t>(expected));
  }
  CHECK(server.served() == 3);
  CHECK(rendered == 3);  // one render per request: no cached frame is served

  const std::string base = "http://127.0.0.1:" + std::to_string(server.port());
  CHECK_THROWS_WITH(open_camera(base + "/?action=other", CameraOptions{})->capture(),
                    Catch::Contains("HTTP 404 instead of a snapshot"));
  // A stream URL opens the stream camera (mjpeg_stream_test.cc), which this server does not serve.
  CHECK_THROWS_WITH(open_camera(base + "/?action=stream", CameraOptions{})->capture(),
                    Catch::Contains("HTTP 404 instead of an MJPEG stream"));
}

TEST_CASE("HTTP camera errors name the URL", "[camera][http][badarg]") {
  httplib::Server not_a_camera;
  not_a_camera.Get("/", [](const httplib::Request&, httplib::Response& response) {
    response.set_content("<html>hello</html>", "text/html");
  });
  const int port = not_a_camera.bind_to_any_port("127.0.0.1");
  std::thread thread([&] { not_a_camera.listen_after_bind(); });
  const std::string url = "http://127.0.0.1:" + std::to_string(port) + "/?action=snapshot";
  CHECK_THROWS_WITH(open_camera(url, CameraOptions{})->capture(),
                    Catch::Contains(url) && Catch::Contains("not an image"));
  not_a_camera.stop();
  thread.join();

  CameraOptions quick;
  quick.timeout = std::chrono::milliseconds(300);
  CHECK_THROWS_WITH(open_camera(url, quick)->capture(), Catch::Contains(url) && Catch::Contains("no response"));
  CHECK_THROWS_AS(open_camera("https://camera.local/snap", quick), CameraError);
}

TEST_CASE("a V4L2 device that is absent gives a clear error", "[camera][v4l2][badarg]") {
  CHECK_THROWS_WITH(open_camera("v4l2:/dev/video-absent-42", CameraOptions{}),
                    Catch::Contains("v4l2:/dev/video-absent-42: no such device"));
  // A path that exists but is no capture device.
  CHECK_THROWS_WITH(open_camera("v4l2:/dev/null", CameraOptions{}), Catch::Contains("v4l2:/dev/null: cannot open"));
}

TEST_CASE("camera specs are checked", "[camera][badarg]") {
  CHECK_THROWS_WITH(open_camera("webcam", CameraOptions{}), Catch::Contains("unknown camera \"webcam\""));
  CHECK_THROWS_WITH(open_camera("virtual", CameraOptions{}),
                    Catch::Contains("only available with the virtual printer"));
  CameraOptions bad;
  bad.width_px = 0;
  CHECK_THROWS_AS(open_camera("virtual", bad, [] { return cv::Mat(); }), CameraError);
  auto empty = open_camera("virtual", CameraOptions{}, [] { return cv::Mat(); });
  CHECK_THROWS_WITH(empty->capture(), Catch::Contains("produced no frame"));
}

// Issue 15, cases 7 and 12: a folder camera's frame is sized from its header before decoding, and a JPEG whose
// data is corrupt is refused naming the file (libjpeg only warned on stderr).
TEST_CASE("a folder camera refuses oversize and corrupt frames by name, before using them", "[camera][badarg]") {
  layerscan::testing::TempFolder folder;
  cv::Mat noise(480, 640, CV_8UC3);
  cv::randu(noise, cv::Scalar::all(0), cv::Scalar::all(255));
  std::vector<std::uint8_t> encoded;
  REQUIRE(cv::imencode(".jpg", noise, encoded));
  std::string jpeg(encoded.begin(), encoded.end());
  const std::size_t scan = jpeg.find("\xFF\xDA");
  REQUIRE(scan != std::string::npos);
  jpeg.erase(scan + 2000, 20000);  // data missing, end marker kept
  {
    std::ofstream out((folder / "a_corrupt.jpg").string(), std::ios::binary);
    out << jpeg;
  }
  // Bigger than the profile's camera, with junk for pixels: only its header can tell.
  {
    std::ofstream out((folder / "b_wrong_size.png").string(), std::ios::binary);
    const std::string ihdr_crc_covered =
        std::string("IHDR") + std::string("\x00\x00\x05\x00\x00\x00\x03\xC0\x08\x02\x00\x00\x00", 13);
    out << std::string("\x89PNG\r\n\x1a\n\x00\x00\x00\x0D", 12) << ihdr_crc_covered
        << std::string("\x00\x00\x00\x00", 4)
        << std::string("\x00\x00\x00\x04IDATjunk\x00\x00\x00\x00\x00\x00\x00\x00IEND\xAE\x42\x60\x82", 28);
  }
  auto camera = open_camera("folder:" + folder.path().string(), CameraOptions{});
  CHECK_THROWS_WITH(camera->capture(), Catch::Contains("a_corrupt.jpg: corrupt JPEG data"));
  CHECK_THROWS_WITH(camera->capture(),
                    Catch::Contains("b_wrong_size.png: frame is 1280x960, the profile expects 640x480"));
}
