// Klipper's injected scan blocks (klipper_blocks.h).
#include "layerscan/gcode/klipper_blocks.h"

#include <regex>
#include <sstream>

#include "layerscan/common/error.h"

namespace layerscan::gcode {
namespace {

std::string bridge_layer(const std::string& name, std::size_t line) {
  if (name == "reference") return "-1";
  if (!name.empty() && name.find_first_not_of("0123456789") == std::string::npos) return name;
  throw GcodeError("line " + std::to_string(line) + ": layer \"" + name + "\" is neither an index nor reference");
}

}  // namespace

std::string klipper_injected(const std::string& injected, double dwell_s) {
  static const std::regex marker(R"(^@layerscan (begin|snapshot|end|sweep|sweep_end) layer=(\S+)(?: step=(\d+))?.*)");
  const std::string dwell = "G4 P" + std::to_string(static_cast<long long>(dwell_s * 1000.0 + 0.5));
  std::istringstream in(injected);
  std::ostringstream out;
  std::size_t number = 0;
  for (std::string line; std::getline(in, line);) {
    ++number;
    std::smatch match;
    if (line.rfind("@layerscan", 0) != 0) {
      out << line << '\n';
      continue;
    }
    if (!std::regex_match(line, match, marker)) {
      throw GcodeError("line " + std::to_string(number) + ": cannot read the marker \"" + line + "\"");
    }
    const std::string kind = match[1];
    const std::string layer = bridge_layer(match[2], number);
    if (kind == "begin") {
      out << "; " << line.substr(1) << '\n' << "LAYERSCAN_BLOCK LAYER=" << layer << '\n';
    } else if (kind == "snapshot") {
      out << "_LAYERSCAN_SNAP LAYER=" << layer << " STEP=" << match[3] << '\n' << dwell << '\n';
    } else if (kind == "end") {
      out << "LAYERSCAN_BLOCK_DONE LAYER=" << layer << '\n' << "; " << line.substr(1) << '\n';
    } else {
      throw GcodeError("line " + std::to_string(number) +
                       ": a sweep block; Klipper's injected mode runs stepped scans (inject --method stepped)");
    }
  }
  std::string text = out.str();
  if (!injected.empty() && injected.back() != '\n' && !text.empty()) text.pop_back();
  return text;
}

std::optional<std::string> strip_klipper_blocks(const std::string& text) {
  std::string out;
  out.reserve(text.size());
  bool found = false;
  std::size_t open_line = 0;
  std::size_t number = 0;
  std::size_t start = 0;
  while (start < text.size()) {
    std::size_t end = text.find('\n', start);
    end = end == std::string::npos ? text.size() : end + 1;
    const std::string_view line(text.data() + start, end - start);
    ++number;
    if (line.rfind("; layerscan begin ", 0) == 0) {
      if (open_line)
        throw GcodeError("line " + std::to_string(number) + ": a block begins inside the block of line " +
                         std::to_string(open_line));
      open_line = number;
      found = true;
    } else if (line.rfind("; layerscan end ", 0) == 0) {
      if (!open_line) throw GcodeError("line " + std::to_string(number) + ": a block ends that did not begin");
      open_line = 0;
    } else if (!open_line) {
      out.append(line);
    }
    start = end;
  }
  if (open_line) throw GcodeError("line " + std::to_string(open_line) + ": a scan block that does not end");
  if (!found) return std::nullopt;
  return out;
}

}  // namespace layerscan::gcode
