// The host side of the Marlin serial protocol.
//
// Design: a single-threaded poll loop. The thread that owns a MarlinClient (e.g. the job thread) drives it:
// enqueue() adds commands, poll() transmits what flow control allows, reads and interprets replies and
// handles timeouts; wait_for()/stream()/synchronize_motion() loop over poll(). There are no background threads
// and no globals, so every protocol decision happens in one place and in a reproducible order. The one
// cross-thread entry is emergency_stop(), which writes M112 straight to the port (the port serialises writes)
// and makes the owner's next poll() fail.
//
// Exactly-once delivery rests on the firmware: every line carries N and a checksum, and Marlin executes line N
// only right after N-1. The host's bookkeeping (ok counting, probes) only decides *when* to send; whenever it
// guesses wrong the firmware answers with a Resend that the host honours from its history. A condition the
// host cannot resolve without guessing (reset, halt, implausible or endless resend requests, silence, nothing
// but unreadable replies: only a valid reply counts as a sign of life) stops the job with a SerialError that
// says what happened at which line.
#pragma once

#include <atomic>
#include <chrono>
#include <cstdint>
#include <deque>
#include <functional>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/printer/marlin_reply.h"
#include "layerscan/printer/serial_port.h"

namespace layerscan::printer {

enum class CommandOrigin {
  kJob,    // a line of the G-code being printed
  kHost,   // sent by layerscan itself (M110 reset, motion sync, user commands)
  kProbe,  // M105 sent after a stall to find out whether the printer is alive
};
const char* to_string(CommandOrigin origin);

// One entry of the command log: what was queued, sent (how often) and acknowledged, in order.
struct CommandRecord {
  enum class State { kQueued, kSent, kAcknowledged, kDropped };
  std::uint64_t id = 0;  // 1-based, in enqueue order
  std::string command;   // the command as sent (comment stripped)
  CommandOrigin origin = CommandOrigin::kHost;
  std::optional<long long> line_number;  // assigned at the first transmission
  int times_sent = 0;                    // > 1 after resends
  State state = State::kQueued;
  double first_sent_s = 0.0;  // seconds since the client was created
  double acknowledged_s = 0.0;
};

struct MarlinClientStatistics {
  std::uint64_t lines_transmitted = 0;  // including retransmissions
  std::uint64_t resends_honoured = 0;
  std::uint64_t lines_retransmitted = 0;
  std::uint64_t duplicate_resends_ignored = 0;  // the repeats that follow Marlin's buffer flush
  std::uint64_t corrupted_resends_ignored = 0;  // contradicted by the "Last Line:" of the error just before
  std::uint64_t oks = 0;
  std::uint64_t oks_after_resend_swallowed = 0;
  std::uint64_t unexpected_oks = 0;  // an ok with nothing in flight (a duplicated ok)
  std::uint64_t busy_lines = 0;
  std::uint64_t garbage_lines = 0;  // unparseable replies (corruption on the way back)
  std::uint64_t unknown_command_echoes = 0;
  std::uint64_t stalls = 0;  // reply timeouts that led to an M105 probe
  std::uint64_t probes_sent = 0;
  std::uint64_t temperature_reports = 0;
  std::uint64_t position_reports = 0;
  std::uint64_t heating_wait_breaks_sent = 0;  // M108s sent to end a heating wait on cancel
};

struct StreamResult {
  std::uint64_t commands_sent = 0;               // job commands (non-empty lines)
  std::uint64_t lines_skipped = 0;               // blank and comment-only lines of the input
  std::optional<PositionReport> final_position;  // from the closing M400 + M114
  double duration_s = 0.0;
  // On the client's clock (SteadyClock below): when the batch's first command first went out, and, with
  // synchronize, when the closing M400 was acknowledged, i.e. when the firmware's motion had ended. A sweep
  // places its frames between the two.
  std::optional<std::chrono::steady_clock::time_point> first_sent_at;
  std::optional<std::chrono::steady_clock::time_point> settled_at;
};

struct StreamCallbacks {
  // Called now and then while acknowledgements come in, and at the end: (acknowledged, total).
  std::function<void(std::uint64_t, std::uint64_t)> progress;
  // When set and true, queued job lines are dropped and the stream ends after the lines in flight; a heating
  // wait among them is ended with M108 (break_heating_wait()).
  const std::atomic<bool>* cancel = nullptr;
  // End with synchronize_motion() (M400 + M114). Off: return once every line is acknowledged, i.e. buffered
  // by the firmware, so the next batch follows without the head stopping.
  bool synchronize = true;
  // Called with every new temperature report as it arrives (an M109/M190 wait prints one a second).
  std::function<void(const std::vector<TemperatureReading>&)> temperatures;
};

// Where the client reads the time. Every timeout and the command log's times come from it, so tests can pass a
// clock they advance themselves and make the client's timing decisions independent of the machine's load.
class SteadyClock {
 public:
  using time_point = std::chrono::steady_clock::time_point;
  virtual ~SteadyClock() = default;
  virtual time_point now() const = 0;
};

class MarlinClient {
 public:
  struct Options {
    int window = 1;  // commands in flight; more than 1 only pays off with ADVANCED_OK firmware
    // Silence longer than the stall timeout means a lost reply: an M105 probe goes out. The stall timeout follows
    // the link: round_trip_factor x the 99th percentile of its recent silences that ended in a reply, within
    // [min_reply_timeout, reply_timeout]; reply_timeout alone until 8 replies were timed, or when it is below
    // min_reply_timeout.
    std::chrono::milliseconds reply_timeout{10000};
    std::chrono::milliseconds min_reply_timeout{250};
    double round_trip_factor = 4.0;
    // Silence allowed for the commands below (and for one the firmware reports busy on), until the firmware is
    // seen to send keepalives (busy: lines, temperatures while heating); from then on their stall timeout is
    // learnt like the one above, from the firmware's silences while it works.
    std::chrono::milliseconds long_command_timeout{600000};
    // The longest wait for a probe's answer: the waits start at the stall timeout and double. The printer counts
    // as not responding once probe_attempts probes are unanswered and nothing valid came for reply_timeout (or
    // long_command_timeout) + probe_attempts x probe_timeout, however short the stall timeout.
    std::chrono::milliseconds probe_timeout{3000};
    int probe_attempts = 3;
    std::chrono::milliseconds resend_ok_grace{100};  // how long to wait for the ok that may follow a Resend
    int max_requests_of_same_line = 12;              // the same line requested again and again: give up
    std::size_t history_lines = 4096;                // sent lines kept for resends
    std::chrono::milliseconds connect_timeout{5000};
    // Unreadable lines in a row, with no valid reply among them, after which the link counts as talking noise
    // (wrong baud rate, a bad cable): a valid reply is one of the kinds the parser knows, not garbage.
    int max_unreadable_lines = 100;
    std::vector<std::string> long_commands{"G28", "G29", "M109", "M190", "M400", "G4", "M600", "M303", "M191"};
    // Waits that Marlin's M108 ends (wait_for_heatup); on a cancel M108 is sent, and again at this interval
    // while the wait goes on (an M108 that arrives before the wait began does nothing).
    std::vector<std::string> heating_wait_commands{"M109", "M190", "M191"};
    std::chrono::milliseconds heating_break_repeat{1000};
    const SteadyClock* clock = nullptr;  // null: std::chrono::steady_clock; else it must outlive the client
    // Throws ConfigError naming the bad field.
    void check() const;
  };

  // The port must outlive the client; the client is its only reader.
  MarlinClient(SerialPort& port, Options options);

  // Resets the line numbering with "N0 M110 N0" and waits for its ok. Throws SerialError when the printer
  // does not answer within connect_timeout.
  void connect();

  // Queues one G-code line; returns its id, or 0 when the line is blank/comment-only (never sent).
  // Throws GcodeError when the framed line would exceed Marlin's 96-byte buffer, SerialError after a
  // failure, and SerialError for motion after a firmware reset until G28 was queued.
  std::uint64_t enqueue(std::string_view gcode_line, CommandOrigin origin = CommandOrigin::kHost);

  // One step of the loop: transmit, wait up to max_wait for replies, handle them and timeouts.
  // Throws SerialError once the link is in a state that stops the job (and on every later call).
  void poll(std::chrono::milliseconds max_wait);
  void wait_for(std::uint64_t id);
  void wait_until_idle();

  // Streams G-code lines as they are (comments stripped, blanks and '@' host-command lines skipped). Every line is
  // checked against the length limit before the first is sent. Ends with synchronize_motion() unless cancelled
  // or callbacks.synchronize is off.
  StreamResult stream(const std::vector<std::string>& lines, const StreamCallbacks& callbacks = {});

  // M400 then M114 (until two reports agree): the position once every queued move has finished, i.e. the true
  // position for a snapshot.
  PositionReport synchronize_motion();
  // When the last synchronize_motion()'s M400 was acknowledged (the client's clock); nullopt before the first.
  std::optional<SteadyClock::time_point> last_settled_at() const { return last_settled_at_; }

  // M112 now, bypassing the queue and flow control. Safe to call from any thread.
  void emergency_stop();

  // M108 now, unnumbered and bypassing the queue, when an M109/M190/M191 is in flight: Marlin's emergency
  // parser (EMERGENCY_PARSER) ends the wait at once; without it the firmware runs M108 as a no-op after the
  // wait. Either way the line draws an ok of its own, which the client expects. Returns false, sending nothing,
  // when no heating wait is in flight. On the owner's thread.
  bool break_heating_wait();

  const std::vector<CommandRecord>& log() const { return records_; }
  const MarlinClientStatistics& statistics() const { return statistics_; }
  const std::vector<TemperatureReading>& temperatures() const { return temperatures_; }
  const std::vector<std::string>& host_actions() const { return host_actions_; }
  bool needs_homing() const { return needs_homing_; }
  bool idle() const;
  // The silence after which an ordinary command counts as stalled, as learnt from the link so far.
  std::chrono::milliseconds stall_timeout() const { return adaptive_timeout(reply_silences_); }
  // Empty while the link is usable; otherwise why it stopped.
  const std::string& failure() const { return failure_; }

  // The command log as JSON lines (one object per record).
  std::string log_as_json_lines() const;

 private:
  using TimePoint = SteadyClock::time_point;

  // Recent silences that ended in a valid reply (the last 256), and their 99th percentile.
  class SilenceStatistics {
   public:
    void add(std::chrono::microseconds silence);
    std::optional<std::chrono::microseconds> high_percentile() const { return high_percentile_; }

   private:
    std::deque<std::chrono::microseconds> recent_;
    std::optional<std::chrono::microseconds> high_percentile_;  // from 8 samples on
  };

  void transmit_ready_lines();
  void transmit(long long line_number);
  void handle_line(const std::string& line);
  void handle_ok(const MarlinReply& reply);
  void handle_resend(const MarlinReply& reply);
  void acknowledge_through(long long line_number);
  void check_timeouts();
  void send_probe();
  [[noreturn]] void fail(const std::string& message);
  void throw_if_failed() const;
  long long in_flight() const { return send_cursor_ - 1 - acknowledged_through_; }
  bool command_in_flight(const std::vector<std::string>& words) const;
  bool long_command_in_flight() const { return command_in_flight(options_.long_commands); }
  bool heating_wait_in_flight() const { return command_in_flight(options_.heating_wait_commands); }
  bool working_wait() const;  // a long command in flight, or the firmware said busy since the last ok
  std::chrono::milliseconds adaptive_timeout(const SilenceStatistics& silences) const;
  std::chrono::milliseconds current_stall_timeout() const;
  // The stall timeout before any learning: reply_timeout, or long_command_timeout while a firmware without
  // keepalives works.
  std::chrono::milliseconds fixed_timeout() const;
  void note_valid_reply(TimePoint at);
  CommandRecord* record_for_line(long long line_number);
  TimePoint now() const;
  std::chrono::milliseconds remaining(TimePoint deadline) const;
  double seconds_since_start() const;
  std::string describe_line(long long line_number);
  std::string describe_wait();  // "while waiting for line N12 (G1 X1)"

  SerialPort& port_;
  Options options_;
  TimePoint started_;
  std::optional<TimePoint> last_settled_at_;
  LineSplitter splitter_;

  std::vector<CommandRecord> records_;
  std::deque<std::size_t> pending_;                        // record indices not yet transmitted
  std::deque<std::pair<long long, std::size_t>> history_;  // (line number, record index), contiguous numbers
  long long next_line_number_ = 1;                         // for the next new line
  long long send_cursor_ = 1;           // next line to transmit; below next_line_number_ while resending
  long long acknowledged_through_ = 0;  // lines up to here are acknowledged

  // Resend state.
  long long last_resend_request_ = -1;
  long long duplicate_requests_expected_ = 0;
  int same_line_requests_ = 0;
  std::optional<long long> preceding_error_last_line_;
  bool awaiting_resend_ok_ = false;
  TimePoint resend_ok_deadline_{};

  // ADVANCED_OK: free buffer slots reported by the last ok, and lines sent since.
  std::optional<int> reported_buffer_free_;
  int sent_since_buffer_report_ = 0;

  // Oks owed to unnumbered lines sent out of band (M108): for each, the last numbered line sent before it.
  std::deque<long long> unnumbered_oks_;

  // Timeouts.
  TimePoint silence_started_;    // the last valid reply, or the transmission that ended an idle link
  int unreadable_lines_ = 0;     // garbage lines since the last valid reply
  bool keepalive_seen_ = false;  // the firmware sent busy: or periodic temperatures at least once
  bool busy_since_ok_ = false;
  SilenceStatistics reply_silences_;      // waiting for ordinary commands
  SilenceStatistics keepalive_silences_;  // waiting while the firmware works (working_wait())
  std::deque<long long> probe_lines_;     // the probes of the current stall, oldest first
  int probes_unanswered_ = 0;             // probes sent since a probe was last answered
  std::chrono::milliseconds probe_wait_{0};
  TimePoint probe_deadline_{};

  std::uint64_t position_report_count_ = 0;
  PositionReport last_position_;
  std::vector<TemperatureReading> temperatures_;
  std::vector<std::string> host_actions_;
  bool needs_homing_ = false;  // set by a reset (start) until G28 is queued
  bool connected_ = false;
  std::string failure_;
  std::atomic<bool> emergency_stop_requested_{false};
  MarlinClientStatistics statistics_;
};

}  // namespace layerscan::printer
