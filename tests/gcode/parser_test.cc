#include "layerscan/gcode/parser.h"

#include <catch2/catch.hpp>
#include <sstream>
#include <string>

using layerscan::gcode::Line;
using layerscan::gcode::LineKind;
using layerscan::gcode::parse_line;

namespace {
Line parsed(std::string_view text) {
  Line line;
  parse_line(text, line);
  return line;
}
}  // namespace

TEST_CASE("command_word: the command as the firmware reads it", "[gcode][parser]") {
  using layerscan::gcode::command_word;
  CHECK(command_word("G1 X10 Y2") == "G1");
  CHECK(command_word("g01\tX1") == "G1");
  CHECK(command_word("M0110 N0") == "M110");
  CHECK(command_word("G00") == "G0");
  CHECK(command_word("m862.3 P\"MK3S\"") == "M862.3");
  CHECK(command_word("T0") == "T0");
  CHECK(command_word("SET_PRINT_STATS_INFO CURRENT_LAYER=3") == "SET_PRINT_STATS_INFO");
  CHECK(command_word("") == "");
}

TEST_CASE("parser: words without spaces, comments kept", "[gcode][parser]") {
  const Line line = parsed("G1X10Y-2.5E.3F1800 ; perimeter  ");
  REQUIRE(line.kind == LineKind::kCommand);
  CHECK(line.is('G', 1));
  REQUIRE(line.word_count == 4);
  CHECK(line.number_of('X') == 10.0);
  CHECK(line.number_of('Y') == -2.5);
  CHECK(line.number_of('E') == 0.3);
  CHECK(line.number_of('F') == 1800.0);
  CHECK(line.comment == "perimeter");
  CHECK(line.code == "G1X10Y-2.5E.3F1800");
}

TEST_CASE("parser: numbers are parsed to the correctly rounded double", "[gcode][parser]") {
  const char* texts[] = {"1300.28355", "0.1", "-.5", "117.505", "2.14748", "0.000001", "123456789.123456"};
  for (const char* text : texts) {
    const Line line = parsed(std::string("G1 E") + text);
    REQUIRE(line.kind == LineKind::kCommand);
    CHECK(*line.number_of('E') == std::stod(text));
  }
  CHECK(*parsed("G1 E12345678901234567.5").number_of('E') == 12345678901234567.5);
}

TEST_CASE("parser: flags, extended, host and string commands", "[gcode][parser]") {
  Line line = parsed("M84 X Y E");
  REQUIRE(line.kind == LineKind::kCommand);
  CHECK(line.word_count == 3);
  CHECK_FALSE(line.find('X')->has_number);

  line = parsed("M117 Layer 3 of 20: X=10");
  CHECK(line.is('M', 117));
  CHECK(line.word_count == 0);
  CHECK(line.arguments == "Layer 3 of 20: X=10");

  line = parsed("SET_PRINT_STATS_INFO CURRENT_LAYER=3 TOTAL_LAYER=20");
  REQUIRE(line.kind == LineKind::kCommand);
  CHECK(line.letter == 0);
  CHECK(line.name == "SET_PRINT_STATS_INFO");
  CHECK(line.argument("current_layer") == std::string_view("3"));
  CHECK(line.argument("TOTAL_LAYER") == std::string_view("20"));

  line = parsed("@layerscan snapshot layer=2 step=0");
  CHECK(line.kind == LineKind::kHostCommand);
  CHECK(line.name == "layerscan");
  CHECK(line.arguments == "snapshot layer=2 step=0");

  line = parsed("T1");
  CHECK(line.is('T', 1));
  line = parsed("M862.3 P \"MK3S\" ; printer model");
  CHECK(line.is('M', 862, 3));
  REQUIRE(line.find('P') != nullptr);
  CHECK(line.find('P')->is_string);
  CHECK(line.find('P')->text == "MK3S");
  line = parsed("G1 X10 (paren comment) Y20");
  CHECK(line.number_of('Y') == 20.0);
  CHECK(line.comment == "paren comment");
  CHECK(parsed("   ").kind == LineKind::kEmpty);
  CHECK(parsed(";LAYER:3").comment == "LAYER:3");
}

TEST_CASE("parser: line numbers and checksums verify and round-trip", "[gcode][parser]") {
  const std::string numbered = layerscan::gcode::format_numbered_line(12, "G1 X10 Y20");
  CHECK(numbered.rfind("N12 G1 X10 Y20*", 0) == 0);
  Line line = parsed(numbered);
  REQUIRE(line.kind == LineKind::kCommand);
  CHECK(line.line_number == 12);
  CHECK(line.checksum_ok());
  CHECK(line.number_of('Y') == 20.0);
  // A known value from the RepRap wiki: "N123 M105" has checksum 36... computed here independently.
  unsigned x = 0;
  for (char c : std::string("N123 M105")) x ^= static_cast<unsigned char>(c);
  CHECK(layerscan::gcode::compute_checksum("N123 M105") == x);

  std::string corrupted = numbered;
  corrupted[5] = '9';  // X10 -> X90
  line = parsed(corrupted);
  CHECK(line.kind == LineKind::kInvalid);
  CHECK(line.problem == "checksum mismatch");
  CHECK(layerscan::gcode::strip_comments("G1 X1 (a) Y2 ; c") == "G1 X1  Y2");
}

TEST_CASE("parser: malformed lines are invalid with a column, never reinterpreted", "[gcode][parser]") {
  struct Case {
    std::string text;
    std::string problem;
  };
  const Case cases[] = {
      {"G1 XNaN Y10", "not a finite number (NaN or Inf)"},
      {"G1 X10 Y-inf", "not a finite number (NaN or Inf)"},
      {"G1 E+Infinity", "not a finite number (NaN or Inf)"},
      {"G1 Xnan", "not a finite number (NaN or Inf)"},
      {"G1 X nan", "not a finite number (NaN or Inf)"},
      {"G1 Xnanny", "letters without a number (a word?)"},
      {"G1 X1.2.3", "number with two dots"},
      {"G1 X0 Y{machine_depth}", "unexpected character after a word letter"},
      {"G1 X-", "malformed number"},
      {std::string("G1 X1\0\x01\x02", 8), "binary junk (control byte)"},
      {"G1 X\xff\xfe", "non-ASCII byte in the command"},
      {"G1 X10 X20", "the same word twice"},
      {"G90 G1 X10", "two commands on one line"},
      {"X10 Y10", "no command (a parameter without G/M/T)"},
      {std::string(5000, 'G'), "over-long line"},
      {"G1 X10 (unterminated", "unterminated ( comment"},
      {"G1 X10*300", "malformed checksum"},
  };
  for (const Case& c : cases) {
    INFO(c.text);
    const Line line = parsed(c.text);
    CHECK(line.kind == LineKind::kInvalid);
    CHECK(line.problem == c.problem);
    CHECK(line.problem_column > 0);
  }
  // Invalid UTF-8 in a comment keeps the command but marks the comment untrusted.
  const Line line = parsed("G1 X1 ; caf\xe9");
  CHECK(line.kind == LineKind::kCommand);
  CHECK_FALSE(line.comment_is_valid_utf8);
  CHECK(parsed("G1 X1 ; 200\xc2\xb0"
               "C")
            .comment_is_valid_utf8);
}

TEST_CASE("parser: line reader splits a stream, CRLF and over-long lines included", "[gcode][parser]") {
  std::string text = "G28\r\nG1 X1\n" + std::string(1000, ';') + "\nM84";
  std::istringstream input(text);
  layerscan::gcode::LineReader reader(input, 300);
  std::string_view line;
  std::size_t number = 0;
  bool truncated = false;
  REQUIRE(reader.next(line, number, truncated));
  CHECK(line == "G28");
  REQUIRE(reader.next(line, number, truncated));
  CHECK(line == "G1 X1");
  REQUIRE(reader.next(line, number, truncated));
  CHECK(truncated);
  CHECK(number == 3);
  REQUIRE(reader.next(line, number, truncated));
  CHECK(line == "M84");
  CHECK(number == 4);
  CHECK_FALSE(reader.next(line, number, truncated));
}

TEST_CASE("parser: exact formatting round-trips", "[gcode][parser]") {
  for (double value : {0.1 + 0.2, 102.35, 1300.28355 - 5.0 + 5.0, -0.000123, 220.0}) {
    const Line line = parsed("G1 X" + layerscan::gcode::format_exact(value));
    REQUIRE(line.kind == LineKind::kCommand);
    CHECK(*line.number_of('X') == value);
  }
  CHECK(layerscan::gcode::format_fixed(10.0, 3) == "10");
  CHECK(layerscan::gcode::format_fixed(-0.0001, 3) == "0");
  CHECK(layerscan::gcode::format_fixed(2.5, 3) == "2.5");
}

TEST_CASE("parser: quoted semicolons, checksums after spaces, line numbers and command numbers", "[gcode][parser]") {
  Line line = parsed("M118 \"a;b\" ; note");
  CHECK(line.is('M', 118));
  CHECK(line.arguments == "\"a;b\"");
  CHECK(line.comment == "note");
  line = parsed("M118 \"open;b");  // an unclosed quote: no comment at all
  CHECK(line.arguments == "\"open;b");
  CHECK(line.comment.empty());
  CHECK(parsed("%").kind == LineKind::kEmpty);

  const std::string numbered = "N7 G1 X1 ";
  const std::string with_checksum = numbered + "*" + std::to_string(layerscan::gcode::compute_checksum(numbered));
  line = parsed(with_checksum);
  REQUIRE(line.kind == LineKind::kCommand);
  CHECK(line.line_number == 7);
  CHECK(line.checksum_ok());
  CHECK(line.code == "G1 X1");

  line = parsed("@layerscan  end layer=3 ");
  CHECK(line.kind == LineKind::kHostCommand);
  CHECK(line.code == "@layerscan  end layer=3");
  CHECK(line.arguments == "end layer=3");

  struct Case {
    std::string text;
    std::string problem;
    std::size_t column;
  };
  const Case cases[] = {
      {"N5", "line number without a command", 3},
      {"N5X1", "malformed line number", 3},
      {"G1.x", "malformed command number", 4},
      {"G1.2.3", "malformed command number", 5},
      {"G1234567", "command number too large", 8},
      {"G1 X1 *", "malformed checksum", 7},
      {"FOO-BAR", "unexpected character in the command name", 4},
      {"G1#", "unexpected character after the command", 3},
      {"1 G1", "line does not start with a command", 1},
  };
  for (const Case& c : cases) {
    INFO(c.text);
    line = parsed(c.text);
    CHECK(line.kind == LineKind::kInvalid);
    CHECK(line.problem == c.problem);
    CHECK(line.problem_column == c.column);
  }
  // A control byte in the comment, named at its own column.
  line = parsed("G1 X1 ; bad \x01");
  CHECK(line.kind == LineKind::kInvalid);
  CHECK(line.problem == "binary junk (control byte)");
  CHECK(line.problem_column == 13);
}
