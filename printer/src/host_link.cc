#include "layerscan/printer/host_link.h"

#include <spdlog/spdlog.h>

#include <cstdio>
#include <cstdlib>

#include "layerscan/gcode/parser.h"
#include "layerscan/printer/marlin_line.h"

namespace layerscan::printer {
namespace {

using gcode::command_word;

// M110's own N parameter ("M110 N0"), if given.
std::optional<long long> m110_number(std::string_view command) {
  for (std::size_t i = 4; i < command.size(); ++i) {
    if (command[i] == 'N' || command[i] == 'n') {
      char* end = nullptr;
      const std::string digits(command.substr(i + 1));
      const long long value = std::strtoll(digits.c_str(), &end, 10);
      if (end != digits.c_str()) return value;
    }
  }
  return std::nullopt;
}

}  // namespace

HostLink::HostLink(SerialPort& port) : port_(port) {}

void HostLink::poll(std::chrono::milliseconds timeout) {
  const std::string bytes = port_.read(4096, timeout);
  if (bytes.empty()) return;
  for (std::string& line : splitter_.feed(bytes)) unread_.push_back(std::move(line));
  while (!unread_.empty()) {
    std::string line = std::move(unread_.front());
    unread_.pop_front();
    accept(std::move(line));
  }
}

HostCommand HostLink::take_command() {
  HostCommand command = std::move(commands_.front());
  commands_.pop_front();
  return command;
}

void HostLink::accept(std::string raw) {
  // As Marlin reads: comments dropped, nothing kept beyond MAX_CMD_SIZE - 1 bytes.
  if (const std::size_t comment = raw.find(';'); comment != std::string::npos) raw.erase(comment);
  if (raw.size() > kMarlinMaxCommandBytes - 1) raw.resize(kMarlinMaxCommandBytes - 1);
  const std::size_t first = raw.find_first_not_of(" \t");
  if (first == std::string::npos) return;  // blank lines get no ok
  ++statistics_.lines_received;
  const ReceivedLine line = parse_received_line(raw);
  HostCommand command;
  command.command = line.command;
  command.line_number = line.line_number;
  const std::string word = command_word(line.command);
  command.is_m110 = word == "M110";
  command.is_emergency = word == "M112";
  if (line.line_number) {
    if (*line.line_number != last_line_number_ + 1 && !command.is_m110) {
      ++statistics_.line_number_errors;
      reject("Line Number is not Last Line Number+1");
      return;
    }
    if (!line.has_checksum) {
      ++statistics_.checksum_errors;
      reject("No Checksum with line number");
      return;
    }
    if (!line.checksum_matches) {
      ++statistics_.checksum_errors;
      reject("checksum mismatch");
      return;
    }
    last_line_number_ = *line.line_number;
  } else if (raw.find('*') != std::string::npos) {
    ++statistics_.checksum_errors;
    reject("No Line Number with checksum");
    return;
  }
  if (command.is_m110) {
    // "N5 M110 N0" resets to 0; a bare "N5 M110" keeps 5 (Marlin's rule).
    if (const auto number = m110_number(line.command)) last_line_number_ = *number;
  }
  if (command.command.empty()) return;
  ++statistics_.commands_accepted;
  commands_.push_back(std::move(command));
}

void HostLink::reject(const std::string& reason) {
  ++statistics_.resends_requested;
  spdlog::debug("host link: {} after line {}: asking the host to resend {}", reason, last_line_number_,
                last_line_number_ + 1);
  std::string error = "Error:";
  error += reason;
  error += ", Last Line: ";
  error += std::to_string(last_line_number_);
  send(error);
  // Marlin empties its receive buffer after an error: what was waiting is resent by the host anyway.
  statistics_.lines_dropped_after_error += unread_.size();
  unread_.clear();
  std::string resend = "Resend: ";
  resend += std::to_string(last_line_number_ + 1);
  send(resend);
  acknowledge();
}

void HostLink::acknowledge(std::string_view extra) {
  ++statistics_.oks_sent;
  std::string line = "ok";
  if (!extra.empty()) {
    line += ' ';
    line += extra;
  }
  send(line);
}

void HostLink::send(std::string_view line) {
  std::string framed(line);
  framed += '\n';
  port_.write(framed);
}

std::string format_temperatures(const std::vector<TemperatureReading>& readings) {
  std::string text;
  for (const TemperatureReading& reading : readings) {
    char field[96];
    if (reading.target_c) {
      std::snprintf(field, sizeof field, "%s:%.2f /%.2f", reading.sensor.c_str(), reading.current_c, *reading.target_c);
    } else {
      std::snprintf(field, sizeof field, "%s:%.2f", reading.sensor.c_str(), reading.current_c);
    }
    if (!text.empty()) text += ' ';
    text += field;
  }
  return text;
}

}  // namespace layerscan::printer
