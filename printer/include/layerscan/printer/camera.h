// Cameras: one interface, five sources.
//   v4l2:/dev/video0            a USB camera, through V4L2 directly (MJPEG or YUYV; v4l2.h); streams
//   http://host:port/?action=stream, http://host:port/stream
//                               an MJPEG stream (mjpg-streamer / ustreamer; mjpeg_stream.h); streams
//   http://host:port/...        any other HTTP URL: a snapshot URL (mjpg-streamer `?action=snapshot`, ustreamer
//                               `/snapshot`); snapshots only
//   folder:DIR                  the frames of a folder, in natural order (replaying a capture)
//   virtual                     a renderer supplied by the caller (sim/'s virtual scanner head)
// A snapshot must show the scene after the motion that preceded the call: capture() is only called once the
// head stands still, and sources that buffer (V4L2) drain their buffer first.
#pragma once

#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "layerscan/common/error.h"

namespace layerscan::printer {

struct Snapshot {
  cv::Mat image;  // 8-bit BGR or grey
  std::chrono::steady_clock::time_point captured_at;
  std::uint64_t sequence = 0;  // counts captures of this camera from 1
  std::string origin;          // file name, URL or device the frame came from
  // V4L2: when the sensor began exposing the frame, from the driver's timestamp (same clock as captured_at);
  // the clock's epoch (time_point{}) when the source does not say.
  std::chrono::steady_clock::time_point exposed_at{};
};

class Camera {
 public:
  virtual ~Camera() = default;
  // A frame exposed after this call began. Throws CameraError naming the source.
  virtual Snapshot capture() = 0;
  // The spec this camera was opened from, for messages and reports.
  virtual std::string describe() const = 0;

  // Streaming, for continuous sweeps: every frame the camera exposes between start_stream() and stop_stream(),
  // at its native rate, each with exposed_at (start of exposure) on the host's steady clock. Cameras that cannot
  // (HTTP snapshots, folders) say so with streams() == false, and the scan falls back to stepped snapshots.
  virtual bool streams() const { return false; }
  virtual double frame_rate_hz() const { return 0.0; }
  // How long one frame's exposure lasts (seconds; 0 when unknown): the motion blur of a sweep is speed x this.
  virtual double exposure_s() const { return 0.0; }
  // Throws CameraError when the camera does not stream or the stream cannot start.
  virtual void start_stream();
  // Stops the stream; the frames exposed since start_stream(), oldest first (dropped frames are simply absent).
  virtual std::vector<Snapshot> stop_stream();
};

// A stream that broke off (the server closed or stalled, sent what cannot be framed or decoded): what() names the
// camera and why; the frames received before it are kept.
class StreamInterrupted : public CameraError {
 public:
  StreamInterrupted(const std::string& what, std::vector<Snapshot> frames)
      : CameraError(what), frames_(std::move(frames)) {}
  const std::vector<Snapshot>& frames() const { return frames_; }

 private:
  std::vector<Snapshot> frames_;
};

struct CameraOptions {
  int width_px = 640;  // requested (V4L2); HTTP and folder frames must have this size when check_size
  int height_px = 480;
  bool check_size = true;
  double exposure = -1.0;  // V4L2: fixed exposure in the driver's units where it allows; < 0 keeps auto
  int drain_frames = 8;    // V4L2: frames dropped at most to get past the driver's buffer
  std::chrono::milliseconds timeout{
      3000};  // HTTP request timeout and longest stall; V4L2: the longest wait for a frame
  // Streams whose source does not say: the frame rate (0: measured from the stream) and how long one frame's
  // exposure lasts (0: unknown). V4L2 takes the driver's frame interval, and its exposure where fixed.
  double frame_rate_hz = 0.0;
  double exposure_ms = 0.0;
  // HTTP streams: the least delay from the end of a frame's exposure to its arrival here. About one frame time at
  // 30 fps for the sensor's readout and the USB transfer of the JPEG, plus a few ms for the server and the LAN
  // (argued, not measured: no camera here). A wrong constant shifts every frame alike; the sweep's motion-delay
  // check (daemon/sweep_timing) absorbs that only partly, so measure it for a camera that sweeps.
  std::chrono::milliseconds stream_latency{40};

  std::string check() const;
};

// Renders a frame of the virtual scanner at the head's current position.
using FrameRenderer = std::function<cv::Mat()>;

// Opens a camera from its spec (see the top of this file). `renderer` is required for "virtual".
// Throws CameraError (unknown spec, device absent, folder empty, ...).
std::unique_ptr<Camera> open_camera(const std::string& spec, const CameraOptions& options, FrameRenderer renderer = {});

}  // namespace layerscan::printer
