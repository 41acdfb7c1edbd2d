// A virtual Marlin 2 printer: the firmware side of the serial protocol, a motion planner with feedrate and
// acceleration limits running on simulated time, homing, a simple thermal model, seeded protocol faults and
// an executed-command log. VirtualFirmware is pure (bytes in, bytes out, time advanced by the caller) so tests
// can drive it in-process; VirtualPrinterRunner puts it behind a pty on its own thread, like a real printer.
//
// Later pieces attach through FirmwareObserver: every executed command and every planned move (with its
// simulated start and end time) is reported, which is what a deposition model and a camera renderer need.
#pragma once

#include <array>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <deque>
#include <filesystem>
#include <fstream>
#include <memory>
#include <mutex>
#include <opencv2/core.hpp>
#include <optional>
#include <random>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/gcode/machine_state.h"
#include "layerscan/printer/serial_port.h"

namespace layerscan::sim {

// Seeded, reproducible protocol faults. Rates are probabilities per line (received or sent) or per command.
struct FaultOptions {
  double corrupt_received_rate = 0.0;   // a host->printer line gets one byte changed
  double corrupt_sent_rate = 0.0;       // a printer->host line gets one byte changed
  double drop_ok_rate = 0.0;            // an ok is never sent
  double duplicate_ok_rate = 0.0;       // an ok is sent twice
  double resend_without_ok_rate = 0.0;  // a Resend is not followed by its ok (1 = always, like some forks)
  double busy_storm_rate = 0.0;         // a command is answered by a burst of busy lines before its ok
  int busy_storm_lines = 40;
  double slow_read_rate = 0.0;             // after a received line the firmware stops reading for slow_read_ms
  double slow_read_ms = 30.0;              // real milliseconds (a stalled USB stack, not simulated time)
  std::optional<long long> reset_at_line;  // reboot (prints "start") when line N arrives
  std::optional<long long> halt_at_line;   // kill() ("Error:Printer halted") when line N arrives
  std::uint64_t seed = 1;

  void check() const;  // throws ConfigError
  bool any() const;
};

// "corrupt=0.01,drop_ok=0.01,dup_ok=0.005,resend_without_ok=1,busy_storm=0.002,slow_read=0.001,reset_at=500,
// halt_at=800,seed=7". Keys: corrupt (both ways), corrupt_in, corrupt_out, drop_ok, dup_ok, resend_without_ok,
// busy_storm, busy_storm_lines, slow_read, slow_read_ms, reset_at, halt_at, seed. Starts from `base`.
FaultOptions parse_fault_spec(std::string_view spec, FaultOptions base = {});

struct AxesPosition {
  double x_mm = 0.0;
  double y_mm = 0.0;
  double z_mm = 0.0;
  double e_mm = 0.0;
};

// A move as the planner executes it, in machine coordinates (the logical position with the G92 offsets applied;
// E as logical, which G92 E sets, as in Marlin). G2/G3 arcs are executed (and reported) as chords of at most
// Options::arc_segment_mm, as Marlin does.
//
// Motion: a trapezoid along the straight line from `from` to `to` (the XYZ length; E alone for an extruder-only
// move): from entry_speed_mm_s accelerating at acceleration_mm_s2 up to cruise_speed_mm_s, cruising, braking to
// exit_speed_mm_s; a move too short to reach its feedrate peaks at cruise_speed_mm_s. With a junction deviation
// (Options::junction_deviation_mm) consecutive queued moves pass their corners at speed, as Marlin's planner
// does; without, and wherever the planner runs dry (M400, a pause), each move runs from rest to rest. Homing runs
// at constant speed (acceleration_mm_s2 == 0). position_at() reads it.
struct PlannedMove {
  AxesPosition from;
  AxesPosition to;
  double feedrate_mm_s = 0.0;        // as commanded (F, or the homing/retraction feedrate)
  double cruise_speed_mm_s = 0.0;    // the top speed actually reached (feedrate %, axis limits, triangle peak)
  double acceleration_mm_s2 = 0.0;   // along the path; 0: constant speed from start to end
  double entry_speed_mm_s = 0.0;     // at start_s (the corner with the move before)
  double exit_speed_mm_s = 0.0;      // at end_s
  double nominal_speed_mm_s = 0.0;   // the fastest it may cruise (feedrate %, axis limits)
  double junction_limit_mm_s = 0.0;  // the fastest its entry corner may be passed (junction deviation)
  double start_s = 0.0;              // simulated time
  double end_s = 0.0;                // earlier than the profile's end when a reset or halt stopped the steppers
  bool homing = false;
  std::uint64_t command_index = 0;  // the executed command that caused it
};

// Where the head is at simulated time t_s during `move` (the trapezoid above); `from` before start_s, and the
// position reached at end_s after it.
AxesPosition position_at(const PlannedMove& move, double t_s);

struct ExecutedCommand {
  std::uint64_t index = 0;               // 1-based, in execution order
  std::optional<long long> line_number;  // N of the line, if it had one
  std::string command;                   // as executed (no N, no checksum, no comment)
  double time_s = 0.0;                   // simulated time when processing started
};

class FirmwareObserver {
 public:
  virtual ~FirmwareObserver() = default;
  virtual void on_command_executed(const ExecutedCommand& /*command*/) {}
  virtual void on_move(const PlannedMove& /*move*/) {}
  virtual void on_reset() {}
};

class VirtualFirmware {
 public:
  struct Options {
    // Machine (from the profile's "machine" section when present).
    std::array<double, 3> axis_length_mm{220.0, 220.0, 250.0};
    std::array<double, 4> max_feedrate_mm_s{500.0, 500.0, 5.0, 25.0};           // X Y Z E (M203)
    std::array<double, 4> max_acceleration_mm_s2{500.0, 500.0, 100.0, 5000.0};  // M201
    double print_acceleration_mm_s2 = 500.0;                                    // M204 P
    double travel_acceleration_mm_s2 = 500.0;                                   // M204 T
    double homing_feedrate_mm_s = 50.0;
    double firmware_retract_mm = 5.0;  // G10/G11
    double arc_segment_mm = 1.0;       // G2/G3 run as chords this long at most (Marlin's MM_PER_ARC_SEGMENT)
    // Marlin's JUNCTION_DEVIATION_MM: how fast queued moves pass their corners (planner.cpp, the junction speed
    // from the angle between the moves' unit vectors and the acceleration). 0: every move from rest to rest.
    double junction_deviation_mm = 0.0;
    // A move planned while the planner is idle starts this much later (simulated seconds), as in Marlin: its
    // planner holds the first block of an empty queue for BLOCK_DELAY_FOR_1ST_MOVE (100 ms) so that more moves can
    // join it, and delivers it at once when 3 moves are queued (planner.cpp, delay_before_delivering).
    double first_move_delay_s = 0.1;
    std::size_t move_history_size = 4096;  // planned moves kept for moves_between() (the oldest are dropped)
    // Protocol (Marlin defaults).
    int command_buffer_size = 4;   // BUFSIZE
    int planner_buffer_size = 16;  // BLOCK_BUFFER_SIZE
    bool advanced_ok = false;      // "ok N.. P.. B.."
    double busy_interval_s = 2.0;  // HOST_KEEPALIVE interval, simulated seconds
    // Thermal model: heating at a bounded rate, first-order cooling towards ambient.
    double ambient_c = 20.0;
    double hotend_heating_c_per_s = 3.0;
    double bed_heating_c_per_s = 1.0;
    double cooling_time_constant_s = 60.0;
    double temperature_window_c = 1.0;  // M109/M190 done when within this of the target
    FaultOptions faults;

    void check() const;  // throws ConfigError
  };

  explicit VirtualFirmware(Options options);

  // Bytes from the host. Processing happens in advance().
  void receive(std::string_view bytes);
  // Runs the firmware up to simulated time `now_s` (monotonic).
  void advance(double now_s);
  // Bytes for the host produced so far (faults already applied).
  std::string take_output();
  // When the firmware next wants to run even without input (simulated seconds); infinity when idle.
  double next_event_s() const;
  // A slow-read fault asks the transport to stop reading for this many real milliseconds.
  std::optional<double> take_read_pause_ms();
  // Boot banner ("start", version echo). Called once by the runner when it starts; again on reset.
  void boot();

  void set_observer(FirmwareObserver* observer) { observer_ = observer; }
  // Executed commands as JSON lines are appended to this stream (flushed per line) when set.
  void set_executed_log(std::ostream* stream) { executed_log_ = stream; }

  const std::vector<ExecutedCommand>& executed() const { return executed_; }
  // The planned moves (the last move_history_size) that run at some time in [from_s, to_s], oldest first; with
  // position_at() they give the head's position at any simulated time they cover.
  std::vector<PlannedMove> moves_between(double from_s, double to_s) const;
  // What the emergency parser acted on as it arrived (M108, M112), ahead of the queue; time_s is when.
  const std::vector<ExecutedCommand>& emergency_commands() const { return emergency_commands_; }
  // True while a planned move is still running at the current simulated time (the head is moving).
  bool in_motion() const { return planner_end_s() > now_s_; }
  AxesPosition logical_position() const;
  double hotend_c() const { return hotend_c_; }
  double bed_c() const { return bed_c_; }
  bool halted() const { return halted_; }
  bool homed() const { return homed_; }
  double now_s() const { return now_s_; }

  // What the fault injector did and what the firmware saw (for soak tables).
  struct Statistics {
    std::uint64_t lines_received = 0;
    std::uint64_t received_lines_corrupted = 0;
    std::uint64_t sent_lines_corrupted = 0;
    std::uint64_t oks_dropped = 0;
    std::uint64_t oks_duplicated = 0;
    std::uint64_t resends_without_ok = 0;
    std::uint64_t busy_storms = 0;
    std::uint64_t slow_reads = 0;
    std::uint64_t resends_requested = 0;
    std::uint64_t checksum_errors = 0;
    std::uint64_t line_number_errors = 0;
    std::uint64_t unknown_commands = 0;
    std::uint64_t resets = 0;
    std::uint64_t halts = 0;
    std::uint64_t lines_received_after_stop = 0;  // numbered lines that arrived after a reset or halt
    std::uint64_t heating_waits_broken = 0;       // M109/M190 waits ended by M108 (Marlin: wait_for_heatup = false)
  };
  const Statistics& statistics() const { return statistics_; }
  // One line on what the firmware is doing (waiting for what, queue and planner, time): for diagnosing stalls.
  std::string describe_state() const;

 private:
  struct QueuedCommand {
    std::optional<long long> line_number;
    std::string command;
  };
  enum class Wait { kNone, kPlannerSlot, kPlannerEmpty, kDwell, kHeatingHotend, kHeatingBed, kHoming };

  void read_lines();
  void accept_line(std::string line);
  void line_error(const std::string& message);
  void process_queue();
  bool start_command(const QueuedCommand& queued);  // false while blocked
  void log_started_command(const QueuedCommand& queued);
  bool reject_unknown_command(const std::string& command);  // true: done
  bool block_command(Wait wait, double until_s);            // false: blocked
  bool start_g_command(const gcode::Line& line, const std::string& command, double dwell_before);
  bool start_m_command(const gcode::Line& line, const std::string& command, double dwell_before);
  void plan_firmware_retraction(const gcode::Line& line);
  bool start_homing(const gcode::Line& line);
  bool start_temperature_command(const gcode::Line& line);
  void answer_query(const gcode::Line& line);
  void apply_motion_setting(const gcode::Line& line);
  bool continue_blocked();
  void finish_command();
  void execute_move(const std::string& command, bool homing);
  void plan_move(const AxesPosition& from, const AxesPosition& to, double speed, bool travel, bool homing);
  void update_thermal(double now_s);
  void emit(std::string line);
  void send_ok(std::string extra = {});
  void do_reset();
  void do_halt(const std::string& reason);
  std::string temperature_report() const;
  std::string position_report() const;
  double planner_end_s() const;
  int planner_free() const;
  // The move's nominal speed and acceleration, and its trapezoid from rest to rest timed from start_s; false for a
  // null move.
  bool profile_move(PlannedMove& move, bool travel) const;
  // The planner's moves not started yet, re-planned with their corner speeds (junction_deviation_mm > 0).
  void replan_corners();
  double next_move_start_s() const;             // planner_end_s(), plus the first-move delay when the planner is idle
  void queue_planned(const PlannedMove& move);  // into the planner and the history; tells the observer
  void stop_planned_moves();                    // a reset or halt: the moves end now, where the head is
  bool chance(double rate) { return rate > 0.0 && uniform_(random_) < rate; }
  std::string corrupt(std::string line);
  void apply_motion(const gcode::Line& line, bool as_line = false);  // as_line: an arc taken to its end point
  AxesPosition machine_position() const;  // the head on the machine (logical + G92 offset); E as logical
  void reset_motion();

  Options options_;
  FirmwareObserver* observer_ = nullptr;
  std::ostream* executed_log_ = nullptr;
  std::mt19937_64 random_;
  std::uniform_real_distribution<double> uniform_{0.0, 1.0};

  double now_s_ = 0.0;
  std::string input_;  // received, not yet assembled into lines (models the RX buffer and the OS)
  std::string output_;
  std::deque<QueuedCommand> queue_;
  long long last_line_number_ = 0;
  std::optional<double> read_pause_ms_;

  // The modal G-code state (G90/G91, M82/M83, G92, G20/G21, feedrate) and the logical position: a gcode::Machine
  // fed the commands that change them, as Marlin's parser does. Software endstops are applied here.
  gcode::Machine motion_;
  std::deque<PlannedMove> planner_;
  std::deque<PlannedMove> history_;  // the last move_history_size planned moves, the planner's at its end
  bool homed_ = false;
  double feedrate_percent_ = 100.0;

  Wait wait_ = Wait::kNone;
  double wait_until_s_ = 0.0;
  double next_busy_s_ = 0.0;
  double next_temperature_report_s_ = 0.0;
  bool current_started_ = false;  // the queue's front command has been started (and logged)

  double hotend_c_ = 20.0;
  double hotend_target_c_ = 0.0;
  double bed_c_ = 20.0;
  double bed_target_c_ = 0.0;
  bool wait_for_cooling_ = false;  // M109/M190 R waits for cooling too; S only waits while heating
  double thermal_updated_s_ = 0.0;
  double autoreport_interval_s_ = 0.0;
  double next_autoreport_s_ = 0.0;

  bool halted_ = false;
  bool stopped_by_fault_ = false;
  std::vector<ExecutedCommand> executed_;
  std::vector<ExecutedCommand> emergency_commands_;
  bool heating_wait_broken_ = false;  // an M108 arrived during the current heating wait
  Statistics statistics_;
};

// Reads the profile: "virtual_printer" (timing, buffers, thermal model, default faults) and the machine
// limits of "machine" when present. Unknown fields are ignored; present fields are validated.
VirtualFirmware::Options virtual_firmware_options_from_config(const ConfigNode& root);

// The firmware behind a pty, on its own thread, with simulated time running `speedup` times real time.
class VirtualPrinterRunner {
 public:
  struct Options {
    VirtualFirmware::Options firmware;
    double speedup = 1.0;
    std::filesystem::path executed_log_path;  // JSON lines; empty: kept in memory only
    std::filesystem::path symlink_path;       // e.g. /tmp/printer; empty: none
  };

  explicit VirtualPrinterRunner(Options options, FirmwareObserver* observer = nullptr);
  ~VirtualPrinterRunner();  // stops the thread
  VirtualPrinterRunner(const VirtualPrinterRunner&) = delete;
  VirtualPrinterRunner& operator=(const VirtualPrinterRunner&) = delete;

  const std::string& slave_path() const { return pty_.slave_path(); }
  void stop();
  double speedup() const;
  // From now on simulated time runs at this speed-up; the clocks stay continuous. A sweep runs slower than the
  // print around it (VirtualStreamOptions::speedup): at 2000x the thread's wake-ups alone would be 100 ms of
  // printer time, at 10x 1 ms.
  void set_speedup(double speedup);
  // Simulated time runs from the runner's start at `speedup` times the host's steady clock: the two clocks
  // mapped onto each other (exact inverses of each other) as the speed-up is now, so a time before the last
  // set_speedup() maps with the speed-up since.
  std::chrono::steady_clock::time_point host_time_of(double sim_s) const;
  double sim_time_of(std::chrono::steady_clock::time_point host_time) const;
  // VirtualFirmware::moves_between() under the lock.
  std::vector<PlannedMove> moves_between(double from_s, double to_s) const;
  // A consistent copy taken under the runner's lock.
  std::vector<ExecutedCommand> executed() const;
  VirtualFirmware::Statistics statistics() const;
  AxesPosition logical_position() const;
  std::vector<ExecutedCommand> emergency_commands() const;
  // Under the lock: how many commands have started, and whether the head is moving now (for capture logs).
  std::size_t executed_count() const;
  bool in_motion() const;
  bool halted() const;
  // An error that ended the runner thread, if any.
  std::string failure() const;
  std::string describe_state() const;  // VirtualFirmware::describe_state() under the lock

 private:
  void run();

  Options options_;
  const std::chrono::steady_clock::time_point started_ = std::chrono::steady_clock::now();  // simulated time 0
  // The clock mapping: simulated anchor_sim_ s at anchor_host_, speedup_ from there.
  mutable std::mutex clock_mutex_;
  std::chrono::steady_clock::time_point anchor_host_ = started_;
  double anchor_sim_ = 0.0;
  double speedup_ = 1.0;
  printer::Pty pty_;
  std::ofstream executed_log_;
  mutable std::mutex mutex_;
  VirtualFirmware firmware_;
  std::atomic<bool> stop_{false};
  std::string failure_;
  std::thread thread_;
};

class CaptureLog;
class DepositionModel;
class VirtualScanner;

// A frame of the scanner head at the head's true position; with a log, recorded with the firmware's state
// (virtual_scanner.h).
cv::Mat render_frame(VirtualScanner& scanner, const DepositionModel& deposition, const VirtualPrinterRunner& runner,
                     CaptureLog* log);

}  // namespace layerscan::sim
