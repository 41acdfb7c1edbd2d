// The firmware side of the Marlin serial protocol, towards a host (OctoPrint, Printrun, Repetier) that believes it
// talks to a printer: what `layerscan proxy` shows on its pty. It answers exactly as sim::VirtualFirmware (and Marlin)
// does: numbered lines must carry N = last + 1 and a matching checksum, else "Error:<why>, Last Line: L",
// "Resend: L+1", "ok" and the rest of the input is dropped; M110 sets the line number; unnumbered lines are taken
// as they are. Accepted commands wait in order for the owner, which sends each one's ok once the real printer has
// accepted the command, so flow control passes through and the host can never overrun the printer.
//
// Single-threaded like MarlinClient: the owner calls poll() in its loop.
#pragma once

#include <chrono>
#include <cstdint>
#include <deque>
#include <optional>
#include <string>
#include <string_view>

#include "layerscan/printer/marlin_reply.h"
#include "layerscan/printer/serial_port.h"

namespace layerscan::printer {

struct HostCommand {
  std::optional<long long> line_number;  // the host's N (its numbering, never the printer's)
  std::string command;                   // comment stripped, trimmed, without N and checksum
  bool is_m110 = false;                  // handled here (line numbering); the owner only acknowledges it
  bool is_emergency = false;             // M112: act at once, whatever is queued
};

struct HostLinkStatistics {
  std::uint64_t lines_received = 0;
  std::uint64_t commands_accepted = 0;
  std::uint64_t checksum_errors = 0;
  std::uint64_t line_number_errors = 0;
  std::uint64_t resends_requested = 0;
  std::uint64_t oks_sent = 0;
  std::uint64_t lines_dropped_after_error = 0;  // input discarded after a rejected line, as Marlin does
};

class HostLink {
 public:
  // The port is the firmware end of the host's link (e.g. a Pty master); it must outlive the link.
  explicit HostLink(SerialPort& port);

  // Reads what the host sent (waiting up to `timeout` for the first byte), answers bad lines and queues the
  // accepted ones. Throws SerialError when the link is gone.
  void poll(std::chrono::milliseconds timeout);
  bool has_command() const { return !commands_.empty(); }
  HostCommand take_command();

  // "ok", or "ok <extra>" (an M105 answer: "ok T:210.0 /210.0 B:60.0 /60.0").
  void acknowledge(std::string_view extra = {});
  // Any other line for the host: "echo:busy: processing", "//action:pause", an M114 report.
  void send(std::string_view line);

  long long last_line_number() const { return last_line_number_; }
  const HostLinkStatistics& statistics() const { return statistics_; }

 private:
  void accept(std::string raw);
  void reject(const std::string& reason);

  SerialPort& port_;
  LineSplitter splitter_;
  std::deque<std::string> unread_;  // lines split off but not looked at yet (dropped after an error)
  std::deque<HostCommand> commands_;
  long long last_line_number_ = 0;
  HostLinkStatistics statistics_;
};

// "T:210.00 /210.00 B:60.00 /60.00" from readings, as Marlin prints them after "ok " for M105.
std::string format_temperatures(const std::vector<TemperatureReading>& readings);

}  // namespace layerscan::printer
