#include "layerscan/printer/marlin_client.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <nlohmann/json.hpp>

#include "layerscan/common/error.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/printer/marlin_line.h"

namespace layerscan::printer {
namespace {

using gcode::command_word;

bool is_motion(std::string_view command) {
  const std::string word = command_word(command);
  return word == "G0" || word == "G1" || word == "G2" || word == "G3" || word == "G5";
}

}  // namespace

const char* to_string(CommandOrigin origin) {
  switch (origin) {
    case CommandOrigin::kJob:
      return "job";
    case CommandOrigin::kHost:
      return "host";
    case CommandOrigin::kProbe:
      return "probe";
  }
  return "?";
}

void MarlinClient::Options::check() const {
  auto fail = [](const std::string& field, const std::string& problem) {
    throw ConfigError("printer link options: " + field + ": " + problem);
  };
  if (window < 1 || window > 64) fail("window", "must be within [1, 64]");
  if (reply_timeout.count() <= 0) fail("reply_timeout", "must be positive");
  if (min_reply_timeout.count() <= 0) fail("min_reply_timeout", "must be positive");
  if (!(round_trip_factor >= 1.0 && round_trip_factor <= 1000.0)) fail("round_trip_factor", "must be within [1, 1000]");
  if (long_command_timeout < reply_timeout) fail("long_command_timeout", "must be at least reply_timeout");
  if (probe_timeout.count() <= 0) fail("probe_timeout", "must be positive");
  if (probe_attempts < 1) fail("probe_attempts", "must be at least 1");
  if (resend_ok_grace.count() < 0) fail("resend_ok_grace", "must not be negative");
  if (max_requests_of_same_line < 2) fail("max_requests_of_same_line", "must be at least 2");
  if (history_lines < static_cast<std::size_t>(window) + 8) fail("history_lines", "must exceed the window");
  if (max_unreadable_lines < 1) fail("max_unreadable_lines", "must be at least 1");
  if (heating_break_repeat.count() <= 0) fail("heating_break_repeat", "must be positive");
}

MarlinClient::MarlinClient(SerialPort& port, Options options) : port_(port), options_(std::move(options)) {
  options_.check();
  started_ = silence_started_ = now();
}

MarlinClient::TimePoint MarlinClient::now() const {
  return options_.clock != nullptr ? options_.clock->now() : std::chrono::steady_clock::now();
}

std::chrono::milliseconds MarlinClient::remaining(TimePoint deadline) const {
  const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - now());
  return std::max(left, std::chrono::milliseconds(0));
}

double MarlinClient::seconds_since_start() const { return std::chrono::duration<double>(now() - started_).count(); }

void MarlinClient::fail(const std::string& message) {
  if (failure_.empty()) {
    failure_ = port_.name() + ": " + message;
    spdlog::error("printer link stopped: {}", failure_);
    for (const std::size_t index : pending_) records_[index].state = CommandRecord::State::kDropped;
    pending_.clear();
  }
  throw SerialError(failure_);
}

void MarlinClient::throw_if_failed() const {
  if (!failure_.empty()) throw SerialError(failure_);
}

bool MarlinClient::idle() const { return pending_.empty() && in_flight() == 0 && send_cursor_ == next_line_number_; }

CommandRecord* MarlinClient::record_for_line(long long line_number) {
  if (history_.empty() || line_number < history_.front().first || line_number > history_.back().first) return nullptr;
  return &records_[history_[static_cast<std::size_t>(line_number - history_.front().first)].second];
}

std::string MarlinClient::describe_line(long long line_number) {
  const CommandRecord* record = record_for_line(line_number);
  return "line N" + std::to_string(line_number) + (record ? " (" + record->command + ")" : std::string());
}

std::string MarlinClient::describe_wait() {
  if (in_flight() == 0) return "with no command in flight";
  return "while waiting for " + describe_line(acknowledged_through_ + 1);
}

std::uint64_t MarlinClient::enqueue(std::string_view gcode_line, CommandOrigin origin) {
  throw_if_failed();
  std::string command = strip_gcode_comment(gcode_line);
  if (command.empty()) return 0;
  // Worst case for the line number this command can get: every queued line before it.
  const long long worst_line_number = next_line_number_ + static_cast<long long>(pending_.size()) + 1000;
  const std::size_t framed = frame_marlin_line(worst_line_number, command).size();
  if (framed + 1 > kMarlinMaxCommandBytes) {
    throw GcodeError("command too long for Marlin's " + std::to_string(kMarlinMaxCommandBytes) + "-byte line buffer (" +
                     std::to_string(framed) + " bytes with line number and checksum): " + command);
  }
  if (needs_homing_ && is_motion(command)) {
    throw SerialError(port_.name() + ": the printer was reset; queue G28 (homing) before any motion");
  }
  if (command_word(command) == "G28") needs_homing_ = false;
  CommandRecord record;
  record.id = records_.size() + 1;
  record.command = std::move(command);
  record.origin = origin;
  records_.push_back(std::move(record));
  pending_.push_back(records_.size() - 1);
  return records_.back().id;
}

void MarlinClient::SilenceStatistics::add(std::chrono::microseconds silence) {
  constexpr std::size_t kKept = 256;
  constexpr std::size_t kEnough = 8;
  recent_.push_back(silence);
  if (recent_.size() > kKept) recent_.pop_front();
  if (recent_.size() < kEnough) return;
  std::vector<std::chrono::microseconds> sorted(recent_.begin(), recent_.end());
  const std::size_t rank = (sorted.size() * 99 + 99) / 100 - 1;  // nearest rank of the 99th percentile
  std::nth_element(sorted.begin(), sorted.begin() + static_cast<std::ptrdiff_t>(rank), sorted.end());
  high_percentile_ = sorted[rank];
}

std::chrono::milliseconds MarlinClient::adaptive_timeout(const SilenceStatistics& silences) const {
  const std::optional<std::chrono::microseconds> high = silences.high_percentile();
  if (!high) return options_.reply_timeout;
  const auto scaled = std::chrono::duration_cast<std::chrono::milliseconds>(
      std::chrono::duration<double, std::micro>(static_cast<double>(high->count()) * options_.round_trip_factor));
  return std::clamp(scaled, std::min(options_.min_reply_timeout, options_.reply_timeout), options_.reply_timeout);
}

bool MarlinClient::working_wait() const { return busy_since_ok_ || long_command_in_flight(); }

std::chrono::milliseconds MarlinClient::fixed_timeout() const {
  return working_wait() && !keepalive_seen_ ? options_.long_command_timeout : options_.reply_timeout;
}

std::chrono::milliseconds MarlinClient::current_stall_timeout() const {
  // Firmware that keeps the host informed (busy: / temperature lines) is never silent for long while working, so
  // its silence means a lost reply even during a long command; without such signs long commands get long_timeout.
  if (!working_wait()) return adaptive_timeout(reply_silences_);
  if (!keepalive_seen_) return options_.long_command_timeout;
  return adaptive_timeout(keepalive_silences_);
}

void MarlinClient::note_valid_reply(TimePoint at) {
  // A silence that ended in a reply is a sample of how long this link keeps quiet; not the silence of a stall,
  // which ends in the probe's answer (its length is the timeout's doing, and would feed back into it).
  if (in_flight() > 0 && probe_lines_.empty()) {
    const auto silence = std::chrono::duration_cast<std::chrono::microseconds>(at - silence_started_);
    (working_wait() ? keepalive_silences_ : reply_silences_).add(silence);
  }
  silence_started_ = at;
  unreadable_lines_ = 0;
}

bool MarlinClient::command_in_flight(const std::vector<std::string>& words) const {
  if (history_.empty()) return false;
  for (long long line = acknowledged_through_ + 1; line < send_cursor_; ++line) {
    if (line < history_.front().first) continue;
    const std::size_t offset = static_cast<std::size_t>(line - history_.front().first);
    if (offset >= history_.size()) break;
    const std::string word = command_word(records_[history_[offset].second].command);
    if (std::find(words.begin(), words.end(), word) != words.end()) return true;
  }
  return false;
}

void MarlinClient::transmit(long long line_number) {
  CommandRecord* record = record_for_line(line_number);
  if (record == nullptr) fail("internal: line N" + std::to_string(line_number) + " is not in the history");
  const std::string framed = frame_marlin_line(line_number, record->command);
  if (framed.size() + 1 > kMarlinMaxCommandBytes) fail("line too long for the firmware: " + framed);
  port_.write(framed + "\n");
  if (line_number == acknowledged_through_ + 1) silence_started_ = now();  // the wait for a reply starts here
  if (record->times_sent == 0) record->first_sent_s = seconds_since_start();
  ++record->times_sent;
  if (record->state == CommandRecord::State::kQueued) record->state = CommandRecord::State::kSent;
  ++statistics_.lines_transmitted;
  ++sent_since_buffer_report_;
  spdlog::trace("send: {}", framed);
}

void MarlinClient::transmit_ready_lines() {
  if (awaiting_resend_ok_) {
    if (now() < resend_ok_deadline_) return;
    awaiting_resend_ok_ = false;  // the firmware sends Resend without ok
  }
  while (in_flight() < options_.window) {
    if (reported_buffer_free_ && sent_since_buffer_report_ >= std::max(*reported_buffer_free_, 1) && in_flight() > 0) {
      return;  // ADVANCED_OK says the firmware's command buffer is full
    }
    if (send_cursor_ < next_line_number_) {
      ++statistics_.lines_retransmitted;
      transmit(send_cursor_++);
      continue;
    }
    if (pending_.empty()) return;
    const std::size_t index = pending_.front();
    pending_.pop_front();
    const long long line_number = next_line_number_++;
    records_[index].line_number = line_number;
    history_.emplace_back(line_number, index);
    while (history_.size() > options_.history_lines) history_.pop_front();
    transmit(send_cursor_++);
  }
}

void MarlinClient::acknowledge_through(long long line_number) {
  line_number = std::min(line_number, send_cursor_ - 1);
  if (acknowledged_through_ < line_number) busy_since_ok_ = false;
  while (acknowledged_through_ < line_number) {
    ++acknowledged_through_;
    if (CommandRecord* record = record_for_line(acknowledged_through_)) {
      record->state = CommandRecord::State::kAcknowledged;
      record->acknowledged_s = seconds_since_start();
    }
  }
  if (last_resend_request_ >= 0 && acknowledged_through_ >= last_resend_request_) {
    same_line_requests_ = 0;  // progress past the requested line
    duplicate_requests_expected_ = 0;
  }
  if (!probe_lines_.empty() && acknowledged_through_ >= probe_lines_.front()) {
    probe_lines_.clear();  // the stall is over; later probes are in flight like any line, answered in turn
    probes_unanswered_ = 0;
  }
}

void MarlinClient::handle_ok(const MarlinReply& reply) {
  ++statistics_.oks;
  if (reply.ok_buffer_free) {
    reported_buffer_free_ = *reply.ok_buffer_free;
    sent_since_buffer_report_ = 0;
  }
  if (!reply.temperatures.empty()) {
    temperatures_ = reply.temperatures;
    ++statistics_.temperature_reports;
  }
  if (awaiting_resend_ok_ && reply.temperatures.empty()) {
    awaiting_resend_ok_ = false;  // the ok that follows Marlin's Resend frees the slot of the rejected line
    ++statistics_.oks_after_resend_swallowed;
    return;
  }
  if (!probe_lines_.empty() && !reply.temperatures.empty()) {
    // A probe's answer, the oldest probe's (the firmware works in order): everything sent before it is done (a
    // line it rejected would have been answered with a Resend, or will be when the next line arrives), and an
    // unnumbered line sent before it has had its ok, or lost it.
    while (!unnumbered_oks_.empty() && unnumbered_oks_.front() < probe_lines_.front()) unnumbered_oks_.pop_front();
    acknowledge_through(probe_lines_.front());
    return;
  }
  if (!unnumbered_oks_.empty() && unnumbered_oks_.front() <= acknowledged_through_) {
    unnumbered_oks_.pop_front();  // an M108's: the firmware reads it after the lines sent before it
    return;
  }
  if (in_flight() == 0) {
    ++statistics_.unexpected_oks;
    spdlog::debug("ok with nothing in flight (duplicated ok?) after N{}", acknowledged_through_);
    return;
  }
  acknowledge_through(acknowledged_through_ + 1);
}

void MarlinClient::handle_resend(const MarlinReply& reply) {
  const long long requested = reply.resend_line;
  const std::optional<long long> error_last_line = preceding_error_last_line_;
  awaiting_resend_ok_ = true;
  resend_ok_deadline_ = now() + options_.resend_ok_grace;

  if (requested == last_resend_request_ && duplicate_requests_expected_ > 0) {
    --duplicate_requests_expected_;
    ++statistics_.duplicate_resends_ignored;
    spdlog::debug("ignoring repeated Resend: {} (a line sent before the rewind)", requested);
    return;
  }
  const long long oldest = history_.empty() ? next_line_number_ : history_.front().first;
  const bool plausible = requested >= oldest && requested <= send_cursor_;
  if (!plausible) {
    // A reply can be damaged on the way (no checksum from the printer): trust the Error line's "Last Line"
    // over a Resend number that contradicts it, and let the firmware's line check resynchronise us.
    if (error_last_line && *error_last_line + 1 != requested && *error_last_line + 1 >= oldest &&
        *error_last_line + 1 <= send_cursor_) {
      ++statistics_.corrupted_resends_ignored;
      spdlog::warn("ignoring Resend: {} contradicting the preceding error's Last Line: {}", requested,
                   *error_last_line);
      return;
    }
    if (requested < oldest) {
      fail("printer requested line N" + std::to_string(requested) + " which is older than the " +
           std::to_string(history_.size()) + " lines kept (oldest N" + std::to_string(oldest) +
           "); the printer and host disagree on line numbers, job stopped");
    }
    fail("printer requested line N" + std::to_string(requested) + " but only up to N" +
         std::to_string(send_cursor_ - 1) + " was sent; implausible request, job stopped");
  }
  if (requested == last_resend_request_ && acknowledged_through_ < requested) {
    if (++same_line_requests_ >= options_.max_requests_of_same_line) {
      fail("printer requested " + describe_line(requested) + " " + std::to_string(same_line_requests_) +
           " times in a row; the line cannot get through, job stopped");
    }
  } else {
    same_line_requests_ = 1;
  }
  ++statistics_.resends_honoured;
  spdlog::warn("Resend: {} honoured ({} in flight: N{}..N{})", requested, send_cursor_ - requested, requested,
               send_cursor_ - 1);
  // Lines sent after the requested one are discarded by the firmware; each may still draw a repeat request.
  duplicate_requests_expected_ = send_cursor_ - 1 - requested;
  last_resend_request_ = requested;
  send_cursor_ = requested;
  // The firmware took every line before the requested one; their oks may yet come or may have been lost, and
  // waiting for them would deadlock a window of one, so they count as done (a late ok is then unexpected).
  if (acknowledged_through_ > requested - 1) acknowledged_through_ = requested - 1;
  acknowledge_through(requested - 1);
  if (!probe_lines_.empty() && probe_lines_.back() >= requested) {
    probe_lines_.clear();  // the firmware answered; the probes are among the lines to retransmit
    probes_unanswered_ = 0;
  }
  reported_buffer_free_.reset();
}

void MarlinClient::handle_line(const std::string& line) {
  if (line.empty()) return;
  const MarlinReply reply = parse_marlin_reply(line);
  spdlog::trace("recv: {}", line);
  using Kind = MarlinReply::Kind;
  // Only a reply the firmware could have meant is a sign of life: noise (or unrecognised text) must not keep a
  // link open whose printer never answers.
  if (reply.kind == Kind::kGarbage) {
    ++statistics_.garbage_lines;
    spdlog::debug("unreadable reply (corrupted?): {}", line);
    if (++unreadable_lines_ >= options_.max_unreadable_lines) {
      fail("the printer sends no valid replies: " + std::to_string(unreadable_lines_) + " unreadable lines in a row " +
           describe_wait() + "; is the baud rate right, the cable sound?");
    }
  } else if (reply.kind != Kind::kOther) {
    note_valid_reply(now());
  }
  std::optional<long long> error_last_line;
  switch (reply.kind) {
    case Kind::kOk:
      handle_ok(reply);
      break;
    case Kind::kResend:
      handle_resend(reply);
      break;
    case Kind::kBusy:
      ++statistics_.busy_lines;
      keepalive_seen_ = true;
      busy_since_ok_ = true;
      break;
    case Kind::kWait:
      break;
    case Kind::kStart:
      needs_homing_ = true;
      if (connected_) {
        const long long at = acknowledged_through_ + 1;
        connected_ = false;
        fail("printer reset ('start') while at " + describe_line(at) +
             "; job aborted, the printer must be homed again before printing");
      }
      break;
    case Kind::kError:
      if (reply.halted) fail("printer halted: \"" + reply.text + "\"");
      error_last_line = reply.last_line;
      spdlog::warn("printer error: {}", reply.text);
      break;
    case Kind::kEcho:
      if (reply.unknown_command) {
        ++statistics_.unknown_command_echoes;
        spdlog::warn("printer: {}", reply.text);
      }
      break;
    case Kind::kAction:
      host_actions_.push_back(reply.action);
      spdlog::info("printer host action: {}", reply.action);
      if (reply.action == "cancel") fail("printer requested cancel (//action:cancel)");
      break;
    case Kind::kTemperature:
      keepalive_seen_ = true;  // heating waits and M155 report while the firmware works
      temperatures_ = reply.temperatures;
      ++statistics_.temperature_reports;
      break;
    case Kind::kPosition:
      last_position_ = *reply.position;
      ++position_report_count_;
      ++statistics_.position_reports;
      break;
    case Kind::kGarbage:  // counted above
    case Kind::kOther:
      break;
  }
  preceding_error_last_line_ = error_last_line;
}

void MarlinClient::send_probe() {
  CommandRecord record;
  record.id = records_.size() + 1;
  record.command = "M105";
  record.origin = CommandOrigin::kProbe;
  records_.push_back(record);
  const long long line_number = next_line_number_++;
  records_.back().line_number = line_number;
  history_.emplace_back(line_number, records_.size() - 1);
  while (history_.size() > options_.history_lines) history_.pop_front();
  // The probe goes out even with the window full: it is how we learn whether the window is really full. Lines
  // rewound by a Resend and not yet retransmitted go first (Marlin takes N only after N-1); without them the
  // probe would wait behind a line whose ok was lost, and the link would stall for good.
  while (send_cursor_ <= line_number) transmit(send_cursor_++);
  probe_lines_.push_back(line_number);
  // The first probe's answer gets the stall timeout, each further one twice the last wait, up to probe_timeout.
  // A keepalive does not restart the doubling: a false alarm during a long wait costs a few probes, not a flood.
  probe_wait_ = std::min(probes_unanswered_ == 0 ? current_stall_timeout() : probe_wait_ * 2, options_.probe_timeout);
  probe_deadline_ = now() + probe_wait_;
  ++probes_unanswered_;
  ++statistics_.probes_sent;
}

void MarlinClient::check_timeouts() {
  const TimePoint current = now();
  const auto silence = current - silence_started_;
  if (!probe_lines_.empty()) {
    const auto give_up = fixed_timeout() + options_.probe_attempts * options_.probe_timeout;
    if (probes_unanswered_ >= options_.probe_attempts && silence >= give_up) {
      const std::string silent_for =
          std::to_string(std::chrono::duration_cast<std::chrono::milliseconds>(silence).count()) + " ms";
      const std::string probes = std::to_string(probes_unanswered_) + " M105 probes unanswered";
      if (unreadable_lines_ > 0) {
        fail("the printer sends no valid replies: nothing readable for " + silent_for + " (" +
             std::to_string(unreadable_lines_) + " unreadable lines) " + describe_wait() + ", " + probes +
             "; is the baud rate right, the cable sound?");
      }
      fail("printer not responding: no reply for " + silent_for + " " + describe_wait() + ", " + probes);
    }
    if (current < probe_deadline_ || silence < probe_wait_) return;
    send_probe();
    return;
  }
  if (in_flight() == 0) return;
  const auto timeout = current_stall_timeout();
  if (silence < timeout) return;
  ++statistics_.stalls;
  spdlog::warn("no reply for {} ms (stall timeout {} ms) while waiting for {}; probing with M105",
               std::chrono::duration_cast<std::chrono::milliseconds>(silence).count(), timeout.count(),
               describe_line(acknowledged_through_ + 1));
  send_probe();
}

void MarlinClient::poll(std::chrono::milliseconds max_wait) {
  throw_if_failed();
  if (emergency_stop_requested_) fail("emergency stop (M112) sent");
  transmit_ready_lines();
  auto wait = max_wait;
  if (awaiting_resend_ok_) wait = std::min(wait, remaining(resend_ok_deadline_) + std::chrono::milliseconds(1));
  // Wake up for the next timeout: with a stall timeout of a few milliseconds, a 50 ms read would be the delay.
  if (!probe_lines_.empty()) {
    wait = std::min(wait, remaining(probe_deadline_) + std::chrono::milliseconds(1));
  } else if (in_flight() > 0) {
    wait = std::min(wait, remaining(silence_started_ + current_stall_timeout()) + std::chrono::milliseconds(1));
  }
  const std::string bytes = port_.read(4096, wait);
  for (const std::string& line : splitter_.feed(bytes)) {
    handle_line(line);
    throw_if_failed();
  }
  check_timeouts();
  transmit_ready_lines();
}

void MarlinClient::wait_for(std::uint64_t id) {
  if (id == 0) return;
  if (id > records_.size()) throw std::logic_error("MarlinClient::wait_for: unknown command id");
  while (records_[id - 1].state != CommandRecord::State::kAcknowledged) {
    if (records_[id - 1].state == CommandRecord::State::kDropped) {
      throw_if_failed();
      throw SerialError(port_.name() + ": command " + records_[id - 1].command + " was dropped (job cancelled)");
    }
    poll(std::chrono::milliseconds(50));
  }
}

void MarlinClient::wait_until_idle() {
  while (!idle()) poll(std::chrono::milliseconds(50));
}

void MarlinClient::connect() {
  throw_if_failed();
  // Forget whatever the printer said before we came (boot banner, old replies).
  while (!port_.read(4096, std::chrono::milliseconds(20)).empty()) {
  }
  splitter_.clear();
  if (!pending_.empty() || in_flight() != 0) throw std::logic_error("MarlinClient::connect with commands queued");
  // "N0 M110 N0": the line itself is numbered 0, and the firmware's next expected line becomes 1.
  const auto deadline = now() + options_.connect_timeout;
  std::uint64_t unreadable_lines = 0;
  std::uint64_t valid_lines = 0;
  for (int attempt = 0; attempt < 3; ++attempt) {
    port_.write(frame_marlin_line(0, "M110 N0") + "\n");
    const auto attempt_deadline = std::min(deadline, now() + options_.connect_timeout / 3);
    bool rejected = false;  // an ok after an error or Resend belongs to the rejected M110, not a success
    while (now() < attempt_deadline && !rejected) {
      for (const std::string& line : splitter_.feed(port_.read(4096, remaining(attempt_deadline)))) {
        const MarlinReply reply = parse_marlin_reply(line);
        if (reply.kind == MarlinReply::Kind::kGarbage) ++unreadable_lines;
        if (reply.kind != MarlinReply::Kind::kGarbage && reply.kind != MarlinReply::Kind::kOther) ++valid_lines;
        if (reply.kind == MarlinReply::Kind::kError && reply.halted) fail("printer halted: \"" + reply.text + "\"");
        if (reply.kind == MarlinReply::Kind::kError || reply.kind == MarlinReply::Kind::kResend) rejected = true;
        if (reply.kind == MarlinReply::Kind::kOk && !rejected) {
          history_.clear();
          next_line_number_ = send_cursor_ = 1;
          acknowledged_through_ = 0;
          silence_started_ = now();
          connected_ = true;
          return;
        }
      }
    }
  }
  if (unreadable_lines > 0 && valid_lines == 0) {
    fail("the printer sends no valid replies: no answer to M110 within " +
         std::to_string(options_.connect_timeout.count()) + " ms, " + std::to_string(unreadable_lines) +
         " unreadable lines; is the baud rate right, the cable sound?");
  }
  fail("no answer to M110 within " + std::to_string(options_.connect_timeout.count()) +
       " ms; is a Marlin printer on this port at this baud rate?");
}

StreamResult MarlinClient::stream(const std::vector<std::string>& lines, const StreamCallbacks& callbacks) {
  const auto started = now();
  StreamResult result;
  std::vector<std::string> commands;
  const long long worst_line_number = next_line_number_ + static_cast<long long>(lines.size()) + 1000;
  for (std::size_t i = 0; i < lines.size(); ++i) {
    std::string command = strip_gcode_comment(lines[i]);
    if (command.empty() || command.front() == '@') {  // '@...' are host commands (OctoPrint style), never sent
      ++result.lines_skipped;
      continue;
    }
    const std::size_t framed = frame_marlin_line(worst_line_number, command).size();
    if (framed + 1 > kMarlinMaxCommandBytes) {
      throw GcodeError("line " + std::to_string(i + 1) + ": command too long for Marlin's " +
                       std::to_string(kMarlinMaxCommandBytes) + "-byte line buffer (" + std::to_string(framed) +
                       " bytes framed); nothing was sent: " + command);
    }
    commands.push_back(std::move(command));
  }
  std::vector<std::uint64_t> ids;
  ids.reserve(commands.size());
  for (const std::string& command : commands) ids.push_back(enqueue(command, CommandOrigin::kJob));
  result.commands_sent = ids.size();

  std::size_t acknowledged = 0;
  auto last_progress = now();
  std::uint64_t temperature_reports = statistics_.temperature_reports;
  const auto report_temperatures = [&] {
    if (!callbacks.temperatures || statistics_.temperature_reports == temperature_reports) return;
    temperature_reports = statistics_.temperature_reports;
    callbacks.temperatures(temperatures_);
  };
  while (acknowledged < ids.size()) {
    if (callbacks.cancel != nullptr && callbacks.cancel->load()) {
      for (const std::size_t index : pending_) records_[index].state = CommandRecord::State::kDropped;
      pending_.clear();
      // Cancel means now: a heating wait in flight would otherwise run its course.
      std::optional<TimePoint> next_break;
      while (!idle()) {
        if (heating_wait_in_flight() && (!next_break || now() >= *next_break)) {
          break_heating_wait();
          next_break = now() + options_.heating_break_repeat;
        }
        poll(std::chrono::milliseconds(50));
        report_temperatures();
      }
      result.commands_sent = static_cast<std::uint64_t>(std::count_if(ids.begin(), ids.end(), [&](std::uint64_t id) {
        return records_[id - 1].state == CommandRecord::State::kAcknowledged;
      }));
      result.duration_s = std::chrono::duration<double>(now() - started).count();
      return result;
    }
    poll(std::chrono::milliseconds(50));
    report_temperatures();
    while (acknowledged < ids.size() && records_[ids[acknowledged] - 1].state == CommandRecord::State::kAcknowledged) {
      ++acknowledged;
    }
    if (callbacks.progress && now() - last_progress > std::chrono::milliseconds(200)) {
      callbacks.progress(acknowledged, ids.size());
      last_progress = now();
    }
  }
  if (!ids.empty()) {
    result.first_sent_at = started_ + std::chrono::duration_cast<SteadyClock::time_point::duration>(
                                          std::chrono::duration<double>(records_[ids.front() - 1].first_sent_s));
  }
  if (callbacks.synchronize) {
    result.final_position = synchronize_motion();
    result.settled_at = last_settled_at_;
  }
  if (callbacks.progress) callbacks.progress(acknowledged, ids.size());
  result.duration_s = std::chrono::duration<double>(now() - started).count();
  return result;
}

PositionReport MarlinClient::synchronize_motion() {
  const std::uint64_t m400 = enqueue("M400", CommandOrigin::kHost);
  wait_for(m400);
  last_settled_at_ = started_ + std::chrono::duration_cast<SteadyClock::time_point::duration>(
                                    std::chrono::duration<double>(records_[m400 - 1].acknowledged_s));
  // Replies carry no checksum and a damaged digit still parses, so the position counts only when two readable
  // reports in a row agree (after M400 the head stands still, so they must; an unreadable one between them
  // proves nothing, and on a noisy link is common).
  constexpr int kReadableReports = 8;
  constexpr int kAttempts = 32;
  std::optional<PositionReport> previous;
  int readable = 0;
  int asked = 0;
  for (; asked < kAttempts && readable < kReadableReports; ++asked) {
    // Only a report that arrives after this M114 was queued counts (an older one may predate the moves).
    const std::uint64_t reports_before = position_report_count_;
    wait_for(enqueue("M114", CommandOrigin::kHost));
    // A stray ok (duplicated, or owed to an earlier line) can acknowledge the M114 before its report arrives;
    // the report then follows shortly, ahead of the M114's own ok: within a round trip, i.e. before the link
    // would count a reply as lost.
    const auto grace =
        std::min(std::max(options_.resend_ok_grace * 4, std::chrono::milliseconds(100)), stall_timeout());
    const auto grace_end = now() + grace;
    while (position_report_count_ == reports_before && now() < grace_end) {
      poll(std::min(std::chrono::milliseconds(10), remaining(grace_end) + std::chrono::milliseconds(1)));
    }
    if (position_report_count_ == reports_before) {
      spdlog::warn("M114 acknowledged without a readable position report; asking again");
      continue;
    }
    ++readable;
    const PositionReport& report = last_position_;
    if (previous && previous->x_mm == report.x_mm && previous->y_mm == report.y_mm && previous->z_mm == report.z_mm &&
        previous->e_mm == report.e_mm) {
      return report;
    }
    if (previous) spdlog::warn("two M114 reports disagree (a damaged reply); asking again");
    previous = report;
  }
  fail("no two agreeing M114 position reports: " + std::to_string(readable) + " readable ones in the replies to " +
       std::to_string(asked) + " M114s");
}

bool MarlinClient::break_heating_wait() {
  throw_if_failed();
  if (!heating_wait_in_flight()) return false;
  port_.write("M108\n");
  unnumbered_oks_.push_back(send_cursor_ - 1);
  ++statistics_.heating_wait_breaks_sent;
  spdlog::info("M108 sent to end the heating wait ({} in flight)", describe_line(acknowledged_through_ + 1));
  return true;
}

void MarlinClient::emergency_stop() {
  port_.write("M112\n");
  emergency_stop_requested_ = true;
}

std::string MarlinClient::log_as_json_lines() const {
  static const char* const states[] = {"queued", "sent", "acknowledged", "dropped"};
  std::string text;
  for (const CommandRecord& record : records_) {
    nlohmann::json entry{{"id", record.id},
                         {"command", record.command},
                         {"origin", to_string(record.origin)},
                         {"state", states[static_cast<int>(record.state)]},
                         {"times_sent", record.times_sent}};
    if (record.line_number) entry["line"] = *record.line_number;
    if (record.times_sent > 0) entry["sent_s"] = record.first_sent_s;
    if (record.state == CommandRecord::State::kAcknowledged) entry["acknowledged_s"] = record.acknowledged_s;
    text += entry.dump() + "\n";
  }
  return text;
}

}  // namespace layerscan::printer
