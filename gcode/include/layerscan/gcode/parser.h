// Streaming, allocation-free G-code line parser: one `Line` view per text line, pointing into the caller's text.
//
//   layerscan::gcode::Line line;
//   layerscan::gcode::parse_line("N12 G1X10Y-2.5E.3F1800*93 ; perimeter", line);
//   line.is('G', 1);           // true
//   line.find('X')->value;     // 10.0
//   line.comment;              // "perimeter"
//   line.checksum_ok();        // verified against the XOR of the bytes before '*'
//
// Tolerant but never silently wrong: a line that is not G-code (binary junk, invalid UTF-8 in the command,
// over-long, `NaN`, `1.2.3`, `1e5`, a `{placeholder}`, a bad checksum) parses as LineKind::kInvalid with a
// `problem` naming the column; callers report it with the line number and do not execute it.
// A Line only holds std::string_views: keep the text alive while the Line is used.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <iosfwd>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

namespace layerscan::gcode {

// One `<letter><value>` word. `letter` is upper-case. A word without a number (`G28 X`, `M84 E`) is a flag.
struct Word {
  char letter = 0;
  double value = 0.0;       // meaningful only when has_number
  bool has_number = false;  // `X10` -> true, `X` -> false
  bool is_string = false;   // `P "MK3S"`: `text` holds the unquoted string
  std::string_view text;    // the value exactly as written (digits, or the string without quotes)
};

enum class LineKind : std::uint8_t {
  kEmpty,        // blank, only a comment, or `%`
  kCommand,      // G/M/T/D command, or a Klipper-style extended command (`SET_PRINT_STATS_INFO CURRENT_LAYER=3`)
  kHostCommand,  // `@command ...`: OctoPrint host command, never for the firmware (our `@layerscan` markers)
  kInvalid,      // not G-code; see Line::problem
};

struct Line {
  static constexpr std::size_t kMaxWords = 24;

  LineKind kind = LineKind::kEmpty;
  std::string_view raw;            // the whole line, without the line ending
  std::string_view code;           // the command part: after the N word, before '*' / ';', trimmed; comments in ()
  std::string_view comment;        // text after ';' (leading spaces dropped), or of the first `( )` comment
  std::string_view problem;        // why kind == kInvalid (static text); empty otherwise
  std::size_t problem_column = 0;  // 1-based column of the problem in `raw`

  // Command identity. `letter` is 'G', 'M', 'T' or 'D' with `number` (and `subcode` for `M862.3`, -1 if none);
  // for an extended command `letter` is 0 and `name` holds it (`SET_PRINT_STATS_INFO`); for a host command
  // `name` is the word after '@'.
  char letter = 0;
  int number = -1;
  int subcode = -1;
  std::string_view name;

  // Parameters of a letter command (not including the command word itself).
  std::array<Word, kMaxWords> words{};
  std::uint8_t word_count = 0;
  // Free text after the command for M117/M118/M23/M28/M30/M32/M928 and the argument text of extended and host
  // commands (`CURRENT_LAYER=3 TOTAL_LAYER=20`).
  std::string_view arguments;

  std::optional<long long> line_number;  // the leading N word, when present
  std::optional<unsigned> checksum;      // the value after '*', when present
  unsigned computed_checksum = 0;        // XOR of raw's bytes before '*' (valid when checksum is set)
  bool comment_is_valid_utf8 = true;     // false: comment kept but not trusted for markers

  bool is(char command_letter, int command_number) const {
    return kind == LineKind::kCommand && letter == command_letter && number == command_number;
  }
  bool is(char command_letter, int command_number, int command_subcode) const {
    return is(command_letter, command_number) && subcode == command_subcode;
  }
  bool checksum_ok() const { return checksum.has_value() && *checksum == computed_checksum; }
  const Word* find(char word_letter) const;
  bool has(char word_letter) const { return find(word_letter) != nullptr; }
  // Value of a numeric word, or nullopt when absent or a flag.
  std::optional<double> number_of(char word_letter) const;
  // For extended commands: the value of `KEY=value` in `arguments` (case-insensitive key), if present.
  std::optional<std::string_view> argument(std::string_view key) const;
};

// Line::problem of a word whose value is NaN or Inf (`G1 Xnan`): a firmware's strtod reads it as a number, so
// callers refuse such a file rather than skip the line.
inline constexpr std::string_view kNonFiniteNumber = "not a finite number (NaN or Inf)";

struct ParseOptions {
  // Longer lines are invalid (Marlin's own buffer is 96 bytes; slicer config comments reach ~500).
  std::size_t max_line_bytes = 4096;
  // The command part (without comment) beyond this is invalid: no firmware accepts it.
  std::size_t max_command_bytes = 256;
  // Reject a checksummed line whose checksum does not match (a corrupted file or link).
  bool verify_checksums = true;
};

// Parses one line (without or with its trailing '\n' / "\r\n"). Never throws; `out` is fully overwritten.
void parse_line(std::string_view text, Line& out, const ParseOptions& options = {});

// --- Checksums and line numbering (the serial protocol of Marlin/RepRap) ---

// XOR of all bytes of `text`.
unsigned compute_checksum(std::string_view text);
// "N<n> <command>*<checksum>" (command without comment, trimmed by the caller).
std::string format_numbered_line(long long line_number, std::string_view command);
// The line without `;` comments and `( )` comments (a `( )` comment between words becomes one space), trailing
// spaces trimmed. Quoted strings are kept intact.
std::string strip_comments(std::string_view text);
// The command word of a command without its comment and leading spaces ("G1" of "g01 X10"): what stands before
// the first space or tab, upper-cased, leading zeros of a G or M number dropped as the firmware reads them
// ("G01" is G1, "M0110" M110). Empty for an empty command.
std::string command_word(std::string_view command);

// --- Streaming over text ---

// True when the text's first line ending is a lone CR (classic Mac OS). Such files are refused, not split at CR:
// every line splitter here, the stream reader and the hosts we feed (OctoPrint counts LF) end lines at LF, the
// neutrality proof compares line for line, and a lone CR elsewhere is junk to report rather than a line break.
// No current slicer writes CR-only files; converting one is a single `tr`.
bool uses_cr_line_endings(std::string_view text);

// Splits text into lines without copying. Handles "\n", "\r\n" and a last line without a newline; a lone CR is
// not a line end (see uses_cr_line_endings).
class LineSplitter {
 public:
  explicit LineSplitter(std::string_view text) : text_(text) {}
  // Next line without its ending; false at the end. `number` is 1-based.
  bool next(std::string_view& line, std::size_t& number);

 private:
  std::string_view text_;
  std::size_t position_ = 0;
  std::size_t number_ = 0;
};

// Reads lines from a stream through a fixed buffer (no per-line allocation). A line longer than the buffer is
// returned truncated with `truncated` set (report it as over-long); the rest of it is skipped. The view is
// valid until the next call.
class LineReader {
 public:
  explicit LineReader(std::istream& input, std::size_t buffer_bytes = 1 << 16);
  bool next(std::string_view& line, std::size_t& number, bool& truncated);

 private:
  bool refill();
  std::istream& input_;
  std::vector<char> buffer_;
  std::size_t begin_ = 0;
  std::size_t end_ = 0;
  std::size_t number_ = 0;
  bool eof_ = false;
  bool skip_rest_ = false;
};

// Shortest decimal text that parses back to exactly `value` ("1.5", "102.35000000000001"): used wherever a
// value written into G-code must restore the machine state bit for bit.
std::string format_exact(double value);
// Fixed decimals with trailing zeros and a trailing dot removed ("10", "2.5", "-0.3").
std::string format_fixed(double value, int decimals);

}  // namespace layerscan::gcode
