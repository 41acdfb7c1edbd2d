#include "layerscan/printer/camera.h"

#include <httplib.h>

#include <opencv2/imgproc.hpp>
#include <sstream>
#include <vector>

#include "camera_support.h"
#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/common/image_file.h"
#include "layerscan/common/natural_sort.h"
#include "layerscan/printer/mjpeg_stream.h"
#include "layerscan/printer/v4l2.h"

namespace layerscan::printer {

void Camera::start_stream() {
  throw CameraError(describe() + ": this camera does not stream (snapshots only); sweeps need a streaming camera");
}

std::vector<Snapshot> Camera::stop_stream() { return {}; }

std::string CameraOptions::check() const {
  if (width_px < 8 || height_px < 8) return "camera: width_px and height_px must be >= 8";
  if (drain_frames < 0 || drain_frames > 64) return "camera: drain_frames must be in [0, 64]";
  if (timeout.count() <= 0) return "camera: timeout must be > 0";
  if (!(frame_rate_hz >= 0.0 && frame_rate_hz <= 1000.0)) return "camera: frame_rate_hz must be in [0, 1000]";
  if (!(exposure_ms >= 0.0 && exposure_ms <= 10000.0)) return "camera: exposure_ms must be in [0, 10000]";
  if (stream_latency.count() < 0 || stream_latency.count() > 10000) {
    return "camera: stream_latency_ms must be in [0, 10000]";
  }
  return {};
}

void check_frame_size(const cv::Mat& image, const CameraOptions& options, const std::string& origin) {
  if (options.check_size && (image.cols != options.width_px || image.rows != options.height_px)) {
    throw CameraError(origin + ": frame is " + std::to_string(image.cols) + "x" + std::to_string(image.rows) +
                      ", the profile expects " + std::to_string(options.width_px) + "x" +
                      std::to_string(options.height_px));
  }
}

cv::Mat decode_snapshot(const std::string& bytes, const CameraOptions& options, const std::string& origin) {
  const auto header = read_image_header(bytes);
  if (!header) return {};
  cv::Mat image;
  try {
    check_image_size(*header, origin);
    if (options.check_size && (header->width_px != static_cast<std::uint32_t>(options.width_px) ||
                               header->height_px != static_cast<std::uint32_t>(options.height_px))) {
      throw CameraError(origin + ": frame is " + std::to_string(header->width_px) + "x" +
                        std::to_string(header->height_px) + ", the profile expects " +
                        std::to_string(options.width_px) + "x" + std::to_string(options.height_px));
    }
    image = decode_image(bytes, origin, ImageRead::kColour);
  } catch (const CameraError&) {
    throw;
  } catch (const Error& error) {
    throw CameraError(error.what());
  }
  return image;
}

ParsedUrl parse_url(const std::string& url) {
  const auto scheme_end = url.find("://");
  if (scheme_end == std::string::npos) throw CameraError(url + ": not an http:// URL");
  const auto path_start = url.find('/', scheme_end + 3);
  ParsedUrl parsed;
  parsed.scheme_host_port = url.substr(0, path_start);
  parsed.path = path_start == std::string::npos ? "/" : url.substr(path_start);
  if (parsed.scheme_host_port.size() <= scheme_end + 3) throw CameraError(url + ": the URL names no host");
  return parsed;
}

void set_timeouts(httplib::Client& client, std::chrono::milliseconds timeout) {
  const auto seconds = std::chrono::duration_cast<std::chrono::seconds>(timeout);
  const auto microseconds = std::chrono::duration_cast<std::chrono::microseconds>(timeout - seconds);
  client.set_connection_timeout(seconds.count(), static_cast<time_t>(microseconds.count()));
  client.set_read_timeout(seconds.count(), static_cast<time_t>(microseconds.count()));
}

namespace {

using Clock = std::chrono::steady_clock;

class FolderCamera final : public Camera {
 public:
  FolderCamera(std::filesystem::path folder, const CameraOptions& options)
      : folder_(std::move(folder)), options_(options) {
    try {
      files_ = list_files_naturally(folder_, {".jpg", ".jpeg", ".png", ".bmp"});
    } catch (const Error& error) {
      throw CameraError(std::string("folder camera: ") + error.what());
    }
    if (files_.empty()) throw CameraError("folder camera: " + folder_.string() + " holds no images");
  }

  Snapshot capture() override {
    if (next_ >= files_.size()) {
      throw CameraError("folder camera: " + folder_.string() + " has no more frames (all " +
                        std::to_string(files_.size()) + " used)");
    }
    const auto& file = files_[next_++];
    Snapshot snapshot;
    std::string bytes;
    try {
      bytes = read_file(file);
    } catch (const FileError& error) {
      throw CameraError(error.what());
    }
    snapshot.image = decode_snapshot(bytes, options_, file.string());
    if (snapshot.image.empty()) {
      throw CameraError(file.string() + ": not a readable image (a JPEG, PNG, BMP or TIFF file is expected)");
    }
    check_frame_size(snapshot.image, options_, file.string());
    snapshot.captured_at = Clock::now();
    snapshot.sequence = next_;
    snapshot.origin = file.string();
    return snapshot;
  }

  std::string describe() const override { return "folder:" + folder_.string(); }

 private:
  std::filesystem::path folder_;
  CameraOptions options_;
  std::vector<std::filesystem::path> files_;
  std::size_t next_ = 0;
};

class HttpSnapshotCamera final : public Camera {
 public:
  HttpSnapshotCamera(std::string url, const CameraOptions& options)
      : url_(std::move(url)), parsed_(parse_url(url_)), options_(options), client_(parsed_.scheme_host_port) {
    set_timeouts(client_, options_.timeout);
  }

  Snapshot capture() override {
    // The request is made now, so the server captures after the head stopped.
    const auto requested_at = Clock::now();
    const auto response = client_.Get(parsed_.path.c_str());
    if (!response) {
      throw CameraError(url_ + ": no response (" + httplib::to_string(response.error()) + ")");
    }
    if (response->status != 200) {
      throw CameraError(url_ + ": HTTP " + std::to_string(response->status) + " instead of a snapshot");
    }
    const std::string& bytes = response->body;
    Snapshot snapshot;
    snapshot.image = decode_snapshot(bytes, options_, url_);
    if (snapshot.image.empty()) {
      throw CameraError(url_ + ": the response (" + std::to_string(bytes.size()) + " bytes, " +
                        response->get_header_value("Content-Type") + ") is not an image");
    }
    check_frame_size(snapshot.image, options_, url_);
    snapshot.captured_at = requested_at;
    snapshot.sequence = ++sequence_;
    snapshot.origin = url_;
    return snapshot;
  }

  std::string describe() const override { return url_; }

 private:
  std::string url_;
  ParsedUrl parsed_;
  CameraOptions options_;
  httplib::Client client_;
  std::uint64_t sequence_ = 0;
};

class VirtualCamera final : public Camera {
 public:
  explicit VirtualCamera(FrameRenderer renderer) : renderer_(std::move(renderer)) {}

  Snapshot capture() override {
    Snapshot snapshot;
    snapshot.captured_at = Clock::now();
    snapshot.image = renderer_();
    if (snapshot.image.empty()) throw CameraError("virtual camera: the renderer produced no frame");
    snapshot.sequence = ++sequence_;
    snapshot.origin = "virtual";
    return snapshot;
  }

  std::string describe() const override { return "virtual"; }

 private:
  FrameRenderer renderer_;
  std::uint64_t sequence_ = 0;
};

}  // namespace

std::unique_ptr<Camera> open_camera(const std::string& spec, const CameraOptions& options, FrameRenderer renderer) {
  if (const auto problem = options.check(); !problem.empty()) throw CameraError(problem);
  if (spec.rfind("v4l2:", 0) == 0) return open_v4l2_camera(spec.substr(5), options);
  if (spec.rfind("http://", 0) == 0) {
    if (is_mjpeg_stream_url(spec)) return open_mjpeg_stream_camera(spec, options);
    return std::make_unique<HttpSnapshotCamera>(spec, options);
  }
  if (spec.rfind("https://", 0) == 0) {
    throw CameraError(spec + ": HTTPS snapshot URLs are not supported; use the camera's http:// address");
  }
  if (spec.rfind("folder:", 0) == 0) return std::make_unique<FolderCamera>(spec.substr(7), options);
  if (spec == "virtual") {
    if (!renderer) throw CameraError("virtual camera: only available with the virtual printer (--virtual)");
    return std::make_unique<VirtualCamera>(std::move(renderer));
  }
  throw CameraError("unknown camera \"" + spec +
                    "\": use v4l2:/dev/videoN, http://HOST:PORT/?action=snapshot, http://HOST:PORT/?action=stream, "
                    "folder:DIR or virtual");
}

}  // namespace layerscan::printer
