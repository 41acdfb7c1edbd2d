// libFuzzer target: arbitrary bytes through the G-code parser, the machine model, the analysis and, for small
// inputs, injection + its neutrality check. Bad input may be refused (layerscan::Error); it must never crash,
// trip a sanitizer, break a parser invariant, or produce an injected file that the check finds not neutral.
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <string_view>

#include "fuzz_checks.h"
#include "layerscan/common/error.h"
#include "layerscan/gcode/injector.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/gcode/toolpath.h"

using layerscan::fuzz::inside;
using layerscan::fuzz::require;

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  using namespace layerscan::gcode;
  const std::string_view text(reinterpret_cast<const char*>(data), size);
  Line line;
  LineSplitter splitter(text);
  std::string_view view;
  std::size_t number = 0;
  Machine machine{MachineProfile{}};
  while (splitter.next(view, number)) {
    parse_line(view, line);
    require(line.word_count <= Line::kMaxWords, "word count");
    require(inside(line.code, line.raw) && inside(line.comment, line.raw) && inside(line.arguments, line.raw),
            "views point into the line");
    for (std::uint8_t i = 0; i < line.word_count; ++i) {
      require(inside(line.words[i].text, line.raw), "word text inside the line");
      require(line.words[i].letter >= 'A' && line.words[i].letter <= 'Z', "upper-case word letter");
      require(!line.words[i].has_number || line.words[i].value == line.words[i].value, "no NaN values");
    }
    require(line.kind != LineKind::kInvalid || !line.problem.empty(), "invalid lines say why");
    if (line.kind == LineKind::kCommand && line.letter != 0 && !line.checksum &&
        line.code.size() + 24 < ParseOptions{}.max_command_bytes) {
      // Numbering a valid command and parsing it back gives the same command and a valid checksum.
      const std::string numbered = format_numbered_line(7, strip_comments(line.code));
      Line again;
      parse_line(numbered, again);
      require(again.kind == LineKind::kCommand && again.checksum_ok() && again.line_number == 7, "numbered line");
      require(again.letter == line.letter && again.number == line.number && again.word_count == line.word_count,
              "numbered line keeps its words");
    }
    machine.execute(line, number);
  }
  if (size > 8192) return 0;
  PrintAnalysis analysis;
  try {
    analysis = analyze_print(text, MachineProfile{});
  } catch (const layerscan::GcodeError&) {
    require(uses_cr_line_endings(text), "analysis refuses only CR-only files");
    return 0;
  }
  require(analysis.line_count == number, "analysis sees every line");
  try {
    const InjectionOptions options;
    const InjectionResult result = inject_scans(text, MachineProfile{}, options);
    const NeutralityReport report = verify_injection(text, result.output, MachineProfile{}, options.plan);
    if (!report.neutral) {
      std::fprintf(stderr, "not neutral: %s\n", report.problems.front().c_str());
      std::abort();
    }
  } catch (const layerscan::Error&) {
    // Refusing a file is a correct answer.
  }
  return 0;
}
