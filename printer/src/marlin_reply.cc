#include "layerscan/printer/marlin_reply.h"

#include <algorithm>
#include <cctype>
#include <charconv>

#include "layerscan/common/text.h"

namespace layerscan::printer {
namespace {

bool starts_with_nocase(std::string_view text, std::string_view prefix) {
  if (text.size() < prefix.size()) return false;
  for (std::size_t i = 0; i < prefix.size(); ++i) {
    if (std::tolower(static_cast<unsigned char>(text[i])) != std::tolower(static_cast<unsigned char>(prefix[i]))) {
      return false;
    }
  }
  return true;
}

std::vector<std::string_view> split_words(std::string_view text) {
  std::vector<std::string_view> words;
  std::size_t i = 0;
  while (i < text.size()) {
    while (i < text.size() && (text[i] == ' ' || text[i] == '\t')) ++i;
    const std::size_t start = i;
    while (i < text.size() && text[i] != ' ' && text[i] != '\t') ++i;
    if (i > start) words.push_back(text.substr(start, i - start));
  }
  return words;
}

// The whole of `text` must be the number.
std::optional<double> to_double(std::string_view text) {
  if (!text.empty() && text.front() == '+') text.remove_prefix(1);
  double value = 0.0;
  const auto [end, error] = std::from_chars(text.data(), text.data() + text.size(), value);
  if (text.empty() || error != std::errc() || end != text.data() + text.size()) return std::nullopt;
  return value;
}

std::optional<long long> to_integer(std::string_view text) {
  long long value = 0;
  const auto [end, error] = std::from_chars(text.data(), text.data() + text.size(), value);
  if (text.empty() || error != std::errc() || end != text.data() + text.size()) return std::nullopt;
  return value;
}

bool is_garbage(std::string_view line) {
  return std::any_of(line.begin(), line.end(), [](char c) {
    const auto byte = static_cast<unsigned char>(c);
    return (byte < 0x20 && byte != '\t') || byte >= 0x7f;
  });
}

bool is_sensor_name(std::string_view name) {
  if (name.empty()) return false;
  if (name == "B" || name == "C" || name == "P" || name == "T") return true;
  return name.front() == 'T' && std::all_of(name.begin() + 1, name.end(), [](char c) { return c >= '0' && c <= '9'; });
}

// "Resend: 12", "Resend:12", "Resend: N12", "rs 12", "rs N12 expected checksum 67" (Teacup).
std::optional<long long> parse_resend(std::string_view line) {
  std::string_view rest;
  bool trailing_text_allowed = false;
  if (starts_with_nocase(line, "resend")) {
    rest = line.substr(6);
  } else if (line.size() > 2 && line.substr(0, 2) == "rs" && (line[2] == ' ' || line[2] == ':')) {
    rest = line.substr(2);
    trailing_text_allowed = true;
  } else {
    return std::nullopt;
  }
  rest = trim(rest);
  if (!rest.empty() && rest.front() == ':') rest = trim(rest.substr(1));
  if (!rest.empty() && (rest.front() == 'N' || rest.front() == 'n')) rest.remove_prefix(1);
  std::size_t digits = 0;
  while (digits < rest.size() && rest[digits] >= '0' && rest[digits] <= '9') ++digits;
  if (digits == 0 || digits > 12) return std::nullopt;
  const std::string_view after = rest.substr(digits);
  if (!trim(after).empty() && !(trailing_text_allowed && after.front() == ' ')) return std::nullopt;
  return to_integer(rest.substr(0, digits));
}

std::optional<PositionReport> parse_position(std::string_view line) {
  // Everything after "Count" is stepper counts; the first part holds the logical position.
  const std::size_t count_at = line.find(" Count ");
  const std::string_view logical = count_at == std::string_view::npos ? line : line.substr(0, count_at);
  PositionReport report;
  bool seen_x = false, seen_y = false, seen_z = false;
  for (const std::string_view word : split_words(logical)) {
    if (word.size() < 3 || word[1] != ':') return std::nullopt;
    const std::optional<double> value = to_double(word.substr(2));
    if (!value) return std::nullopt;
    switch (word[0]) {
      case 'X':
        report.x_mm = *value;
        seen_x = true;
        break;
      case 'Y':
        report.y_mm = *value;
        seen_y = true;
        break;
      case 'Z':
        report.z_mm = *value;
        seen_z = true;
        break;
      case 'E':
        report.e_mm = *value;
        break;
      default:
        return std::nullopt;
    }
  }
  if (!seen_x || !seen_y || !seen_z) return std::nullopt;
  return report;
}

}  // namespace

std::vector<TemperatureReading> parse_temperatures(std::string_view text) {
  std::vector<TemperatureReading> readings;
  const std::vector<std::string_view> words = split_words(text);
  for (std::size_t i = 0; i < words.size(); ++i) {
    const std::string_view word = words[i];
    const std::size_t colon = word.find(':');
    if (colon == std::string_view::npos) continue;
    const std::string_view name = word.substr(0, colon);
    if (!is_sensor_name(name)) continue;
    std::string_view value_text = word.substr(colon + 1);
    std::optional<double> target;
    if (const std::size_t slash = value_text.find('/'); slash != std::string_view::npos) {
      target = to_double(value_text.substr(slash + 1));
      value_text = value_text.substr(0, slash);
    } else if (i + 1 < words.size() && words[i + 1].size() > 1 && words[i + 1].front() == '/') {
      target = to_double(words[i + 1].substr(1));
      ++i;
    }
    const std::optional<double> current = to_double(value_text);
    if (!current) continue;
    readings.push_back(TemperatureReading{std::string(name), *current, target});
  }
  return readings;
}

MarlinReply parse_marlin_reply(std::string_view raw) {
  MarlinReply reply;
  reply.text = std::string(raw);
  if (is_garbage(raw)) {
    reply.kind = MarlinReply::Kind::kGarbage;
    return reply;
  }
  const std::string_view line = trim(raw);
  using Kind = MarlinReply::Kind;

  if (line == "ok" || line.substr(0, 3) == "ok ") {
    const std::string_view rest = trim(line.substr(2));
    if (rest.empty()) {
      reply.kind = Kind::kOk;
      return reply;
    }
    if (rest.find(':') != std::string_view::npos) {
      reply.temperatures = parse_temperatures(rest);
      reply.kind = reply.temperatures.empty() ? Kind::kOther : Kind::kOk;
      return reply;
    }
    // ADVANCED_OK: "ok N12 P15 B3"; every word must be one of these or the line is not trusted as an ok.
    for (const std::string_view word : split_words(rest)) {
      const std::optional<long long> value = word.size() > 1 ? to_integer(word.substr(1)) : std::nullopt;
      if (!value) return reply;
      if (word[0] == 'N') {
        reply.ok_line_number = *value;
      } else if (word[0] == 'P') {
        reply.ok_planner_free = static_cast<int>(*value);
      } else if (word[0] == 'B') {
        reply.ok_buffer_free = static_cast<int>(*value);
      } else {
        return reply;
      }
    }
    reply.kind = Kind::kOk;
    return reply;
  }
  if (const std::optional<long long> line_number = parse_resend(line)) {
    reply.kind = Kind::kResend;
    reply.resend_line = *line_number;
    return reply;
  }
  if (starts_with_nocase(line, "resend") || line.substr(0, 3) == "rs ") return reply;  // a damaged request
  if (line == "start") {
    reply.kind = Kind::kStart;
    return reply;
  }
  if (line == "wait") {
    reply.kind = Kind::kWait;
    return reply;
  }
  std::string_view echo = line;
  const bool is_echo = echo.substr(0, 5) == "echo:";
  if (is_echo) echo = trim(echo.substr(5));
  if (echo.substr(0, 5) == "busy:") {
    reply.kind = Kind::kBusy;
    return reply;
  }
  if (is_echo) {
    reply.kind = Kind::kEcho;
    reply.unknown_command = starts_with_nocase(echo, "unknown command");
    return reply;
  }
  if (starts_with_nocase(line, "error:") || line.substr(0, 2) == "!!") {
    reply.kind = Kind::kError;
    std::string lower(line);
    std::transform(lower.begin(), lower.end(), lower.begin(), [](unsigned char c) { return std::tolower(c); });
    reply.halted = lower.find("halted") != std::string::npos || lower.find("kill()") != std::string::npos ||
                   lower.find("stopped") != std::string::npos || line.substr(0, 2) == "!!";
    if (const std::size_t at = line.rfind("Last Line:"); at != std::string_view::npos) {
      reply.last_line = to_integer(trim(line.substr(at + 10)));
    }
    return reply;
  }
  if (line.substr(0, 9) == "//action:") {
    reply.kind = Kind::kAction;
    reply.action = std::string(trim(line.substr(9)));
    return reply;
  }
  if (line.substr(0, 2) == "X:") {
    reply.position = parse_position(line);
    if (reply.position) reply.kind = Kind::kPosition;
    return reply;
  }
  if (line.size() > 2 && (line[0] == 'T' || line[0] == 'B') && line.find(':') != std::string_view::npos) {
    const std::string_view first_word = split_words(line).front();
    if (is_sensor_name(first_word.substr(0, first_word.find(':')))) {
      reply.temperatures = parse_temperatures(line);
      if (!reply.temperatures.empty()) reply.kind = Kind::kTemperature;
    }
    return reply;
  }
  return reply;
}

std::vector<std::string> LineSplitter::feed(std::string_view bytes) {
  std::vector<std::string> lines;
  for (const char c : bytes) {
    if (c == '\n') {
      if (!partial_.empty() && partial_.back() == '\r') partial_.pop_back();
      lines.push_back(std::move(partial_));
      partial_.clear();
    } else if (c != '\0') {
      partial_.push_back(c);
      if (partial_.size() >= max_line_bytes_) {
        lines.push_back(std::move(partial_));
        partial_.clear();
      }
    }
  }
  return lines;
}

}  // namespace layerscan::printer
