// A complete virtual printer for the job: the Marlin firmware behind a pty, the deposition model that turns its
// extrusion into a height field (with injected print defects), and the scanner head that renders the camera
// frames over it. `layerscan print --virtual`, `layerscan demo` and the defect benchmark all use it.
#pragma once

#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/printer/serial_port.h"
#include "layerscan/sim/deposition.h"
#include "layerscan/sim/snapshot_server.h"
#include "layerscan/sim/virtual_printer.h"
#include "layerscan/sim/virtual_scanner.h"
#include "layerscan/sim/virtual_stream_camera.h"

namespace layerscan::sim {

struct VirtualRigOptions {
  std::vector<PrintDefect> defects;
  std::string faults;  // protocol fault spec (virtual_printer.h); empty: the profile's
  std::optional<std::uint64_t> seed;
  std::optional<double> speedup;  // empty: the profile's virtual_printer.speedup
  bool clean_twin = false;        // also deposit without defects (ground truth for benchmarks)
  bool serve_snapshots = false;   // the camera is the HTTP snapshot URL of the scanner (exercises that path)
  std::filesystem::path executed_log;
  std::filesystem::path capture_log;  // one JSON line per frame (CaptureLog); empty: none
  // Over the profile's virtual_printer.first_move_delay_ms and virtual_printer.scanner's stream fields.
  std::optional<double> first_move_delay_ms;
  std::optional<VirtualStreamOptions> stream;
};

// Link settings for the virtual printer at a high speed-up with protocol faults on (the printer-link soak's):
// short reply and probe timeouts, so that a lost ok costs milliseconds rather than the real-printer 10 s.
printer::MarlinClient::Options fast_faulty_link_options();

class VirtualRig {
 public:
  VirtualRig(const ConfigNode& profile, const VirtualRigOptions& options);
  ~VirtualRig();
  VirtualRig(const VirtualRig&) = delete;
  VirtualRig& operator=(const VirtualRig&) = delete;

  printer::SerialPort& port() { return *port_; }
  // The streaming virtual camera, or with serve_snapshots the HTTP snapshot camera in front of it (no stream).
  printer::Camera& camera() { return camera_ ? *camera_ : *virtual_camera_; }
  VirtualStreamCamera& stream_camera() { return *virtual_camera_; }  // the one behind camera(), whatever serves it
  const DepositionModel& deposition() const { return *deposition_; }
  const DepositionModel* clean_deposition() const { return clean_.get(); }
  VirtualPrinterRunner& printer() { return *runner_; }  // also the sim/host clock mapping (host_time_of)
  double speedup() const { return speedup_; }
  // The speed-up while the camera streams (a sweep's pass): the time scale a host places its frames with.
  double sweep_speedup() const {
    const double streaming = virtual_camera_->options().speedup;
    return streaming > 0.0 ? streaming : speedup_;
  }
  std::string describe() const;  // "virtual printer on /dev/pts/3 (speed-up 300x)"

 private:
  double speedup_ = 1.0;
  std::unique_ptr<DepositionModel> deposition_;
  std::unique_ptr<DepositionModel> clean_;
  FanoutObserver fanout_;
  std::unique_ptr<VirtualScanner> scanner_;
  std::unique_ptr<CaptureLog> capture_log_;
  std::unique_ptr<VirtualPrinterRunner> runner_;
  std::unique_ptr<printer::SerialPort> port_;
  std::unique_ptr<VirtualStreamCamera> virtual_camera_;
  std::unique_ptr<SnapshotServer> server_;
  std::unique_ptr<printer::Camera> camera_;
};

}  // namespace layerscan::sim
