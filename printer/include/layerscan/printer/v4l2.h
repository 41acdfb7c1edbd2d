// V4L2 cameras without OpenCV's videoio: the device is driven directly (QUERYCAP, S_FMT, mmap buffers, STREAMON,
// DQBUF/QBUF with poll). They stream (Camera::start_stream): a capture thread dequeues every buffer, copies it and
// requeues it; stop_stream() decodes. The pieces that need no device are here so they can be tested: which pixel
// format to ask for, how a dequeued buffer becomes a BGR frame, when a buffer's sensor exposure began, a stream's
// frames as snapshots, and the exposure time from the driver's controls.
#pragma once

#include <linux/videodev2.h>

#include <chrono>
#include <cstdint>
#include <memory>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/printer/camera.h"

namespace layerscan::printer {

// The formats decoded: Motion-JPEG (each buffer a JPEG; some drivers say JPEG) and packed YUV 4:2:2.
inline constexpr std::uint32_t kV4l2Mjpeg = V4L2_PIX_FMT_MJPEG;
inline constexpr std::uint32_t kV4l2Jpeg = V4L2_PIX_FMT_JPEG;
inline constexpr std::uint32_t kV4l2Yuyv = V4L2_PIX_FMT_YUYV;

// "MJPG", "YUYV", ...: a fourcc for messages.
std::string fourcc_name(std::uint32_t fourcc);

// The format to ask the device for, from those it lists (VIDIOC_ENUM_FMT): MJPEG (or JPEG) first, which the
// USB bandwidth allows at full size and frame rate, then YUYV. nullopt when it offers neither.
std::optional<std::uint32_t> choose_pixel_format(const std::vector<std::uint32_t>& offered);

// The format the driver settled on (VIDIOC_S_FMT may change the size and the line pitch).
struct V4l2Format {
  std::uint32_t pixel_format = kV4l2Mjpeg;
  int width_px = 0;
  int height_px = 0;
  std::uint32_t bytes_per_line = 0;  // YUYV: at least 2 * width_px
};

// One dequeued buffer (its `bytesused` bytes) as an 8-bit BGR frame: MJPEG through common/image_codec.h (corrupt
// data refused), YUYV with cv::cvtColor. Throws CameraError naming `origin` for a short, damaged or
// wrongly sized frame.
cv::Mat decode_v4l2_frame(const V4l2Format& format, std::string_view bytes, const std::string& origin);

// When the sensor began exposing the buffer's frame, on std::chrono::steady_clock (CLOCK_MONOTONIC), from the
// driver's timestamp: a monotonic timestamp taken at the start of exposure is that moment, one taken at the end of
// the frame is a frame interval later. nullopt when the driver's timestamps are not monotonic (or absent).
std::optional<std::chrono::steady_clock::time_point> exposure_start(const v4l2_buffer& buffer,
                                                                    std::chrono::nanoseconds frame_interval);

// Whether a dequeued frame was exposed after the capture was requested: by its exposure start where the driver
// gives one; otherwise by how long the dequeue waited (a frame that was already queued comes back at once, one
// that had to wait for the sensor took about half a frame interval or more).
bool exposed_after_request(std::optional<std::chrono::steady_clock::time_point> exposed,
                           std::chrono::steady_clock::time_point requested_at,
                           std::chrono::steady_clock::duration waited, std::chrono::nanoseconds frame_interval);

// A buffer as the stream's capture thread dequeued it, its bytes copied before it was requeued.
struct V4l2StreamFrame {
  std::string bytes;                                             // `bytesused` of the buffer
  std::optional<std::chrono::steady_clock::time_point> exposed;  // exposure_start() of the buffer
  std::chrono::steady_clock::time_point dequeued_at;
  std::uint32_t driver_sequence = 0;  // v4l2_buffer.sequence: a gap is frames the driver dropped
};

struct V4l2StreamResult {
  std::vector<Snapshot> frames;  // oldest first
  int damaged = 0;               // not decodable (a USB hiccup): dropped
  int before_start = 0;          // exposed before the stream began (queued already): dropped
  std::uint32_t driver_dropped = 0;
};

// A stream's frames as snapshots: decoded (decode_v4l2_frame), exposed_at from the driver's timestamp or, where it
// has none, the dequeue time less one frame interval (the frame was complete by then); captured_at the dequeue
// time. Frames exposed before `started_at` are dropped; `sequence` (the camera's count) numbers the rest.
V4l2StreamResult v4l2_stream_snapshots(std::vector<V4l2StreamFrame> frames, const V4l2Format& format,
                                       std::chrono::steady_clock::time_point started_at,
                                       std::chrono::nanoseconds frame_interval, const std::string& origin,
                                       std::uint64_t& sequence);

// One frame's exposure in seconds from the driver's controls: V4L2_CID_EXPOSURE_ABSOLUTE (100 us units) when
// V4L2_CID_EXPOSURE_AUTO is manual or shutter priority (the exposure time fixed); 0 (unknown) when the exposure is
// automatic or a control could not be read (nullopt).
double v4l2_exposure_s(std::optional<std::int32_t> auto_mode, std::optional<std::int32_t> absolute_100us);

// Opens `device` (e.g. /dev/video0) as a camera. Throws CameraError ("v4l2:DEVICE: no such device ...",
// "v4l2:DEVICE: cannot open ...", or a format the device cannot deliver).
std::unique_ptr<Camera> open_v4l2_camera(const std::string& device, const CameraOptions& options);

}  // namespace layerscan::printer
