// The V4L2 camera of v4l2.h: the device through its ioctls and mmap buffers, frames decoded through
// common/image_codec.h (MJPEG) or cv::cvtColor (YUYV), fresh frames told from queued ones by the driver's
// timestamps; streams through a capture thread that owns the queue while it runs.
#include "layerscan/printer/v4l2.h"

#include <fcntl.h>
#include <poll.h>
#include <spdlog/spdlog.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <opencv2/imgproc.hpp>
#include <thread>

#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"

namespace layerscan::printer {

using Clock = std::chrono::steady_clock;

std::string fourcc_name(std::uint32_t fourcc) {
  std::string name;
  for (int i = 0; i < 4; ++i) {
    const char c = static_cast<char>((fourcc >> (8 * i)) & 0xFF);
    name += (c >= 32 && c < 127) ? c : '?';
  }
  return name;
}

std::optional<std::uint32_t> choose_pixel_format(const std::vector<std::uint32_t>& offered) {
  for (const std::uint32_t wanted : {kV4l2Mjpeg, kV4l2Jpeg, kV4l2Yuyv}) {
    for (const std::uint32_t format : offered) {
      if (format == wanted) return format;
    }
  }
  return std::nullopt;
}

cv::Mat decode_v4l2_frame(const V4l2Format& format, std::string_view bytes, const std::string& origin) {
  if (format.pixel_format == kV4l2Yuyv) {
    const std::size_t pitch =
        std::max<std::size_t>(format.bytes_per_line, 2 * static_cast<std::size_t>(format.width_px));
    // The last line need not be padded to the pitch.
    const std::size_t needed = pitch * (format.height_px - 1) + 2 * static_cast<std::size_t>(format.width_px);
    if (format.width_px <= 0 || format.height_px <= 0 || bytes.size() < needed) {
      throw CameraError(origin + ": short YUYV frame (" + std::to_string(bytes.size()) + " bytes, " +
                        std::to_string(format.width_px) + "x" + std::to_string(format.height_px) + " needs " +
                        std::to_string(needed) + ")");
    }
    const cv::Mat yuyv(format.height_px, format.width_px, CV_8UC2, const_cast<char*>(bytes.data()), pitch);
    cv::Mat bgr;
    cv::cvtColor(yuyv, bgr, cv::COLOR_YUV2BGR_YUYV);
    return bgr;
  }
  if (format.pixel_format == kV4l2Mjpeg || format.pixel_format == kV4l2Jpeg) {
    cv::Mat frame;
    try {
      frame = decode_image(bytes, origin, ImageRead::kColour);
    } catch (const Error& error) {
      throw CameraError(error.what());
    }
    if (frame.cols != format.width_px || frame.rows != format.height_px) {
      throw CameraError(origin + ": the JPEG frame is " + std::to_string(frame.cols) + "x" +
                        std::to_string(frame.rows) + ", the device was set to " + std::to_string(format.width_px) +
                        "x" + std::to_string(format.height_px));
    }
    return frame;
  }
  throw CameraError(origin + ": cannot decode " + fourcc_name(format.pixel_format) + " frames (MJPEG or YUYV)");
}

std::optional<Clock::time_point> exposure_start(const v4l2_buffer& buffer, std::chrono::nanoseconds frame_interval) {
  if ((buffer.flags & V4L2_BUF_FLAG_TIMESTAMP_MASK) != V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC) return std::nullopt;
  if (buffer.timestamp.tv_sec == 0 && buffer.timestamp.tv_usec == 0) return std::nullopt;
  // steady_clock is CLOCK_MONOTONIC on Linux, the clock of these timestamps.
  const auto at = Clock::time_point(std::chrono::duration_cast<Clock::duration>(
      std::chrono::seconds(buffer.timestamp.tv_sec) + std::chrono::microseconds(buffer.timestamp.tv_usec)));
  const bool start_of_exposure = (buffer.flags & V4L2_BUF_FLAG_TSTAMP_SRC_MASK) == V4L2_BUF_FLAG_TSTAMP_SRC_SOE;
  return start_of_exposure ? at : at - std::chrono::duration_cast<Clock::duration>(frame_interval);
}

bool exposed_after_request(std::optional<Clock::time_point> exposed, Clock::time_point requested_at,
                           Clock::duration waited, std::chrono::nanoseconds frame_interval) {
  if (exposed) return *exposed >= requested_at;
  return waited >= frame_interval / 2;
}

V4l2StreamResult v4l2_stream_snapshots(std::vector<V4l2StreamFrame> frames, const V4l2Format& format,
                                       Clock::time_point started_at, std::chrono::nanoseconds frame_interval,
                                       const std::string& origin, std::uint64_t& sequence) {
  V4l2StreamResult result;
  for (std::size_t i = 0; i < frames.size(); ++i) {
    if (i > 0 && frames[i].driver_sequence > frames[i - 1].driver_sequence + 1) {
      result.driver_dropped += frames[i].driver_sequence - frames[i - 1].driver_sequence - 1;
    }
    V4l2StreamFrame& frame = frames[i];
    const Clock::time_point exposed =
        frame.exposed.value_or(frame.dequeued_at - std::chrono::duration_cast<Clock::duration>(frame_interval));
    if (exposed < started_at) {
      ++result.before_start;
      continue;
    }
    Snapshot snapshot;
    try {
      snapshot.image = decode_v4l2_frame(format, frame.bytes, origin);
    } catch (const CameraError&) {
      ++result.damaged;
      continue;
    }
    std::string().swap(frame.bytes);  // the raw copy is no longer needed
    snapshot.exposed_at = exposed;
    snapshot.captured_at = frame.dequeued_at;
    snapshot.sequence = ++sequence;
    snapshot.origin = origin;
    result.frames.push_back(std::move(snapshot));
  }
  return result;
}

double v4l2_exposure_s(std::optional<std::int32_t> auto_mode, std::optional<std::int32_t> absolute_100us) {
  if (!auto_mode || !absolute_100us || *absolute_100us <= 0) return 0.0;
  const bool fixed = *auto_mode == V4L2_EXPOSURE_MANUAL || *auto_mode == V4L2_EXPOSURE_SHUTTER_PRIORITY;
  return fixed ? *absolute_100us * 100e-6 : 0.0;
}

namespace {

// ioctl, retried when a signal interrupts it.
int xioctl(int fd, unsigned long request, void* argument) {
  int result = 0;
  do {
    result = ::ioctl(fd, request, argument);
  } while (result == -1 && errno == EINTR);
  return result;
}

struct MappedBuffer {
  void* start = MAP_FAILED;
  std::size_t length = 0;
};

class V4l2Camera final : public Camera {
 public:
  V4l2Camera(std::string device, const CameraOptions& options)
      : device_(std::move(device)), origin_("v4l2:" + device_), options_(options) {
    std::error_code error;
    if (!std::filesystem::exists(device_, error)) {
      throw CameraError(origin_ + ": no such device (is the camera plugged in? `ls /dev/video*`)");
    }
    fd_ = ::open(device_.c_str(), O_RDWR | O_NONBLOCK | O_CLOEXEC);
    if (fd_ < 0) fail_to_open(std::string("open: ") + std::strerror(errno));
    try {
      query_capabilities();
      set_format();
      set_exposure();
      exposure_s_ = v4l2_exposure_s(control(V4L2_CID_EXPOSURE_AUTO), control(V4L2_CID_EXPOSURE_ABSOLUTE));
      read_frame_interval();
      start_streaming();
    } catch (...) {
      release();
      throw;
    }
  }

  ~V4l2Camera() override {
    stop_capture_thread();
    release();
  }
  V4l2Camera(const V4l2Camera&) = delete;
  V4l2Camera& operator=(const V4l2Camera&) = delete;

  Snapshot capture() override {
    // Frames queued by the driver were exposed before the call (perhaps while the head moved): dequeue and
    // requeue them until one was exposed after the call began, by the driver's timestamp (or, where the driver
    // has none, until a dequeue had to wait for the sensor). At most drain_frames are dropped.
    if (capture_thread_.joinable()) throw CameraError(origin_ + ": capture() while streaming");
    const auto requested_at = Clock::now();
    for (int i = 0;; ++i) {
      const auto before = Clock::now();
      v4l2_buffer buffer = *dequeue();
      const auto exposed = exposure_start(buffer, frame_interval_);
      const bool last = i >= options_.drain_frames;
      if (!last && !exposed_after_request(exposed, requested_at, Clock::now() - before, frame_interval_)) {
        requeue(buffer);
        continue;
      }
      Snapshot snapshot;
      try {
        const auto& mapped = buffers_.at(buffer.index);
        snapshot.image = decode_v4l2_frame(format_,
                                           std::string_view(static_cast<const char*>(mapped.start),
                                                            std::min<std::size_t>(buffer.bytesused, mapped.length)),
                                           origin_);
      } catch (const CameraError&) {
        requeue(buffer);
        if (last) throw;
        continue;  // a damaged frame (a USB hiccup): the next one
      }
      requeue(buffer);
      check_size(snapshot.image);
      snapshot.captured_at = requested_at;
      snapshot.exposed_at = exposed.value_or(Clock::time_point{});
      snapshot.sequence = ++sequence_;
      snapshot.origin = origin_;
      return snapshot;
    }
  }

  std::string describe() const override { return origin_; }

  bool streams() const override { return true; }
  double frame_rate_hz() const override { return 1e9 / static_cast<double>(frame_interval_.count()); }
  // The driver's fixed exposure where it has one, else the profile's.
  double exposure_s() const override { return exposure_s_ > 0.0 ? exposure_s_ : options_.exposure_ms / 1000.0; }

  void start_stream() override {
    if (capture_thread_.joinable()) throw CameraError(origin_ + ": start_stream() while streaming");
    check_size(cv::Mat(format_.height_px, format_.width_px, CV_8UC1));  // once, not per frame
    stream_started_at_ = Clock::now();
    stream_frames_.clear();
    stream_error_.clear();
    stop_capture_ = false;
    capture_thread_ = std::thread([this] { capture_loop(); });
  }

  std::vector<Snapshot> stop_stream() override {
    if (!capture_thread_.joinable()) throw CameraError(origin_ + ": stop_stream() without start_stream()");
    stop_capture_thread();
    V4l2StreamResult result = v4l2_stream_snapshots(std::move(stream_frames_), format_, stream_started_at_,
                                                    frame_interval_, origin_, sequence_);
    stream_frames_.clear();
    if (result.damaged > 0 || result.driver_dropped > 0) {
      spdlog::warn("{}: {} damaged frames dropped, {} dropped by the driver", origin_, result.damaged,
                   result.driver_dropped);
    }
    if (!stream_error_.empty()) {
      const std::string message = stream_error_ + " after " + std::to_string(result.frames.size()) + " frames";
      throw StreamInterrupted(message, std::move(result.frames));
    }
    return std::move(result.frames);
  }

 private:
  // The stream's thread: every buffer dequeued, copied, requeued at once (the driver keeps filling the others).
  void capture_loop() {
    try {
      while (const std::optional<v4l2_buffer> buffer = dequeue(&stop_capture_)) {
        V4l2StreamFrame frame;
        frame.dequeued_at = Clock::now();
        frame.exposed = exposure_start(*buffer, frame_interval_);
        frame.driver_sequence = buffer->sequence;
        const MappedBuffer& mapped = buffers_.at(buffer->index);
        frame.bytes.assign(static_cast<const char*>(mapped.start),
                           std::min<std::size_t>(buffer->bytesused, mapped.length));
        v4l2_buffer done = *buffer;
        requeue(done);
        std::lock_guard lock(stream_mutex_);
        stream_frames_.push_back(std::move(frame));
      }
    } catch (const CameraError& error) {
      std::lock_guard lock(stream_mutex_);
      stream_error_ = error.what();
    }
  }

  void stop_capture_thread() {
    stop_capture_ = true;
    if (capture_thread_.joinable()) capture_thread_.join();
  }

  std::optional<std::int32_t> control(std::uint32_t id) const {
    v4l2_control value{id, 0};
    if (xioctl(fd_, VIDIOC_G_CTRL, &value) < 0) return std::nullopt;
    return value.value;
  }

  [[noreturn]] void fail_to_open(const std::string& why) {
    throw CameraError(origin_ + ": cannot open the device with V4L2 (busy, or not a capture device: " + why + ")");
  }

  [[noreturn]] void fail(const std::string& what) {
    throw CameraError(origin_ + ": " + what + ": " + std::strerror(errno));
  }

  void query_capabilities() {
    v4l2_capability capability{};
    if (xioctl(fd_, VIDIOC_QUERYCAP, &capability) < 0) {
      fail_to_open(std::string("VIDIOC_QUERYCAP: ") + std::strerror(errno));
    }
    const std::uint32_t caps =
        (capability.capabilities & V4L2_CAP_DEVICE_CAPS) ? capability.device_caps : capability.capabilities;
    if (!(caps & V4L2_CAP_VIDEO_CAPTURE)) fail_to_open("no single-planar video capture");
    if (!(caps & V4L2_CAP_STREAMING)) fail_to_open("no streaming I/O");
  }

  void set_format() {
    std::vector<std::uint32_t> offered;
    for (std::uint32_t index = 0;; ++index) {
      v4l2_fmtdesc description{};
      description.index = index;
      description.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      if (xioctl(fd_, VIDIOC_ENUM_FMT, &description) < 0) break;
      offered.push_back(description.pixelformat);
    }
    const auto chosen = choose_pixel_format(offered);
    if (!chosen) {
      std::string names;
      for (const std::uint32_t format : offered) names += (names.empty() ? "" : ", ") + fourcc_name(format);
      throw CameraError(origin_ + ": the device offers neither MJPEG nor YUYV (" +
                        (names.empty() ? std::string("no formats") : names) + ")");
    }
    v4l2_format format{};
    format.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    format.fmt.pix.width = static_cast<std::uint32_t>(options_.width_px);
    format.fmt.pix.height = static_cast<std::uint32_t>(options_.height_px);
    format.fmt.pix.pixelformat = *chosen;
    format.fmt.pix.field = V4L2_FIELD_NONE;
    if (xioctl(fd_, VIDIOC_S_FMT, &format) < 0) fail("VIDIOC_S_FMT " + fourcc_name(*chosen));
    if (format.fmt.pix.pixelformat != *chosen) {
      throw CameraError(origin_ + ": asked for " + fourcc_name(*chosen) + ", the driver set " +
                        fourcc_name(format.fmt.pix.pixelformat));
    }
    format_.pixel_format = format.fmt.pix.pixelformat;
    format_.width_px = static_cast<int>(format.fmt.pix.width);  // the size check at capture names a difference
    format_.height_px = static_cast<int>(format.fmt.pix.height);
    format_.bytes_per_line = format.fmt.pix.bytesperline;
  }

  // A fixed exposure where the driver allows one (as OpenCV's CAP_PROP_AUTO_EXPOSURE and CAP_PROP_EXPOSURE did);
  // drivers without these controls keep their automatic exposure.
  void set_exposure() {
    if (options_.exposure < 0) return;
    v4l2_control mode{V4L2_CID_EXPOSURE_AUTO, V4L2_EXPOSURE_MANUAL};
    xioctl(fd_, VIDIOC_S_CTRL, &mode);
    v4l2_control exposure{V4L2_CID_EXPOSURE_ABSOLUTE, static_cast<std::int32_t>(options_.exposure)};
    xioctl(fd_, VIDIOC_S_CTRL, &exposure);
  }

  void read_frame_interval() {
    v4l2_streamparm parameters{};
    parameters.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    if (xioctl(fd_, VIDIOC_G_PARM, &parameters) == 0 && parameters.parm.capture.timeperframe.denominator > 0 &&
        parameters.parm.capture.timeperframe.numerator > 0) {
      const auto& period = parameters.parm.capture.timeperframe;
      frame_interval_ = std::chrono::nanoseconds(1'000'000'000LL * period.numerator / period.denominator);
    }
  }

  void start_streaming() {
    // Few buffers: fewer frames from before a capture() to get past (at most drain_frames); enough that a stream
    // survives its capture thread being late by a frame or two.
    v4l2_requestbuffers request{};
    request.count = 4;
    request.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    request.memory = V4L2_MEMORY_MMAP;
    if (xioctl(fd_, VIDIOC_REQBUFS, &request) < 0) fail("VIDIOC_REQBUFS");
    if (request.count < 1) throw CameraError(origin_ + ": the driver gave no capture buffers");
    for (std::uint32_t index = 0; index < request.count; ++index) {
      v4l2_buffer buffer{};
      buffer.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      buffer.memory = V4L2_MEMORY_MMAP;
      buffer.index = index;
      if (xioctl(fd_, VIDIOC_QUERYBUF, &buffer) < 0) fail("VIDIOC_QUERYBUF");
      MappedBuffer mapped;
      mapped.length = buffer.length;
      mapped.start = ::mmap(nullptr, buffer.length, PROT_READ | PROT_WRITE, MAP_SHARED, fd_, buffer.m.offset);
      if (mapped.start == MAP_FAILED) fail("mmap");
      buffers_.push_back(mapped);
      if (xioctl(fd_, VIDIOC_QBUF, &buffer) < 0) fail("VIDIOC_QBUF");
    }
    int type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    if (xioctl(fd_, VIDIOC_STREAMON, &type) < 0) fail("VIDIOC_STREAMON");
    streaming_ = true;
  }

  // The next filled buffer, waiting at most the options' timeout; nullopt once `stop` is set (checked every 50 ms).
  std::optional<v4l2_buffer> dequeue(const std::atomic<bool>* stop = nullptr) {
    const auto deadline = Clock::now() + options_.timeout;
    for (;;) {
      if (stop && *stop) return std::nullopt;
      v4l2_buffer buffer{};
      buffer.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      buffer.memory = V4L2_MEMORY_MMAP;
      if (xioctl(fd_, VIDIOC_DQBUF, &buffer) == 0) {
        if (buffer.index >= buffers_.size()) throw CameraError(origin_ + ": the driver returned an unknown buffer");
        if (!(buffer.flags & V4L2_BUF_FLAG_ERROR)) return buffer;
        requeue(buffer);  // a frame the driver marks damaged
        continue;
      }
      if (errno != EAGAIN) fail("the device stopped delivering frames (VIDIOC_DQBUF)");
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now());
      if (left.count() <= 0) {
        throw CameraError(origin_ + ": no frame within " + std::to_string(options_.timeout.count()) + " ms");
      }
      pollfd wait{fd_, POLLIN, 0};
      const int ready = ::poll(&wait, 1, static_cast<int>(std::min<long long>(left.count(), stop ? 50 : left.count())));
      if (ready < 0 && errno != EINTR) fail("poll");
      if (ready > 0 && (wait.revents & (POLLERR | POLLHUP | POLLNVAL))) {
        throw CameraError(origin_ + ": the device stopped delivering frames (unplugged?)");
      }
    }
  }

  void requeue(v4l2_buffer& buffer) {
    if (xioctl(fd_, VIDIOC_QBUF, &buffer) < 0) fail("VIDIOC_QBUF");
  }

  void check_size(const cv::Mat& image) const {
    if (options_.check_size && (image.cols != options_.width_px || image.rows != options_.height_px)) {
      throw CameraError(origin_ + ": frame is " + std::to_string(image.cols) + "x" + std::to_string(image.rows) +
                        ", the profile expects " + std::to_string(options_.width_px) + "x" +
                        std::to_string(options_.height_px));
    }
  }

  void release() noexcept {
    if (fd_ < 0) return;
    if (streaming_) {
      int type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      xioctl(fd_, VIDIOC_STREAMOFF, &type);
    }
    for (const MappedBuffer& mapped : buffers_) ::munmap(mapped.start, mapped.length);
    buffers_.clear();
    ::close(fd_);
    fd_ = -1;
  }

  std::string device_;
  std::string origin_;
  CameraOptions options_;
  int fd_ = -1;
  bool streaming_ = false;
  V4l2Format format_;
  std::vector<MappedBuffer> buffers_;
  std::chrono::nanoseconds frame_interval_{33'333'333};  // 30 fps until the driver says otherwise
  double exposure_s_ = 0.0;                              // the driver's fixed exposure; 0: automatic or unknown
  std::uint64_t sequence_ = 0;
  // The stream: its thread owns the buffer queue while it runs; capture() refuses meanwhile.
  std::thread capture_thread_;
  std::atomic<bool> stop_capture_{false};
  std::mutex stream_mutex_;
  std::vector<V4l2StreamFrame> stream_frames_;
  std::string stream_error_;
  Clock::time_point stream_started_at_;
};

}  // namespace

std::unique_ptr<Camera> open_v4l2_camera(const std::string& device, const CameraOptions& options) {
  return std::make_unique<V4l2Camera>(device, options);
}

}  // namespace layerscan::printer
