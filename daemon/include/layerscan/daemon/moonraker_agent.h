// `layerscan serve --moonraker unix:PATH`: layerscan as a Moonraker agent for a Klipper printer (hold mode).
//
// Klipper prints the file from its virtual SD card; layerscan.cfg's LAYERSCAN_LAYER macro, one line in the
// slicer's layer-change G-code, holds the print where the daemon asked for a scan (integrations/klipper/README.md):
//
//   agent connects        identify as an agent, register the remote method "layerscan_hold", subscribe to
//                         print_stats and virtual_sdcard, arm the macros (_LAYERSCAN.armed)
//   a print starts        read the file Klipper prints (virtual_sdcard.file_path) and the STL beside it, hand both
//                         to this service as a bridge job (the same API the OctoPrint plugin uses), and tell the
//                         macros the byte offset from which the first layer change holds (_LAYERSCAN.next_hold)
//   LAYERSCAN_LAYER holds base PAUSE, SAVE_GCODE_STATE, retract, lift, watchdog, M400, then calls layerscan_hold
//                         with virtual_sdcard.file_position
//   the daemon scans      each step's moves + M400 through printer.gcode.script (feeding the watchdog),
//                         toolhead.position, capture; scan_done; then _LAYERSCAN_RESUME (back to the saved position,
//                         un-retract, RESTORE_GCODE_STATE, base RESUME) and the next hold's offset
//   the print ends        finish the bridge job (its report), disarm the offsets
//
// The pure parts (byte offsets, hold windows, which of a block's lines run in a hold) are public for tests.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <utility>
#include <vector>

namespace layerscan::daemon {

// Where each line of `text` starts, in bytes, as Klipper's virtual_sdcard counts file_position (lines split at
// '\n' only; a '\r' belongs to its line). offsets[0] is line 1.
std::vector<std::int64_t> line_offsets(const std::string& text);

// One planned scan as the layer-change macro meets it: a call at file position P runs this scan when
// from_byte <= P < until_byte, i.e. after the scanned layer's last line and before the next layer's first
// extrusion.
struct HoldWindow {
  int layer = -1;  // the bridge's layer index (-1: the reference bed scan)
  std::size_t before_line = 0;
  std::int64_t from_byte = 0;   // the start of before_line
  std::int64_t until_byte = 0;  // the start of the first extruding move (G0/G1/G2/G3 with X or Y and E) at or after it
};

// The windows of the bridge job's scans (its "scans" array: layer, before_line), in file order. Throws
// ConfigError when a before_line lies beyond the file.
std::vector<HoldWindow> hold_windows(const std::string& text, const nlohmann::json& scans);

// A block step's commands as they run inside a hold: the macro has already retracted and lifted, and its resume
// un-retracts and restores the modes, so the planner's retract (E-only moves) and extruder modes (M82/M83) go.
std::vector<std::string> hold_step_commands(const std::vector<std::string>& commands);

struct MoonrakerAgentOptions {
  std::string address;            // unix:PATH of Moonraker's socket
  std::string service_url;        // this service, e.g. http://127.0.0.1:8080
  std::string api_key;            // its API key
  double reconnect_s = 5.0;       // between attempts to reach Moonraker
  double script_timeout_s = 600;  // one printer.gcode.script (a step's moves + M400; slow under simulavr)
  std::string scan;               // bridge job schedule ("" : the service's default)
  std::string on_defect;          // "" : continue
  // How the macros call the daemon: "remote" (agent remote methods, Moonraker >= v0.9), "respond" (RESPOND
  // PREFIX=layerscan_call lines the agent reads from notify_gcode_response: older Moonraker), or "auto" (remote
  // where Moonraker registers it, else respond).
  std::string calls = "auto";
};

// A macro's call written as a RESPOND line ("layerscan_call METHOD key=value ..."): its method and parameters
// (integers, numbers, else strings); nullopt for any other line.
std::optional<std::pair<std::string, nlohmann::json>> parse_respond_call(const std::string& line);

class MoonrakerAgent {
 public:
  explicit MoonrakerAgent(MoonrakerAgentOptions options);
  ~MoonrakerAgent();
  MoonrakerAgent(const MoonrakerAgent&) = delete;
  MoonrakerAgent& operator=(const MoonrakerAgent&) = delete;

  // Runs until `stop` is raised: connects (and reconnects), follows prints, answers holds.
  void run(const std::atomic<bool>& stop);
  // Closes the link to Moonraker, so that a call under way (a long block) ends now; from any thread.
  void interrupt();

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace layerscan::daemon
