// The MJPEG stream camera (printer/mjpeg_stream.h) against a local server that writes ustreamer's and
// mjpg-streamer's bytes exactly (HTTP/1.0, a multipart body ended by closing the connection; httplib::Server would
// chunk the body, which neither server does), with real JPEG frames and the servers' X-Timestamp headers.
#include "layerscan/printer/mjpeg_stream.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <catch2/catch.hpp>
#include <cstdio>
#include <functional>
#include <mutex>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <thread>

#include "layerscan/common/error.h"

using namespace layerscan::printer;
using layerscan::CameraError;
using std::chrono::milliseconds;
using Clock = std::chrono::steady_clock;

namespace {

// One accepted connection: the request line, and a writer that says whether the client still listens.
struct Connection {
  std::string request_line;
  std::function<bool(std::string_view)> write;
};

// A TCP server on 127.0.0.1 that hands each connection to `respond` on a thread of its own and closes it when
// `respond` returns.
class RawHttpServer {
 public:
  explicit RawHttpServer(std::function<void(Connection&)> respond) : respond_(std::move(respond)) {
    listener_ = ::socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in address{};
    address.sin_family = AF_INET;
    address.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    REQUIRE(::bind(listener_, reinterpret_cast<sockaddr*>(&address), sizeof address) == 0);
    socklen_t length = sizeof address;
    REQUIRE(::getsockname(listener_, reinterpret_cast<sockaddr*>(&address), &length) == 0);
    port_ = ntohs(address.sin_port);
    REQUIRE(::listen(listener_, 8) == 0);
    acceptor_ = std::thread([this] { accept_loop(); });
  }

  ~RawHttpServer() {
    stopping_ = true;
    acceptor_.join();
    for (std::thread& thread : handlers_) thread.join();
    ::close(listener_);
  }

  std::string url(const std::string& path) const { return "http://127.0.0.1:" + std::to_string(port_) + path; }
  const std::atomic<bool>& stopping() const { return stopping_; }
  std::vector<std::string> requests() {
    std::lock_guard lock(mutex_);
    return requests_;
  }

 private:
  void accept_loop() {
    while (!stopping_) {
      pollfd wait{listener_, POLLIN, 0};
      if (::poll(&wait, 1, 20) <= 0) continue;
      const int client = ::accept(listener_, nullptr, nullptr);
      if (client < 0) continue;
      handlers_.emplace_back([this, client] { handle(client); });
    }
  }

  void handle(int client) {
    std::string request;
    char chunk[1024];
    while (request.find("\r\n\r\n") == std::string::npos) {
      const ssize_t got = ::recv(client, chunk, sizeof chunk, 0);
      if (got <= 0) break;
      request.append(chunk, static_cast<std::size_t>(got));
    }
    Connection connection;
    connection.request_line = request.substr(0, request.find("\r\n"));
    {
      std::lock_guard lock(mutex_);
      requests_.push_back(connection.request_line);
    }
    connection.write = [client](std::string_view bytes) {
      while (!bytes.empty()) {
        const ssize_t sent = ::send(client, bytes.data(), bytes.size(), MSG_NOSIGNAL);
        if (sent <= 0) return false;
        bytes.remove_prefix(static_cast<std::size_t>(sent));
      }
      return true;
    };
    respond_(connection);
    ::shutdown(client, SHUT_RDWR);
    ::close(client);
  }

  std::function<void(Connection&)> respond_;
  int listener_ = -1;
  int port_ = 0;
  std::atomic<bool> stopping_{false};
  std::thread acceptor_;
  std::vector<std::thread> handlers_;
  std::mutex mutex_;
  std::vector<std::string> requests_;
};

// A real JPEG whose top-left 16x16 block has the grey level 20 * number (survives the JPEG round trip).
std::string numbered_jpeg(int number, cv::Size size = {640, 480}) {
  cv::Mat frame(size, CV_8UC3, cv::Scalar(0, 0, 0));
  cv::rectangle(frame, {0, 0, 16, 16}, cv::Scalar::all(20 * number), cv::FILLED);
  cv::putText(frame, std::to_string(number), {50, 200}, cv::FONT_HERSHEY_SIMPLEX, 4.0, cv::Scalar(255, 255, 255), 8);
  std::vector<std::uint8_t> encoded;
  REQUIRE(cv::imencode(".jpg", frame, encoded));
  return std::string(encoded.begin(), encoded.end());
}

int frame_number(const cv::Mat& image) {
  return static_cast<int>(std::lround(cv::mean(image(cv::Rect(2, 2, 12, 12)))[0] / 20.0));
}

// ustreamer, src/ustreamer/http/server.c, _http_callback_stream_write() without extra_headers (need_initial, then
// per frame). The Set-Cookie value is the client's key and id.
const std::string kUstreamerHead =
    "HTTP/1.0 200 OK\r\n"
    "Cache-Control: no-store, no-cache, must-revalidate, proxy-revalidate, pre-check=0, post-check=0, max-age=0\r\n"
    "Pragma: no-cache\r\n"
    "Expires: Mon, 3 Jan 2000 12:34:56 GMT\r\n"
    "Set-Cookie: stream_client=0/5f1e2d3c4b5a6978; path=/; max-age=30\r\n"
    "Content-Type: multipart/x-mixed-replace;boundary=boundarydonotcross\r\n"
    "\r\n"
    "--boundarydonotcross\r\n";

// us_get_now_real(): CLOCK_REALTIME rounded to whole milliseconds, printed "%.06Lf".
std::string ustreamer_part(const std::string& jpeg, std::chrono::milliseconds real_time) {
  char stamp[64];
  std::snprintf(stamp, sizeof stamp, "%lld.%03lld000", static_cast<long long>(real_time.count() / 1000),
                static_cast<long long>(real_time.count() % 1000));
  return "Content-Type: image/jpeg\r\nContent-Length: " + std::to_string(jpeg.size()) + "\r\nX-Timestamp: " + stamp +
         "\r\n\r\n" + jpeg + "\r\n--boundarydonotcross\r\n";
}

// mjpg-streamer, plugins/output_http/httpd.c, send_stream() with STD_HEADER from httpd.h.
const std::string kMjpgStreamerHead =
    "HTTP/1.0 200 OK\r\n"
    "Access-Control-Allow-Origin: *\r\n"
    "Connection: close\r\n"
    "Server: MJPG-Streamer/0.2\r\n"
    "Cache-Control: no-store, no-cache, must-revalidate, pre-check=0, post-check=0, max-age=0\r\n"
    "Pragma: no-cache\r\n"
    "Expires: Mon, 3 Jan 2000 12:34:56 GMT\r\n"
    "Content-Type: multipart/x-mixed-replace;boundary=boundarydonotcross\r\n"
    "\r\n"
    "--boundarydonotcross\r\n";

// "X-Timestamp: %d.%06d" of the frame's struct timeval (the v4l2_buffer's).
std::string mjpg_streamer_part(const std::string& jpeg, std::chrono::microseconds timestamp) {
  char stamp[64];
  std::snprintf(stamp, sizeof stamp, "%d.%06d", static_cast<int>(timestamp.count() / 1'000'000),
                static_cast<int>(timestamp.count() % 1'000'000));
  return "Content-Type: image/jpeg\r\nContent-Length: " + std::to_string(jpeg.size()) + "\r\nX-Timestamp: " + stamp +
         "\r\n\r\n" + jpeg + "\r\n--boundarydonotcross\r\n";
}

// A camera server without time stamps: the same framing, Content-Type and Content-Length only.
std::string plain_part(const std::string& jpeg) {
  return "Content-Type: image/jpeg\r\nContent-Length: " + std::to_string(jpeg.size()) + "\r\n\r\n" + jpeg +
         "\r\n--boundarydonotcross\r\n";
}

// us_get_now_real() rounds to the nearest millisecond.
std::chrono::milliseconds real_time_now_ms() {
  return std::chrono::round<milliseconds>(std::chrono::system_clock::now().time_since_epoch());
}

// Delays of each frame's delivery after its time stamp: jitter a client that timed frames by arrival would show.
constexpr int kJitterMs[] = {0, 12, 3, 18, 7, 0, 15, 5};

// Sleeps in steps until `until` or the server stops.
void sleep_until(Clock::time_point until, const std::atomic<bool>& stopping) {
  while (!stopping && Clock::now() < until)
    std::this_thread::sleep_for(std::min<Clock::duration>(milliseconds(5), until - Clock::now()));
}

CameraOptions stream_options(milliseconds latency) {
  CameraOptions options;
  options.stream_latency = latency;
  options.timeout = milliseconds(1000);
  return options;
}

std::vector<Snapshot> stream_for(Camera& camera, milliseconds duration) {
  camera.start_stream();
  std::this_thread::sleep_for(duration);
  return camera.stop_stream();
}

}  // namespace

TEST_CASE("stream URLs are told from snapshot URLs", "[camera][stream]") {
  CHECK(is_mjpeg_stream_url("http://octopi.local:8080/?action=stream"));
  CHECK(is_mjpeg_stream_url("http://10.0.0.5/webcam/?action=stream&foo=1"));
  CHECK(is_mjpeg_stream_url("http://10.0.0.5/webcam/?foo=1&action=stream"));
  CHECK(is_mjpeg_stream_url("http://pikvm:8080/stream"));
  CHECK(is_mjpeg_stream_url("http://pikvm:8080/stream?extra_headers=1"));
  CHECK_FALSE(is_mjpeg_stream_url("http://octopi.local:8080/?action=snapshot"));
  CHECK_FALSE(is_mjpeg_stream_url("http://pikvm:8080/snapshot"));
  CHECK_FALSE(is_mjpeg_stream_url("http://stream/"));  // a host named stream
  CHECK_FALSE(is_mjpeg_stream_url("http://cam/?action=streamer"));
  CHECK_FALSE(is_mjpeg_stream_url("http://cam/livestream"));
}

TEST_CASE("multipart boundaries and server times parse as the servers write them", "[camera][stream]") {
  CHECK(multipart_boundary("multipart/x-mixed-replace;boundary=boundarydonotcross") == "boundarydonotcross");
  CHECK(multipart_boundary("Multipart/X-Mixed-Replace; boundary=\"--myboundary\"") == "myboundary");
  CHECK(multipart_boundary("multipart/x-mixed-replace; charset=x; boundary=b1") == "b1");
  CHECK_FALSE(multipart_boundary("image/jpeg"));
  CHECK_FALSE(multipart_boundary("multipart/x-mixed-replace"));
  CHECK_FALSE(multipart_boundary("multipart/x-mixed-replace;boundary="));

  CHECK(parse_server_time("1766360526.123000") == std::chrono::microseconds(1766360526123000LL));  // ustreamer
  CHECK(parse_server_time("85.000042") == std::chrono::microseconds(85000042));                    // mjpg-streamer
  CHECK(parse_server_time(" 12.5 ") == std::chrono::microseconds(12500000));
  CHECK(parse_server_time("12") == std::chrono::microseconds(12000000));
  for (const char* bad : {"", ".5", "-1.0", "1e9", "12.1234567", "12.a", "nan"}) {
    INFO(bad);
    CHECK_FALSE(parse_server_time(bad));
  }
}

TEST_CASE("the multipart reader splits both servers' streams fed a byte at a time", "[camera][stream]") {
  const std::string a = numbered_jpeg(1, {64, 48});
  const std::string b = numbered_jpeg(2, {64, 48});
  // mjpg-streamer's body after the HTTP head, then ustreamer's with ?extra_headers=1 (Grab-Begin-Time preferred).
  const std::string body =
      "--boundarydonotcross\r\n" + mjpg_streamer_part(a, std::chrono::microseconds(85000042)) +
      "Content-Type: image/jpeg\r\nContent-Length: " + std::to_string(b.size()) +
      "\r\nX-Timestamp: 1766360526.123000\r\nX-UStreamer-Online: false\r\nX-UStreamer-Dropped: 0\r\n"
      "X-UStreamer-Grab-Begin-Time: 5123.456000\r\nX-UStreamer-Grab-End-Time: 5123.470000\r\n\r\n" +
      b + "\r\n--boundarydonotcross\r\n";
  MultipartReader reader("boundarydonotcross", "http://cam/stream");
  std::vector<MjpegPart> parts;
  const auto start = Clock::now();
  for (std::size_t i = 0; i < body.size(); ++i) reader.feed(body.substr(i, 1), start + milliseconds(i), parts);
  REQUIRE(parts.size() == 2);
  CHECK(parts[0].body == a);
  CHECK(parts[0].content_type == "image/jpeg");
  CHECK(parts[0].server_time == std::chrono::microseconds(85000042));
  CHECK_FALSE(parts[0].offline);
  CHECK(parts[1].body == b);
  CHECK(parts[1].server_time == std::chrono::microseconds(5123456000LL));
  CHECK(parts[1].offline);
  // Arrival: the byte that completed the header block.
  const std::size_t first_headers_end = body.find("\r\n\r\n") + 3;
  CHECK(parts[0].arrived_at == start + milliseconds(first_headers_end));
  CHECK(reader.damaged_parts() == 0);
}

TEST_CASE("the multipart reader handles parts without length, damaged parts and oversized parts",
          "[camera][stream][badarg]") {
  const std::string a = numbered_jpeg(1, {64, 48});
  // ustreamer's advance_headers mode: no Content-Length; the body ends at the next delimiter.
  {
    MultipartReader reader("boundarydonotcross", "http://cam/stream");
    std::vector<MjpegPart> parts;
    reader.feed("--boundarydonotcross\r\nContent-Type: image/jpeg\r\nX-Timestamp: 1.000000\r\n\r\n" + a +
                    "\r\n--boundarydonotcross\r\nContent-Type: image/jpeg\r\nX-Timestamp: 2.000000\r\n\r\n" + a,
                Clock::now(), parts);
    REQUIRE(parts.size() == 1);
    CHECK(parts[0].body == a);
    reader.feed("\r\n--boundarydonotcross\r\n", Clock::now(), parts);
    REQUIRE(parts.size() == 2);
    CHECK(parts[1].server_time == std::chrono::seconds(2));
  }
  // A Content-Length shorter than the body: junk before the boundary, the part dropped, the next one read.
  {
    MultipartReader reader("boundarydonotcross", "http://cam/stream");
    std::vector<MjpegPart> parts;
    reader.feed(
        "--boundarydonotcross\r\nContent-Length: 10\r\n\r\n" + a + "\r\n--boundarydonotcross\r\n" + plain_part(a),
        Clock::now(), parts);
    REQUIRE(parts.size() == 1);
    CHECK(parts[0].body == a);
    CHECK(reader.damaged_parts() == 1);
  }
  MultipartReader reader("boundarydonotcross", "http://cam/?action=stream");
  std::vector<MjpegPart> parts;
  CHECK_THROWS_WITH(reader.feed("--boundarydonotcross\r\nContent-Length: 9000000\r\n\r\n", Clock::now(), parts),
                    Catch::StartsWith("http://cam/?action=stream: a part of 9000000 bytes, over the cap of 8 MiB"));
  MultipartReader no_length("b", "http://cam/stream", 1000);
  CHECK_THROWS_WITH(no_length.feed("--b\r\n\r\n" + std::string(1001, 'x'), Clock::now(), parts),
                    Catch::Contains("runs over the cap"));
  MultipartReader bad_length("b", "http://cam/stream");
  CHECK_THROWS_WITH(bad_length.feed("--b\r\nContent-Length: -5\r\n\r\n", Clock::now(), parts),
                    Catch::Contains("Content-Length \"-5\" is not a size"));
  MultipartReader headers("b", "http://cam/stream");
  CHECK_THROWS_WITH(headers.feed("--b\r\n" + std::string(20000, 'h'), Clock::now(), parts),
                    Catch::Contains("header block is over 16 KiB"));
  MultipartReader html("b", "http://cam/stream", 1000);
  CHECK_THROWS_WITH(html.feed(std::string(20000, '<'), Clock::now(), parts), Catch::Contains("no boundary \"--b\""));
  CHECK(parts.empty());
}

TEST_CASE("server times map to the host clock by the least-delayed frame", "[camera][stream]") {
  const Clock::time_point base{std::chrono::seconds(1000)};
  const std::chrono::microseconds server_base(1766360526000000LL);  // real time, unrelated to steady time
  // Frames stamped 33 ms apart, arriving 5, 20 and 9 ms after their stamps' host time.
  std::vector<StreamFrameTime> frames;
  for (const auto& [index, delay_ms] : std::vector<std::pair<int, int>>{{0, 5}, {1, 20}, {2, 9}}) {
    frames.push_back({base + milliseconds(33 * index + delay_ms), server_base + milliseconds(33 * index)});
  }
  frames.push_back({base + milliseconds(200), std::nullopt});  // no stamp: its arrival
  const auto starts = stream_exposure_starts(frames, milliseconds(30), milliseconds(10));
  REQUIRE(starts.size() == 4);
  CHECK(starts[0] == base + milliseconds(5 - 40));
  CHECK(starts[1] == base + milliseconds(33 + 5 - 40));
  CHECK(starts[2] == base + milliseconds(66 + 5 - 40));
  CHECK(starts[3] == base + milliseconds(200 - 40));

  CHECK(median_frame_rate_hz({base, base + milliseconds(40), base + milliseconds(80), base + milliseconds(200)}) ==
        Approx(25.0));
  CHECK(median_frame_rate_hz({base}) == 0.0);
  CHECK(median_frame_rate_hz({base, base}) == 0.0);
}

TEST_CASE("open_camera opens stream URLs as streaming cameras and snapshot URLs as snapshots", "[camera][stream]") {
  for (const char* stream : {"http://127.0.0.1:9/?action=stream", "http://127.0.0.1:9/stream"}) {
    auto camera = open_camera(stream, CameraOptions{});
    CHECK(camera->streams());
    CHECK(camera->describe() == stream);
  }
  for (const char* snapshot : {"http://127.0.0.1:9/?action=snapshot", "http://127.0.0.1:9/snapshot"}) {
    CHECK_FALSE(open_camera(snapshot, CameraOptions{})->streams());
  }
  CameraOptions bad;
  bad.stream_latency = milliseconds(-1);
  CHECK_THROWS_WITH(open_camera("http://127.0.0.1:9/stream", bad), Catch::Contains("stream_latency_ms"));
}

TEST_CASE("a ustreamer stream: every frame, in order, exposure times from its X-Timestamp", "[camera][stream]") {
  // ustreamer stamps a part with the real time it writes it; here each part is written a jitter after its stamp.
  std::mutex mutex;
  std::vector<Clock::time_point> stamped_at;  // host steady time of each stamp
  RawHttpServer server([&](Connection& connection) {
    if (!connection.write(kUstreamerHead)) return;
    auto next = Clock::now() + milliseconds(80);
    for (int number = 1; number <= 8 && !server.stopping(); ++number, next += milliseconds(40)) {
      sleep_until(next, server.stopping());
      const auto stamp = real_time_now_ms();
      {
        std::lock_guard lock(mutex);
        stamped_at.push_back(Clock::now());
      }
      const std::string part = ustreamer_part(numbered_jpeg(number), stamp);
      std::this_thread::sleep_for(milliseconds(kJitterMs[number - 1]));
      if (!connection.write(part)) return;
    }
    sleep_until(Clock::now() + std::chrono::seconds(2), server.stopping());
  });
  auto camera = open_camera(server.url("/stream"), stream_options(milliseconds(0)));
  REQUIRE(camera->streams());
  const std::vector<Snapshot> frames = stream_for(*camera, milliseconds(600));
  REQUIRE(frames.size() == 8);
  std::lock_guard lock(mutex);
  for (std::size_t i = 0; i < frames.size(); ++i) {
    INFO("frame " << i);
    CHECK(frame_number(frames[i].image) == static_cast<int>(i) + 1);
    CHECK(frames[i].sequence == i + 1);
    CHECK(frames[i].origin == server.url("/stream"));
    // The server's stamps, not the jittered arrivals: the spacing of the stamps (whole ms) within 1.5 ms.
    const auto mapped = frames[i].exposed_at - frames[0].exposed_at;
    const auto stamped = stamped_at[i] - stamped_at[0];
    CHECK(std::chrono::abs(mapped - stamped) < std::chrono::microseconds(1500));
    CHECK(std::chrono::abs(frames[i].exposed_at - stamped_at[i]) < milliseconds(6));
    CHECK(frames[i].captured_at >= frames[i].exposed_at);
  }
  CHECK(camera->frame_rate_hz() == Approx(25.0).margin(1.0));
  CHECK(camera->exposure_s() == 0.0);
}

TEST_CASE("an mjpg-streamer stream: exposure times from the driver's time stamps of another clock",
          "[camera][stream]") {
  // mjpg-streamer's X-Timestamp is the v4l2_buffer's (CLOCK_MONOTONIC of the camera's host, here 1000 s ahead);
  // a frame leaves 25 ms after its exposure began, plus jitter.
  const auto other_host = std::chrono::seconds(1000);
  std::mutex mutex;
  std::vector<Clock::time_point> exposed;  // true exposure starts, host steady clock
  std::vector<std::chrono::microseconds> stamps;
  RawHttpServer server([&](Connection& connection) {
    if (!connection.write(kMjpgStreamerHead)) return;
    auto next = Clock::now() + milliseconds(100);
    for (int number = 1; number <= 8 && !server.stopping(); ++number, next += milliseconds(33)) {
      sleep_until(next + milliseconds(25 + kJitterMs[number - 1]), server.stopping());
      const auto stamp = std::chrono::duration_cast<std::chrono::microseconds>(next.time_since_epoch() + other_host);
      {
        std::lock_guard lock(mutex);
        exposed.push_back(next);
        stamps.push_back(stamp);
      }
      if (!connection.write(mjpg_streamer_part(numbered_jpeg(number), stamp))) return;
    }
    sleep_until(Clock::now() + std::chrono::seconds(2), server.stopping());
  });
  CameraOptions options = stream_options(milliseconds(25));
  options.exposure_ms = 0.0;
  options.frame_rate_hz = 30.0;
  auto camera = open_camera(server.url("/?action=stream"), options);
  const std::vector<Snapshot> frames = stream_for(*camera, milliseconds(600));
  REQUIRE(frames.size() == 8);
  std::lock_guard lock(mutex);
  for (std::size_t i = 0; i < frames.size(); ++i) {
    INFO("frame " << i);
    CHECK(frame_number(frames[i].image) == static_cast<int>(i) + 1);
    // The stamps' spacing exactly (they carry microseconds), the true exposure within a few ms of localhost delay.
    CHECK(frames[i].exposed_at - frames[0].exposed_at == stamps[i] - stamps[0]);
    CHECK(std::chrono::abs(frames[i].exposed_at - exposed[i]) < milliseconds(5));
  }
  CHECK(camera->frame_rate_hz() == 30.0);  // the option wins over the measured rate
}

TEST_CASE("a stream without time stamps: exposure is the arrival less latency and exposure", "[camera][stream]") {
  RawHttpServer server([&](Connection& connection) {
    if (!connection.write(kMjpgStreamerHead)) return;
    auto next = Clock::now() + milliseconds(150);
    for (int number = 1; number <= 5 && !server.stopping(); ++number, next += milliseconds(50)) {
      sleep_until(next, server.stopping());
      if (!connection.write(plain_part(numbered_jpeg(number)))) return;
    }
    sleep_until(Clock::now() + std::chrono::seconds(2), server.stopping());
  });
  CameraOptions options = stream_options(milliseconds(30));
  options.exposure_ms = 10.0;
  auto camera = open_camera(server.url("/?action=stream"), options);
  const std::vector<Snapshot> frames = stream_for(*camera, milliseconds(500));
  REQUIRE(frames.size() == 5);
  for (std::size_t i = 0; i < frames.size(); ++i) {
    CHECK(frame_number(frames[i].image) == static_cast<int>(i) + 1);
    CHECK(frames[i].exposed_at == frames[i].captured_at - milliseconds(40));
  }
  CHECK(camera->exposure_s() == Approx(0.010));
  CHECK(camera->frame_rate_hz() == Approx(20.0).margin(2.0));
}

TEST_CASE("capture() on a stream takes the frame after the one the server held", "[camera][stream]") {
  RawHttpServer server([&](Connection& connection) {
    if (!connection.write(kUstreamerHead)) return;
    for (int number = 1; number <= 3; ++number) {
      if (!connection.write(ustreamer_part(numbered_jpeg(number), real_time_now_ms()))) return;
      std::this_thread::sleep_for(milliseconds(30));
    }
  });
  auto camera = open_camera(server.url("/stream"), CameraOptions{});
  const auto called_at = Clock::now();
  const Snapshot first = camera->capture();
  const Snapshot second = camera->capture();
  CHECK(frame_number(first.image) == 2);
  CHECK(frame_number(second.image) == 2);  // each capture a connection of its own
  CHECK(first.sequence == 1);
  CHECK(second.sequence == 2);
  CHECK(first.captured_at >= called_at);
  CHECK(server.requests().size() == 2);
  CHECK(server.requests()[0] == "GET /stream HTTP/1.1");
}

TEST_CASE("a stream that breaks off keeps its frames and names the URL", "[camera][stream][badarg]") {
  const std::string jpeg_a = numbered_jpeg(1);
  RawHttpServer closes([&](Connection& connection) {  // four frames, then the server goes away
    if (!connection.write(kMjpgStreamerHead)) return;
    std::this_thread::sleep_for(milliseconds(100));
    for (int number = 1; number <= 4; ++number) {
      if (!connection.write(plain_part(numbered_jpeg(number)))) return;
      std::this_thread::sleep_for(milliseconds(20));
    }
  });
  const std::string url = closes.url("/?action=stream");
  auto camera = open_camera(url, stream_options(milliseconds(0)));
  camera->start_stream();
  std::this_thread::sleep_for(milliseconds(400));
  try {
    camera->stop_stream();
    FAIL("the closed stream was not reported");
  } catch (const StreamInterrupted& error) {
    CHECK_THAT(error.what(), Catch::StartsWith(url + ": the server ended the stream after 4 frames"));
    REQUIRE(error.frames().size() == 4);
    for (int i = 0; i < 4; ++i) CHECK(frame_number(error.frames()[i].image) == i + 1);
  }

  RawHttpServer stalls([&](Connection& connection) {  // two frames, then nothing, connection open
    if (!connection.write(kUstreamerHead)) return;
    std::this_thread::sleep_for(milliseconds(100));
    for (int number = 1; number <= 2; ++number) {
      if (!connection.write(ustreamer_part(numbered_jpeg(number), real_time_now_ms()))) return;
    }
    sleep_until(Clock::now() + std::chrono::seconds(3), stalls.stopping());
  });
  CameraOptions quick = stream_options(milliseconds(0));
  quick.timeout = milliseconds(300);
  auto stalled = open_camera(stalls.url("/stream"), quick);
  stalled->start_stream();
  std::this_thread::sleep_for(milliseconds(700));
  try {
    stalled->stop_stream();
    FAIL("the stalled stream was not reported");
  } catch (const StreamInterrupted& error) {
    CHECK_THAT(error.what(), Catch::Contains(stalls.url("/stream")) && Catch::Contains("stalled (nothing for 300 ms)"));
    CHECK(error.frames().size() == 2);
  }
}

TEST_CASE("a stream drops garbage parts, refuses wrong sizes and oversized parts", "[camera][stream][badarg]") {
  const std::string corrupt = [] {
    std::string jpeg = numbered_jpeg(9);
    jpeg.erase(jpeg.find("\xFF\xDA") + 200, 2000);
    return jpeg;
  }();
  RawHttpServer garbage([&](Connection& connection) {
    if (!connection.write(kMjpgStreamerHead)) return;
    std::this_thread::sleep_for(milliseconds(100));
    connection.write(plain_part(numbered_jpeg(1)));
    connection.write(plain_part("<html>camera busy</html>"));  // not an image
    connection.write(plain_part(numbered_jpeg(3)));
    connection.write("Content-Length: 7\r\n\r\n" + numbered_jpeg(4) + "\r\n--boundarydonotcross\r\n");  // bad length
    connection.write(plain_part(corrupt));
    connection.write(plain_part(numbered_jpeg(6)));
    sleep_until(Clock::now() + std::chrono::seconds(2), garbage.stopping());
  });
  auto camera = open_camera(garbage.url("/?action=stream"), stream_options(milliseconds(0)));
  const std::vector<Snapshot> frames = stream_for(*camera, milliseconds(400));
  REQUIRE(frames.size() == 3);
  CHECK(frame_number(frames[0].image) == 1);
  CHECK(frame_number(frames[1].image) == 3);
  CHECK(frame_number(frames[2].image) == 6);

  RawHttpServer small([&](Connection& connection) {
    if (!connection.write(kUstreamerHead)) return;
    std::this_thread::sleep_for(milliseconds(100));
    connection.write(ustreamer_part(numbered_jpeg(1), real_time_now_ms()));
    connection.write(ustreamer_part(numbered_jpeg(2, {320, 240}), real_time_now_ms()));
    sleep_until(Clock::now() + std::chrono::seconds(2), small.stopping());
  });
  auto sized = open_camera(small.url("/stream"), stream_options(milliseconds(0)));
  sized->start_stream();
  std::this_thread::sleep_for(milliseconds(300));
  try {
    sized->stop_stream();
    FAIL("the wrong size was not reported");
  } catch (const StreamInterrupted& error) {
    CHECK_THAT(error.what(), Catch::Contains(small.url("/stream") + ": frame is 320x240, the profile expects 640x480"));
    CHECK(error.frames().size() == 1);
  }

  RawHttpServer huge([&](Connection& connection) {
    if (!connection.write(kUstreamerHead)) return;
    std::this_thread::sleep_for(milliseconds(100));
    connection.write(ustreamer_part(numbered_jpeg(1), real_time_now_ms()));
    connection.write("Content-Type: image/jpeg\r\nContent-Length: 9000000\r\n\r\n");
    connection.write(std::string(1 << 20, 'x'));
    sleep_until(Clock::now() + std::chrono::seconds(2), huge.stopping());
  });
  auto capped = open_camera(huge.url("/stream"), stream_options(milliseconds(0)));
  capped->start_stream();
  std::this_thread::sleep_for(milliseconds(300));
  CHECK_THROWS_WITH(capped->stop_stream(), Catch::Contains("over the cap of 8 MiB after 1 frames"));
}

TEST_CASE("stream cameras that cannot start say why, naming the URL", "[camera][stream][badarg]") {
  RawHttpServer not_found([&](Connection& connection) {
    connection.write("HTTP/1.0 404 Not Found\r\nContent-Type: text/plain\r\n\r\nnope");
  });
  const std::string url = not_found.url("/?action=stream");
  auto camera = open_camera(url, CameraOptions{});
  CHECK_THROWS_WITH(camera->start_stream(), Catch::StartsWith(url + ": HTTP 404 instead of an MJPEG stream"));
  CHECK_THROWS_WITH(camera->capture(), Catch::StartsWith(url + ": HTTP 404 instead of an MJPEG stream"));
  CHECK_THROWS_WITH(camera->stop_stream(), Catch::Contains("stop_stream() without start_stream()"));

  RawHttpServer snapshot([&](Connection& connection) {
    connection.write("HTTP/1.0 200 OK\r\nContent-Type: image/jpeg\r\n\r\n" + numbered_jpeg(1));
  });
  CHECK_THROWS_WITH(open_camera(snapshot.url("/stream"), CameraOptions{})->start_stream(),
                    Catch::Contains("(image/jpeg) is not an MJPEG stream"));

  CameraOptions quick;
  quick.timeout = milliseconds(300);
  // Port 9 (discard) on loopback: nothing listens.
  CHECK_THROWS_WITH(open_camera("http://127.0.0.1:9/stream", quick)->start_stream(),
                    Catch::StartsWith("http://127.0.0.1:9/stream: the stream broke"));
}

TEST_CASE("stop_stream() returns at once from a stream that goes on", "[camera][stream]") {
  RawHttpServer endless([&](Connection& connection) {
    if (!connection.write(kMjpgStreamerHead)) return;
    const std::string part = plain_part(numbered_jpeg(1));
    while (!endless.stopping() && connection.write(part)) std::this_thread::sleep_for(milliseconds(20));
  });
  auto camera = open_camera(endless.url("/?action=stream"), stream_options(milliseconds(0)));
  camera->start_stream();
  std::this_thread::sleep_for(milliseconds(300));
  const auto stopping_at = Clock::now();
  const std::vector<Snapshot> frames = camera->stop_stream();
  CHECK(Clock::now() - stopping_at < milliseconds(500));
  CHECK(frames.size() >= 5);
  // Twice in a row: a camera streams again after a stop.
  CHECK_NOTHROW(stream_for(*camera, milliseconds(100)));
}
