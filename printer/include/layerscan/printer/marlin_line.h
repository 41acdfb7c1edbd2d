// The wire form of a host command for Marlin: "N<n> <command>*<checksum>", the checksum being the XOR of all
// bytes before '*'. Marlin keeps at most MAX_CMD_SIZE = 96 bytes per line including its terminating NUL and
// silently truncates longer lines (which then fail the checksum forever), so the host refuses them up front.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>

namespace layerscan::printer {

inline constexpr std::size_t kMarlinMaxCommandBytes = 96;  // MAX_CMD_SIZE, including the terminating NUL

// The command part of a G-code line: ';' comment removed, surrounding whitespace trimmed. Empty for blank
// and comment-only lines (which must never be sent: Marlin answers them with no ok).
std::string strip_gcode_comment(std::string_view line);

std::uint8_t marlin_checksum(std::string_view bytes);

// "N<line_number> <command>*<checksum>" without the newline.
std::string frame_marlin_line(long long line_number, std::string_view command);

// A line as the firmware receives it, split into its parts.
struct ReceivedLine {
  std::optional<long long> line_number;  // N, when the line starts with it
  std::string command;                   // between "N.. " and '*', trimmed (the whole line if unnumbered)
  bool has_checksum = false;
  bool checksum_matches = false;
};
ReceivedLine parse_received_line(std::string_view line);

}  // namespace layerscan::printer
