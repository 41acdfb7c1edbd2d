// libFuzzer target for one line at a time (millions of executions per minute): parse_line must never crash,
// must keep every view inside the line, and a numbered, checksummed command must parse back to itself.
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <string_view>

#include "fuzz_checks.h"
#include "layerscan/gcode/parser.h"

using layerscan::fuzz::inside;
using layerscan::fuzz::require;

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  using namespace layerscan::gcode;
  const std::string_view text(reinterpret_cast<const char*>(data), size);
  Line line;
  parse_line(text, line);
  require(inside(line.code, line.raw) && inside(line.comment, line.raw) && inside(line.arguments, line.raw) &&
              inside(line.name, line.raw),
          "views point into the line");
  require(line.kind != LineKind::kInvalid || (!line.problem.empty() && line.problem_column >= 1), "problem named");
  for (std::uint8_t i = 0; i < line.word_count; ++i) {
    require(inside(line.words[i].text, line.raw), "word inside the line");
    require(!line.words[i].has_number || line.words[i].value == line.words[i].value, "no NaN");
  }
  // (A command near the length limit may exceed it once numbered: not a round-trip failure.)
  if (line.kind == LineKind::kCommand && !line.checksum && line.code.size() + 24 < ParseOptions{}.max_command_bytes) {
    const std::string stripped = strip_comments(line.code);
    const std::string numbered = format_numbered_line(123, stripped);
    Line again;
    parse_line(numbered, again);
    require(again.kind == LineKind::kCommand && again.checksum_ok() && again.line_number == 123, "round trip");
    require(again.letter == line.letter && again.number == line.number && again.subcode == line.subcode &&
                again.word_count == line.word_count && again.name == line.name,
            "same command after numbering");
    for (std::uint8_t i = 0; i < line.word_count; ++i) {
      require(again.words[i].letter == line.words[i].letter && again.words[i].text == line.words[i].text,
              "same words after numbering");
    }
  }
  return 0;
}
