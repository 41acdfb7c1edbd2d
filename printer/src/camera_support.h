// Shared by the cameras of camera.cc and mjpeg_stream_camera.cc: frames from bytes, URLs, HTTP timeouts.
#pragma once

#include <httplib.h>

#include <chrono>
#include <opencv2/core.hpp>
#include <string>

#include "layerscan/printer/camera.h"

namespace layerscan::printer {

// Throws CameraError naming `origin` when the profile checks sizes and `image` is not its size.
void check_frame_size(const cv::Mat& image, const CameraOptions& options, const std::string& origin);

// A snapshot file or HTTP body as a BGR frame. The size is checked from the header before decoding (a huge frame
// is refused without allocating it), and a JPEG with corrupt data is refused (OpenCV only warns on stderr).
// Returns an empty Mat for bytes that are no JPEG, PNG, BMP or TIFF (other formats are not sized first, so they are
// not decoded at all); throws CameraError naming `origin` for a bad size or damaged data.
cv::Mat decode_snapshot(const std::string& bytes, const CameraOptions& options, const std::string& origin);

// http://host[:port][/path?query]
struct ParsedUrl {
  std::string scheme_host_port;
  std::string path;
};

// Throws CameraError for a URL without scheme or host.
ParsedUrl parse_url(const std::string& url);

// The connection and read timeouts of `client`: both `timeout`.
void set_timeouts(httplib::Client& client, std::chrono::milliseconds timeout);

}  // namespace layerscan::printer
