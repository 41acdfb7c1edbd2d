#include "layerscan/gcode/parser.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstring>
#include <istream>

#include "layerscan/common/text.h"

namespace layerscan::gcode {
namespace {

constexpr double kPowersOfTen[] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8,  1e9,  1e10, 1e11,
                                   1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

bool is_space(char c) { return c == ' ' || c == '\t'; }
bool is_digit(char c) { return c >= '0' && c <= '9'; }
bool is_letter(char c) { return (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z'); }
char to_upper(char c) { return (c >= 'a' && c <= 'z') ? static_cast<char>(c - 'a' + 'A') : c; }
bool is_printable_ascii(unsigned char c) { return c >= 0x20 && c < 0x7F; }

// Commands whose whole remaining text is one free-form string (it must not be split into words).
bool takes_string_argument(char letter, int number) {
  if (letter != 'M') return false;
  switch (number) {
    case 23:   // select SD file
    case 28:   // begin SD write
    case 30:   // delete SD file
    case 32:   // select and start
    case 117:  // LCD message
    case 118:  // serial echo
    case 928:  // start SD logging
      return true;
    default:
      return false;
  }
}

// Returns false for malformed UTF-8 (overlong forms, surrogates and code points above U+10FFFF included).
bool is_valid_utf8(std::string_view text) {
  std::size_t i = 0;
  const std::size_t n = text.size();
  while (i < n) {
    const unsigned char c = static_cast<unsigned char>(text[i]);
    if (c < 0x80) {
      ++i;
      continue;
    }
    std::size_t length = 0;
    unsigned code_point = 0;
    if ((c & 0xE0) == 0xC0) {
      length = 2;
      code_point = c & 0x1F;
    } else if ((c & 0xF0) == 0xE0) {
      length = 3;
      code_point = c & 0x0F;
    } else if ((c & 0xF8) == 0xF0) {
      length = 4;
      code_point = c & 0x07;
    } else {
      return false;
    }
    if (i + length > n) return false;
    for (std::size_t k = 1; k < length; ++k) {
      const unsigned char follow = static_cast<unsigned char>(text[i + k]);
      if ((follow & 0xC0) != 0x80) return false;
      code_point = (code_point << 6) | (follow & 0x3F);
    }
    if ((length == 2 && code_point < 0x80) || (length == 3 && code_point < 0x800) ||
        (length == 4 && code_point < 0x10000) || code_point > 0x10FFFF ||
        (code_point >= 0xD800 && code_point <= 0xDFFF)) {
      return false;
    }
    i += length;
  }
  return true;
}

// `nan`, `inf` or `infinity` (any case, optionally signed) up to the end of the word: strtod, and with it a
// firmware, reads these as numbers.
bool is_non_finite_number(std::string_view text) {
  if (!text.empty() && (text.front() == '-' || text.front() == '+')) text.remove_prefix(1);
  std::size_t end = 0;
  while (end < text.size() && is_letter(text[end])) ++end;
  if (end < text.size() && !is_space(text[end]) && text[end] != '(') return false;
  std::string word(text.substr(0, end));
  for (char& c : word) c = to_upper(c);
  return word == "NAN" || word == "INF" || word == "INFINITY";
}

void reset(Line& out) {
  out.kind = LineKind::kEmpty;
  out.raw = {};
  out.code = {};
  out.comment = {};
  out.problem = {};
  out.problem_column = 0;
  out.letter = 0;
  out.number = -1;
  out.subcode = -1;
  out.name = {};
  out.word_count = 0;
  out.arguments = {};
  out.line_number.reset();
  out.checksum.reset();
  out.computed_checksum = 0;
  out.comment_is_valid_utf8 = true;
}

void fail(Line& out, std::string_view problem, std::size_t index) {
  out.kind = LineKind::kInvalid;
  out.problem = problem;
  out.problem_column = index + 1;
}

// Parses `[+-]digits[.digits]` at text[i]; on success sets value, advances i and returns true.
// Returns false without consuming anything when there is no digit; two dots are reported by the caller.
bool parse_number(std::string_view text, std::size_t& i, double& value) {
  const std::size_t start = i;
  std::size_t k = i;
  bool negative = false;
  if (k < text.size() && (text[k] == '-' || text[k] == '+')) {
    negative = text[k] == '-';
    ++k;
  }
  std::uint64_t mantissa = 0;
  int digits = 0;
  int significant = 0;
  int fraction_digits = 0;
  while (k < text.size() && is_digit(text[k])) {
    mantissa = mantissa * 10 + static_cast<unsigned>(text[k] - '0');
    if (mantissa != 0) ++significant;
    ++digits;
    ++k;
    if (significant > 18) break;
  }
  if (k < text.size() && text[k] == '.') {
    ++k;
    while (k < text.size() && is_digit(text[k])) {
      if (significant <= 18) {
        mantissa = mantissa * 10 + static_cast<unsigned>(text[k] - '0');
        if (mantissa != 0) ++significant;
        ++fraction_digits;
      } else {
        significant = 99;  // too long for the fast path
      }
      ++digits;
      ++k;
    }
  }
  if (digits == 0) return false;
  while (k < text.size() && is_digit(text[k])) {
    significant = 99;
    ++k;
  }
  if (significant <= 15 && fraction_digits <= 22) {
    // Exact integer divided by an exact power of ten: the correctly rounded result (Clinger's fast path).
    value = static_cast<double>(mantissa) / kPowersOfTen[fraction_digits];
  } else {
    const char* first = text.data() + start + ((text[start] == '-' || text[start] == '+') ? 1 : 0);
    double parsed = 0.0;
    std::from_chars(first, text.data() + k, parsed);
    value = parsed;
  }
  if (negative) value = -value;
  i = k;
  return true;
}

// Words of a letter command in code[i..]; returns false (and marks `out` invalid) on malformed input.
bool parse_words(std::string_view raw, std::size_t code_end, std::size_t i, Line& out) {
  while (i < code_end) {
    const char c = raw[i];
    if (is_space(c)) {
      ++i;
      continue;
    }
    if (c == '(') {
      const std::size_t close = raw.find(')', i + 1);
      if (close == std::string_view::npos || close >= code_end) {
        fail(out, "unterminated ( comment", i);
        return false;
      }
      if (out.comment.empty()) out.comment = trim(raw.substr(i + 1, close - i - 1));
      i = close + 1;
      continue;
    }
    if (!is_letter(c)) {
      if (c == '.' || c == '-' || c == '+' || is_digit(c)) {
        fail(out, "number without a letter", i);
      } else if (static_cast<unsigned char>(c) >= 0x80) {
        fail(out, "non-ASCII byte in the command", i);
      } else {
        fail(out, "unexpected character in the command", i);
      }
      return false;
    }
    const char letter = to_upper(c);
    if (letter == 'G' || letter == 'M') {
      fail(out, "two commands on one line", i);
      return false;
    }
    if (out.word_count == Line::kMaxWords) {
      fail(out, "too many words", i);
      return false;
    }
    for (std::uint8_t w = 0; w < out.word_count; ++w) {
      if (out.words[w].letter == letter) {
        fail(out, "the same word twice", i);
        return false;
      }
    }
    Word& word = out.words[out.word_count];
    word.letter = letter;
    word.has_number = false;
    word.is_string = false;
    word.value = 0.0;
    word.text = {};
    std::size_t k = i + 1;
    while (k < code_end && is_space(raw[k])) ++k;  // `X 10` is `X10` (spaces are insignificant in RS274)
    if (k < code_end && raw[k] == '"') {
      const std::size_t close = raw.find('"', k + 1);
      if (close == std::string_view::npos || close >= code_end) {
        fail(out, "unterminated string", k);
        return false;
      }
      word.is_string = true;
      word.text = raw.substr(k + 1, close - k - 1);
      i = close + 1;
    } else {
      const std::size_t number_start = k;
      double value = 0.0;
      if (k < code_end && parse_number(raw.substr(0, code_end), k, value)) {
        if (k < code_end && (raw[k] == '.' || raw[k] == '-' || raw[k] == '+')) {
          fail(out, raw[k] == '.' ? "number with two dots" : "malformed number", k);
          return false;
        }
        word.has_number = true;
        word.value = value;
        word.text = raw.substr(number_start, k - number_start);
        i = k;
      } else {
        // A flag word; it must stand alone, or `XNaN`, `X-` and `X{var}` would be silently misread.
        if (number_start < code_end && is_non_finite_number(raw.substr(number_start, code_end - number_start))) {
          fail(out, kNonFiniteNumber, i);  // `X nan` too: strtod skips the space
          return false;
        }
        k = i + 1;
        if (k < code_end && !is_space(raw[k]) && raw[k] != '(') {
          if (is_letter(raw[k])) {
            fail(out, "letters without a number (a word?)", i);
          } else if (raw[k] == '-' || raw[k] == '+' || raw[k] == '.') {
            fail(out, "malformed number", k);
          } else {
            fail(out, "unexpected character after a word letter", k);
          }
          return false;
        }
        i = k;
      }
    }
    ++out.word_count;
  }
  return true;
}

}  // namespace

const Word* Line::find(char word_letter) const {
  for (std::uint8_t i = 0; i < word_count; ++i) {
    if (words[i].letter == word_letter) return &words[i];
  }
  return nullptr;
}

std::optional<double> Line::number_of(char word_letter) const {
  const Word* word = find(word_letter);
  if (word == nullptr || !word->has_number) return std::nullopt;
  return word->value;
}

std::optional<std::string_view> Line::argument(std::string_view key) const {
  std::string_view rest = arguments;
  while (!rest.empty()) {
    while (!rest.empty() && is_space(rest.front())) rest.remove_prefix(1);
    const std::size_t end = std::min(rest.find_first_of(" \t"), rest.size());
    const std::string_view token = rest.substr(0, end);
    rest.remove_prefix(end);
    const std::size_t equals = token.find('=');
    if (equals == std::string_view::npos || equals != key.size()) continue;
    bool same = true;
    for (std::size_t i = 0; i < key.size(); ++i) same = same && to_upper(token[i]) == to_upper(key[i]);
    if (same) return token.substr(equals + 1);
  }
  return std::nullopt;
}

namespace {

// parse_line's steps, in the order it takes them. They run once per line of every file (the parser's hot loop),
// so they are small inline functions the compiler folds back into parse_line. Each one that can reject the line
// marks `out` invalid and returns false.

// Where the comment starts: the first ';' outside a quoted string (text.size() when there is none).
inline std::size_t find_comment_start(std::string_view text) {
  const char* semicolon = static_cast<const char*>(std::memchr(text.data(), ';', text.size()));
  if (semicolon == nullptr) return text.size();
  const std::size_t first = static_cast<std::size_t>(semicolon - text.data());
  if (std::memchr(text.data(), '"', first) == nullptr) return first;
  bool in_string = false;
  for (std::size_t i = 0; i < text.size(); ++i) {
    if (text[i] == '"') in_string = !in_string;
    if (text[i] == ';' && !in_string) return i;
  }
  return text.size();
}

// The comment after text[comment_start] (a ';'): rejects control bytes, notes whether non-ASCII text is UTF-8.
inline bool read_comment(std::string_view text, std::size_t comment_start, Line& out) {
  const std::string_view comment = text.substr(comment_start + 1);
  bool plain = true;
  for (std::size_t i = 0; i < comment.size(); ++i) {
    const unsigned char byte = static_cast<unsigned char>(comment[i]);
    if (!is_printable_ascii(byte) && byte != '\t') {
      plain = false;
      if (byte < 0x20 || byte == 0x7F) {
        fail(out, "binary junk (control byte)", comment_start + 1 + i);
        return false;
      }
    }
  }
  if (!plain) out.comment_is_valid_utf8 = is_valid_utf8(comment);
  out.comment = trim(comment);
  return true;
}

// The command text[begin..end) may hold printable ASCII and tabs only.
inline bool check_command_bytes(std::string_view text, std::size_t begin, std::size_t end, Line& out) {
  for (std::size_t k = begin; k < end; ++k) {
    const unsigned char byte = static_cast<unsigned char>(text[k]);
    if (!is_printable_ascii(byte) && byte != '\t') {
      fail(out, byte >= 0x80 ? "non-ASCII byte in the command" : "binary junk (control byte)", k);
      return false;
    }
  }
  return true;
}

// Checksum: everything from the first '*' on, which must be a number 0..255 alone. Records and checks it, and
// moves code_end back to the end of the command before it.
inline bool strip_checksum(std::string_view text, std::size_t begin, std::size_t& code_end, Line& out,
                           const ParseOptions& options) {
  const void* star = std::memchr(text.data() + begin, '*', code_end - begin);
  if (star == nullptr) return true;
  const std::size_t star_index = static_cast<std::size_t>(static_cast<const char*>(star) - text.data());
  std::size_t k = star_index + 1;
  unsigned value = 0;
  std::size_t digits = 0;
  while (k < code_end && is_digit(text[k]) && digits < 4) {
    value = value * 10 + static_cast<unsigned>(text[k] - '0');
    ++digits;
    ++k;
  }
  if (digits == 0 || k != code_end || value > 255) {
    fail(out, "malformed checksum", star_index);
    return false;
  }
  out.checksum = value;
  out.computed_checksum = compute_checksum(text.substr(0, star_index));
  if (options.verify_checksums && value != out.computed_checksum) {
    fail(out, "checksum mismatch", star_index);
    return false;
  }
  code_end = star_index;
  while (code_end > begin && is_space(text[code_end - 1])) --code_end;
  return true;
}

// `@name arguments` at text[i]: a command for the host, not the firmware.
inline void read_host_command(std::string_view text, std::size_t i, std::size_t code_end, Line& out) {
  out.kind = LineKind::kHostCommand;
  std::size_t k = i + 1;
  while (k < code_end && !is_space(text[k])) ++k;
  out.name = text.substr(i + 1, k - i - 1);
  out.code = text.substr(i, code_end - i);
  out.arguments = trim(text.substr(k, code_end - k));
}

// A leading line number `N<digits>`, if there is one: records it and moves i to the command after it.
inline bool read_line_number(std::string_view text, std::size_t& i, std::size_t code_end, Line& out) {
  if (!((text[i] == 'N' || text[i] == 'n') && i + 1 < code_end && is_digit(text[i + 1]))) return true;
  std::size_t k = i + 1;
  long long number = 0;
  while (k < code_end && is_digit(text[k])) {
    if (number > 100000000000000LL) {
      fail(out, "line number too large", k);
      return false;
    }
    number = number * 10 + (text[k] - '0');
    ++k;
  }
  if (k < code_end && !is_space(text[k])) {
    fail(out, "malformed line number", k);
    return false;
  }
  out.line_number = number;
  while (k < code_end && is_space(text[k])) ++k;
  i = k;
  if (i == code_end) {
    fail(out, "line number without a command", i);
    return false;
  }
  return true;
}

// A G, M, T or D command at text[i] (its letter upper-cased), a digit after the letter: the number, an optional
// `.subcode`, then either one free-form string argument or the words.
inline void read_numbered_command(std::string_view text, std::size_t i, std::size_t code_end, char letter, Line& out) {
  std::size_t k = i + 1;
  int number = 0;
  while (k < code_end && is_digit(text[k])) {
    if (number > 99999) {
      fail(out, "command number too large", k);
      return;
    }
    number = number * 10 + (text[k] - '0');
    ++k;
  }
  if (k < code_end && text[k] == '.') {
    ++k;
    if (k >= code_end || !is_digit(text[k])) {
      fail(out, "malformed command number", k);
      return;
    }
    int subcode = 0;
    while (k < code_end && is_digit(text[k]) && subcode < 1000) {
      subcode = subcode * 10 + (text[k] - '0');
      ++k;
    }
    if (k < code_end && (is_digit(text[k]) || text[k] == '.')) {
      fail(out, "malformed command number", k);
      return;
    }
    out.subcode = subcode;
  }
  out.kind = LineKind::kCommand;
  out.letter = letter;
  out.number = number;
  if (takes_string_argument(letter, number)) {
    out.arguments = trim(text.substr(k, code_end - k));
    return;
  }
  if (k < code_end && !is_space(text[k]) && !is_letter(text[k]) && text[k] != '(') {
    fail(out, "unexpected character after the command", k);
    return;
  }
  parse_words(text, code_end, k, out);
}

// Extended command (Klipper, RepRapFirmware meta commands, macros) at text[i]: NAME args...
inline void read_extended_command(std::string_view text, std::size_t i, std::size_t code_end, Line& out) {
  std::size_t k = i;
  while (k < code_end && (is_letter(text[k]) || is_digit(text[k]) || text[k] == '_')) ++k;
  if (k < code_end && !is_space(text[k])) {
    fail(out, "unexpected character in the command name", k);
    return;
  }
  out.kind = LineKind::kCommand;
  out.letter = 0;
  out.name = text.substr(i, k - i);
  out.arguments = trim(text.substr(k, code_end - k));
}

}  // namespace

void parse_line(std::string_view text, Line& out, const ParseOptions& options) {
  reset(out);
  while (!text.empty() && (text.back() == '\n' || text.back() == '\r')) text.remove_suffix(1);
  out.raw = text;
  if (text.size() > options.max_line_bytes) {
    fail(out, "over-long line", options.max_line_bytes);
    return;
  }
  const std::size_t comment_start = find_comment_start(text);
  if (comment_start < text.size() && !read_comment(text, comment_start, out)) return;

  std::size_t i = 0;
  while (i < comment_start && is_space(text[i])) ++i;
  std::size_t code_end = comment_start;
  while (code_end > i && (is_space(text[code_end - 1]) || text[code_end - 1] == '\r')) --code_end;
  if (i == code_end) return;  // blank or comment only
  if (code_end - i > options.max_command_bytes) {
    fail(out, "over-long command", i + options.max_command_bytes);
    return;
  }
  if (!check_command_bytes(text, i, code_end, out)) return;
  if (text[i] == '%' && code_end == i + 1) return;  // RS274 program delimiter
  if (!strip_checksum(text, i, code_end, out, options)) return;
  if (text[i] == '@') {
    read_host_command(text, i, code_end, out);
    return;
  }
  if (!read_line_number(text, i, code_end, out)) return;
  out.code = text.substr(i, code_end - i);

  if (!is_letter(text[i])) {
    fail(out, "line does not start with a command", i);
    return;
  }
  const char letter = to_upper(text[i]);
  if (i + 1 < code_end && is_digit(text[i + 1]) && (letter == 'G' || letter == 'M' || letter == 'T' || letter == 'D')) {
    read_numbered_command(text, i, code_end, letter, out);
    return;
  }
  if (i + 1 < code_end && (is_digit(text[i + 1]) || text[i + 1] == '.' || text[i + 1] == '-')) {
    fail(out, "no command (a parameter without G/M/T)", i);
    return;
  }
  read_extended_command(text, i, code_end, out);
}

unsigned compute_checksum(std::string_view text) {
  unsigned checksum = 0;
  for (const char c : text) checksum ^= static_cast<unsigned char>(c);
  return checksum & 0xFFu;
}

std::string format_numbered_line(long long line_number, std::string_view command) {
  std::string result;
  result.reserve(command.size() + 24);
  result += 'N';
  result += std::to_string(line_number);
  result += ' ';
  result.append(command);
  const unsigned checksum = compute_checksum(result);
  result += '*';
  result += std::to_string(checksum);
  return result;
}

std::string strip_comments(std::string_view text) {
  std::string result;
  result.reserve(text.size());
  bool in_string = false;
  bool in_paren = false;
  for (const char c : text) {
    if (c == '\n' || c == '\r') break;
    if (in_paren) {
      if (c == ')') in_paren = false;
      continue;
    }
    if (c == '"') in_string = !in_string;
    if (!in_string && c == ';') break;
    if (!in_string && c == '(') {
      in_paren = true;
      // The comment separated what stood around it (`X()P` is the flags X and P): keep them apart.
      if (!result.empty() && !is_space(result.back())) result += ' ';
      continue;
    }
    result += c;
  }
  while (!result.empty() && is_space(result.back())) result.pop_back();
  return result;
}

std::string command_word(std::string_view command) {
  std::size_t end = 0;
  while (end < command.size() && !is_space(command[end])) ++end;
  std::string word(command.substr(0, end));
  for (char& c : word) c = to_upper(c);
  if (word.size() > 2 && (word[0] == 'G' || word[0] == 'M') && word[1] == '0') {
    const std::size_t first_digit = word.find_first_not_of('0', 1);
    word = word.substr(0, 1) + (first_digit == std::string::npos ? "0" : word.substr(first_digit));
  }
  return word;
}

bool uses_cr_line_endings(std::string_view text) {
  const std::size_t end = text.find_first_of("\r\n");
  return end != std::string_view::npos && text[end] == '\r' && (end + 1 == text.size() || text[end + 1] != '\n');
}

bool LineSplitter::next(std::string_view& line, std::size_t& number) {
  if (position_ >= text_.size()) return false;
  const char* begin = text_.data() + position_;
  const std::size_t remaining = text_.size() - position_;
  const char* newline = static_cast<const char*>(std::memchr(begin, '\n', remaining));
  std::size_t length = newline != nullptr ? static_cast<std::size_t>(newline - begin) : remaining;
  position_ += length + (newline != nullptr ? 1 : 0);
  if (length > 0 && begin[length - 1] == '\r') --length;
  line = std::string_view(begin, length);
  number = ++number_;
  return true;
}

LineReader::LineReader(std::istream& input, std::size_t buffer_bytes)
    : input_(input), buffer_(std::max<std::size_t>(buffer_bytes, 256)) {}

bool LineReader::refill() {
  if (eof_) return false;
  if (begin_ > 0) {
    std::memmove(buffer_.data(), buffer_.data() + begin_, end_ - begin_);
    end_ -= begin_;
    begin_ = 0;
  }
  input_.read(buffer_.data() + end_, static_cast<std::streamsize>(buffer_.size() - end_));
  const std::size_t got = static_cast<std::size_t>(input_.gcount());
  end_ += got;
  if (got == 0) eof_ = true;
  return got > 0;
}

bool LineReader::next(std::string_view& line, std::size_t& number, bool& truncated) {
  truncated = false;
  while (skip_rest_) {  // the tail of an over-long line handed out truncated
    const void* newline = std::memchr(buffer_.data() + begin_, '\n', end_ - begin_);
    if (newline != nullptr) {
      begin_ = static_cast<std::size_t>(static_cast<const char*>(newline) - buffer_.data()) + 1;
      skip_rest_ = false;
    } else {
      begin_ = end_ = 0;
      if (!refill()) skip_rest_ = false;
    }
  }
  std::size_t searched = 0;  // bytes after begin_ known to hold no newline
  while (true) {
    const char* start = buffer_.data() + begin_;
    const char* newline = static_cast<const char*>(std::memchr(start + searched, '\n', end_ - begin_ - searched));
    if (newline != nullptr) {
      std::size_t length = static_cast<std::size_t>(newline - start);
      begin_ += length + 1;
      if (length > 0 && start[length - 1] == '\r') --length;
      line = std::string_view(start, length);
      number = ++number_;
      return true;
    }
    searched = end_ - begin_;
    if (begin_ == 0 && end_ == buffer_.size()) {
      line = std::string_view(start, end_);
      truncated = true;
      skip_rest_ = true;
      begin_ = end_;
      number = ++number_;
      return true;
    }
    if (!refill()) {
      if (begin_ == end_) return false;
      start = buffer_.data() + begin_;
      std::size_t length = end_ - begin_;
      begin_ = end_;
      if (length > 0 && start[length - 1] == '\r') --length;
      line = std::string_view(start, length);
      number = ++number_;
      return true;
    }
  }
}

std::string format_exact(double value) {
  if (value == 0.0) return "0";
  char buffer[64];
  const auto result = std::to_chars(buffer, buffer + sizeof buffer, value);
  std::string text(buffer, result.ptr);
  // to_chars may choose scientific notation for very small/large values; G-code has no exponents.
  if (text.find('e') != std::string::npos) {
    const auto fixed = std::to_chars(buffer, buffer + sizeof buffer, value, std::chars_format::fixed);
    text.assign(buffer, fixed.ptr);
  }
  return text;
}

std::string format_fixed(double value, int decimals) {
  if (!std::isfinite(value)) return "0";
  return format_trimmed(value, decimals);
}

}  // namespace layerscan::gcode
