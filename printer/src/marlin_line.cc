#include "layerscan/printer/marlin_line.h"

#include <charconv>

#include "layerscan/common/text.h"
#include "layerscan/gcode/parser.h"

namespace layerscan::printer {

std::string strip_gcode_comment(std::string_view line) { return std::string(trim(gcode::strip_comments(line))); }

std::uint8_t marlin_checksum(std::string_view bytes) {
  return static_cast<std::uint8_t>(gcode::compute_checksum(bytes));
}

std::string frame_marlin_line(long long line_number, std::string_view command) {
  return gcode::format_numbered_line(line_number, command);
}

ReceivedLine parse_received_line(std::string_view raw) {
  ReceivedLine result;
  std::string_view line = trim(raw);
  if (line.empty() || line.front() != 'N') {
    result.command = std::string(line);
    return result;
  }
  // As Marlin: the checksum covers everything before the last '*'.
  const std::size_t star = line.rfind('*');
  std::string_view body = line;
  if (star != std::string_view::npos) {
    result.has_checksum = true;
    body = line.substr(0, star);
    const std::string_view digits = trim(line.substr(star + 1));
    int expected = -1;
    const auto [end, error] = std::from_chars(digits.data(), digits.data() + digits.size(), expected);
    result.checksum_matches = !digits.empty() && error == std::errc() && end == digits.data() + digits.size() &&
                              expected == marlin_checksum(body);
  }
  // As Marlin's strtol: spaces may follow the N, and an N without digits is line 0 (which the firmware's line
  // check then rejects, as it rejects a damaged number).
  long long number = 0;
  const char* begin = body.data() + 1;
  while (begin < body.data() + body.size() && (*begin == ' ' || *begin == '\t')) ++begin;
  const auto [end, error] = std::from_chars(begin, body.data() + body.size(), number);
  if (error != std::errc() || end == begin) {
    result.line_number = 0;
    result.command = std::string(trim(body.substr(static_cast<std::size_t>(begin - body.data()))));
    return result;
  }
  result.line_number = number;
  result.command = std::string(trim(body.substr(static_cast<std::size_t>(end - body.data()))));
  return result;
}

}  // namespace layerscan::printer
