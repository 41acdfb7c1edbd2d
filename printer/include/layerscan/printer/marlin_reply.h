// What Marlin-like firmware says, parsed defensively. Nothing from the printer carries a checksum, so every
// reply is treated as possibly corrupted: a line is classified only when it matches a known form exactly
// enough; anything else is Kind::kOther (printable) or Kind::kGarbage (control bytes or bad encoding).
#pragma once

#include <optional>
#include <string>
#include <string_view>
#include <vector>

namespace layerscan::printer {

struct TemperatureReading {
  std::string sensor;  // "T", "T0", "B", "C" (chamber) ...
  double current_c = 0.0;
  std::optional<double> target_c;
};

struct PositionReport {  // M114: "X:10.00 Y:20.00 Z:0.30 E:1.00 Count X:800 Y:1600 Z:120"
  double x_mm = 0.0;
  double y_mm = 0.0;
  double z_mm = 0.0;
  double e_mm = 0.0;
};

struct MarlinReply {
  enum class Kind {
    kOk,           // "ok", "ok T:..", "ok N12 P15 B3" (ADVANCED_OK)
    kResend,       // "Resend: 12", "Resend:12", "rs 12", "rs N12"
    kBusy,         // "echo:busy: processing" / "busy: paused for user" (HOST_KEEPALIVE)
    kWait,         // "wait": idle firmware with nothing to do (some forks)
    kStart,        // "start": the firmware (re)booted
    kError,        // "Error:..." (halted says whether the firmware stopped for good)
    kEcho,         // "echo:..." (unknown_command is set for "echo:Unknown command: ...")
    kAction,       // "//action:pause" host action commands
    kTemperature,  // an unsolicited report (M105 reply without kOk, M155 auto-report, M109 wait output)
    kPosition,     // an M114 report
    kOther,        // printable but unrecognised ("FIRMWARE_NAME:...", "Marlin 2.1", ...)
    kGarbage,      // control characters or invalid bytes: a corrupted line
  };
  Kind kind = Kind::kOther;
  std::string text;  // the line as received, without CR/LF

  // ok with ADVANCED_OK fields; and temperatures when the ok carries an M105 answer.
  std::optional<long long> ok_line_number;  // N: last line number the firmware received
  std::optional<int> ok_planner_free;       // P: free planner blocks
  std::optional<int> ok_buffer_free;        // B: free command buffer slots
  std::vector<TemperatureReading> temperatures;

  long long resend_line = 0;  // resend: the line number requested
  // error: "Last Line: N" when the message has it; halted for "Printer halted", "kill() called", "stopped".
  std::optional<long long> last_line;
  bool halted = false;
  bool unknown_command = false;  // echo:Unknown command
  std::string action;            // action: "pause", "resume", "cancel", "notification Hello" ...
  std::optional<PositionReport> position;
};

MarlinReply parse_marlin_reply(std::string_view line);

// Temperature fields of a report ("T:200.1 /200.0 B:60.0 /60.0 @:127 B@:0"); empty when there are none.
std::vector<TemperatureReading> parse_temperatures(std::string_view text);

// Splits the byte stream from the printer into lines (LF; a CR before it is dropped; NUL bytes too). A partial
// line stays buffered until its end arrives; a runaway line longer than max_line_bytes is cut there and
// delivered (it will parse as other/garbage) so a noisy link cannot grow memory without bound.
class LineSplitter {
 public:
  explicit LineSplitter(std::size_t max_line_bytes = 512) : max_line_bytes_(max_line_bytes) {}
  // Appends bytes and returns the lines completed by them.
  std::vector<std::string> feed(std::string_view bytes);
  const std::string& partial() const { return partial_; }
  void clear() { partial_.clear(); }

 private:
  std::size_t max_line_bytes_;
  std::string partial_;
};

}  // namespace layerscan::printer
