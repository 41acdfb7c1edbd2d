// The proxy engine: sits between an existing printer host and the printer. The host talks to a pty as if it were
// the printer (printer::HostLink answers it like Marlin); its lines go on to the real printer through
// printer::MarlinClient with layerscan's own numbering, and each host line is acknowledged only once the printer
// has accepted it. Layer changes are found in the host's (comment-stripped) stream geometrically; before the line
// that starts a new layer the host's lines are held while a scan block runs, with a snapshot at each step. The
// finished part is scanned when the host's end code turns the hotend off. A host that forwards @layerscan markers
// (a file injected beforehand) has its blocks used instead.
//
// Output folder: layers/NNNN/step_MMM.png, scans.json (every snapshot with its camera pose), injected.gcode (the
// blocks as sent) and, from write_records(), forwarded.jsonl (every command sent to the printer, in order, with its
// source: host, scan or layerscan).
#pragma once

#include <atomic>
#include <filesystem>
#include <memory>
#include <string>

#include "layerscan/common/config.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/serial_port.h"

namespace layerscan::daemon {

struct ProxyOptions {
  std::filesystem::path out = "proxy-scans";
  std::string scan = "profile";         // which layers, as `print --scan` (profile: the profile's schedule)
  double position_tolerance_mm = 0.05;  // largest M114 distance from a planned snapshot position
  bool fast_link = false;               // a simulated printer: a lost ok is noticed after 0.3 s of real time, not ten
};

class Proxy {
 public:
  // `profile`: the machine and scan_plan sections. Creates the output folder. Throws ConfigError for a bad plan.
  Proxy(const ProxyOptions& options, const ConfigNode& profile, printer::SerialPort& printer_port,
        printer::Camera& camera, printer::SerialPort& host_port, const std::atomic<bool>& stop);
  ~Proxy();
  Proxy(const Proxy&) = delete;
  Proxy& operator=(const Proxy&) = delete;

  void connect();  // to the printer
  // Serves the host until `stop`. Throws SerialError when the printer link fails.
  void run();
  void write_records() const;  // forwarded.jsonl
  std::string summary() const;

 private:
  class Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace layerscan::daemon
