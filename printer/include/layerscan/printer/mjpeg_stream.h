// MJPEG over HTTP (multipart/x-mixed-replace), as mjpg-streamer (`/?action=stream`) and ustreamer (`/stream`)
// serve it: the camera that streams over the network, for continuous sweeps. The parts that need no server are
// here so they can be tested: which URLs are streams, the multipart parser, and how the servers' per-frame
// timestamps become exposure starts on the host's steady clock.
//
// What the servers send per part (read from their source):
//   mjpg-streamer  output_http/httpd.c, send_stream():  Content-Type: image/jpeg, Content-Length: N,
//                  X-Timestamp: %d.%06d  = the frame's v4l2_buffer timestamp (input_uvc/v4l2uvc.c, uvcGrab();
//                  CLOCK_MONOTONIC of the camera's host), or its gettimeofday() at dequeue with input_uvc -timestamp.
//   ustreamer      src/ustreamer/http/server.c, _http_callback_stream_write():  Content-Type: image/jpeg,
//                  Content-Length: N, X-Timestamp: %.06Lf  = us_get_now_real() when the part is written
//                  (CLOCK_REALTIME, whole milliseconds). With `?extra_headers=1` also X-UStreamer-Online, -Width,
//                  -Height, -Grab-Begin-Time (the v4l2_buffer timestamp, src/libs/capture.c; CLOCK_MONOTONIC), ...
//   Both: boundary "boundarydonotcross", an HTTP/1.0 response without Content-Length, ended by closing.
#pragma once

#include <chrono>
#include <cstddef>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/printer/camera.h"

namespace layerscan::printer {

// Whether an http:// spec names a stream rather than a snapshot: the query has action=stream (mjpg-streamer) or
// the path ends in /stream (ustreamer).
bool is_mjpeg_stream_url(const std::string& url);

// The boundary of a Content-Type "multipart/x-mixed-replace;boundary=X" (spaces, quotes and a leading "--" in X
// allowed); nullopt for any other content type or an empty boundary.
std::optional<std::string> multipart_boundary(std::string_view content_type);

// A server's "SECONDS.FRACTION" time ("1766360526.123000"), exactly, in microseconds of its clock; nullopt when
// malformed (signs, exponents, more than 6 decimals or no digits are refused).
std::optional<std::chrono::microseconds> parse_server_time(std::string_view text);

// One part of the stream as received.
struct MjpegPart {
  std::string body;
  std::string content_type;
  std::chrono::steady_clock::time_point arrived_at;  // when the part's header block had arrived
  // X-UStreamer-Grab-Begin-Time where sent (the capture time), else X-Timestamp; the server's clock.
  std::optional<std::chrono::microseconds> server_time;
  bool offline = false;  // X-UStreamer-Online: false (ustreamer's "no signal" picture)
};

// Splits a multipart/x-mixed-replace body into parts, fed as it arrives. A part's end is its Content-Length where
// given (both servers send one), else the next boundary (ustreamer's advance_headers mode).
class MultipartReader {
 public:
  static constexpr std::size_t kMaxPartBytes = std::size_t{8} << 20;
  static constexpr std::size_t kMaxHeaderBytes = 16 * 1024;

  MultipartReader(std::string boundary, std::string origin, std::size_t max_part_bytes = kMaxPartBytes);

  // Parses `bytes` that arrived at `arrived_at` and appends the parts they complete. Throws CameraError naming the
  // origin when the stream cannot be framed: no boundary where one must be, a header block or a part over its cap,
  // a malformed Content-Length. A part followed by junk before the next boundary is dropped and counted.
  void feed(std::string_view bytes, std::chrono::steady_clock::time_point arrived_at, std::vector<MjpegPart>& parts);

  std::size_t damaged_parts() const { return damaged_parts_; }

 private:
  enum class State { kPreamble, kHeaders, kBody, kAfterBody };
  bool step(std::chrono::steady_clock::time_point arrived_at, std::vector<MjpegPart>& parts);
  bool read_preamble();
  bool read_headers(std::chrono::steady_clock::time_point arrived_at);
  bool read_body();
  bool read_after_body(std::vector<MjpegPart>& parts);
  [[noreturn]] void fail(const std::string& why) const;

  std::string delimiter_;  // "--" + boundary
  std::string origin_;
  std::size_t max_part_bytes_;
  std::string buffer_;  // unparsed bytes
  State state_ = State::kPreamble;
  MjpegPart part_;
  std::optional<std::size_t> content_length_;
  std::size_t damaged_parts_ = 0;
};

// A received frame's times, for stream_exposure_starts.
struct StreamFrameTime {
  std::chrono::steady_clock::time_point arrived_at;
  std::optional<std::chrono::microseconds> server_time;
};

// When each frame's exposure began, on the host's steady clock. A server time is mapped to the host's clock by the
// offset min(arrived_at - server_time) over the frames that carry one: the least-delayed frame bounds the offset, so
// the mapped times keep the server's spacing and lose the network's jitter (whatever clock, real time or another
// host's monotonic, the server stamps with). The mapped time is when the least-delayed frame would have arrived;
// `latency` (the least delay from the end of a frame's exposure to its arrival: sensor readout, transfer, server,
// network) and the exposure are subtracted from it, as from the arrival of a frame without a server time.
std::vector<std::chrono::steady_clock::time_point> stream_exposure_starts(const std::vector<StreamFrameTime>& frames,
                                                                          std::chrono::steady_clock::duration latency,
                                                                          std::chrono::steady_clock::duration exposure);

// The rate of a stream from its frames' exposure starts (oldest first): 1 / the median interval; 0 with fewer than
// two frames or no positive interval.
double median_frame_rate_hz(const std::vector<std::chrono::steady_clock::time_point>& exposures);

// Opens an mjpg-streamer / ustreamer stream URL (is_mjpeg_stream_url) as a streaming camera. Nothing is connected
// until capture() or start_stream().
std::unique_ptr<Camera> open_mjpeg_stream_camera(const std::string& url, const CameraOptions& options);

}  // namespace layerscan::printer
