// The virtual scanner head as a streaming camera, for continuous sweeps (issue 17): the frames a real camera on a
// moving head would have delivered, each rendered where the head truly was while it was exposed.
//
// Time: the camera's frame clock runs in the virtual printer's simulated time (frame k starts its exposure at
// phase + k / frame_rate_hz; the phase is fixed by the seed), as do exposure, jitter and the firmware's moves; the
// frames' exposed_at are on the host's steady clock, through VirtualPrinterRunner::host_time_of(). frame_rate_hz()
// and exposure_s() are therefore in simulated time, the time the G-code's feedrates are in (at speed-up 1 both
// clocks agree; at speed-up s the host sees s times the frame rate).
//
// Rendering is lazy: stop_stream() renders every frame exposed since start_stream(), at the head's true position
// from the firmware's move history (position_at) plus the deposition model's current lost-steps offset, over the
// plastic deposited by the time stop_stream() is called. A head that moves during an exposure smears the stripe:
// the frame is the mean of blur_samples renders spread across the exposure (their noise averages too, so a moving
// frame is a little less noisy than a still one); a still head is rendered once, as capture() renders it.
#pragma once

#include <chrono>
#include <cstdint>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/printer/camera.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/virtual_printer.h"
#include "layerscan/sim/virtual_scanner.h"

namespace layerscan::sim {

struct VirtualStreamOptions {
  double frame_rate_hz = 30.0;       // frames per simulated second
  double exposure_ms = 8.0;          // simulated milliseconds; at most the frame period
  double timestamp_jitter_ms = 0.0;  // exposed_at is off by a uniform error within +-this (simulated ms)
  double drop_rate = 0.0;            // probability that a frame is never delivered
  int blur_samples = 3;              // renders averaged across the exposure of a moving head
  std::uint64_t seed = 1;            // frame phase, jitter and drops
  // The virtual printer's speed-up while the camera streams (0: unchanged): a sweep timed by the host's clock
  // needs the host's wake-ups to be short in printer time, which they are not at the thousandfold speed-ups that
  // make the printing in between quick (VirtualPrinterRunner::set_speedup).
  double speedup = 0.0;

  std::string check() const;
  // virtual_printer.scanner.{frame_rate_hz, exposure_ms, timestamp_jitter_ms, drop_rate, blur_samples, seed,
  // stream_speedup};
  // errors name file and field.
  static VirtualStreamOptions from_config(const ConfigNode& root);
};

// The truth behind one streamed frame (delivered or dropped), for tests and benchmarks: what a host placing the
// frame by its timestamp should recover.
struct StreamedFrame {
  std::uint64_t sequence = 0;
  double exposure_start_s = 0.0;  // simulated, without the timestamp jitter
  AxesPosition head;              // true nozzle position at the middle of the exposure (machine mm)
  bool moving = false;            // the head moved during the exposure
  bool dropped = false;
};

class VirtualStreamCamera final : public printer::Camera {
 public:
  // All must outlive the camera; `log` may be null.
  VirtualStreamCamera(VirtualScanner& scanner, const DepositionModel& deposition, VirtualPrinterRunner& runner,
                      VirtualStreamOptions options, CaptureLog* log = nullptr);

  // As the snapshot virtual camera: a frame at the head's current true position, origin "virtual".
  printer::Snapshot capture() override;
  std::string describe() const override { return "virtual"; }
  bool streams() const override { return true; }
  double frame_rate_hz() const override { return options_.frame_rate_hz; }
  double exposure_s() const override { return options_.exposure_ms / 1000.0; }
  void start_stream() override;
  // The frames whose exposure began in [start_stream(), stop_stream()], oldest first, origin "virtual stream".
  // Sequence numbers count every frame exposed, so a dropped frame leaves a gap. Throws CameraError without a
  // start_stream().
  std::vector<printer::Snapshot> stop_stream() override;

  const VirtualStreamOptions& options() const { return options_; }
  // The frames of the last stop_stream(), dropped ones included.
  std::vector<StreamedFrame> last_stream() const;

 private:
  AxesPosition head_at(const std::vector<PlannedMove>& moves, double t_s, std::uint64_t* command) const;
  cv::Mat render_exposure(const std::vector<PlannedMove>& moves, double start_s, StreamedFrame& frame,
                          std::uint64_t& command);

  VirtualScanner& scanner_;
  const DepositionModel& deposition_;
  VirtualPrinterRunner& runner_;
  VirtualStreamOptions options_;
  CaptureLog* log_;
  double phase_s_ = 0.0;  // when frame 0's exposure starts

  mutable std::mutex mutex_;
  std::uint64_t sequence_ = 0;
  std::optional<double> stream_started_s_;  // simulated
  double print_speedup_ = 0.0;              // to restore at stop_stream() (options_.speedup > 0)
  std::vector<StreamedFrame> last_stream_;
};

}  // namespace layerscan::sim
