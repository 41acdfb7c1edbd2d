#include "expected_position.h"

#include <optional>

#include "layerscan/gcode/parser.h"

namespace layerscan::testing {

void ExpectedPosition::apply(std::string_view command) {
  gcode::Line line;
  gcode::ParseOptions options;
  options.verify_checksums = false;
  gcode::parse_line(command, line, options);
  if (line.kind != gcode::LineKind::kCommand) return;
  double* const axes[4] = {&x_mm, &y_mm, &z_mm, &e_mm};
  const char letters[4] = {'X', 'Y', 'Z', 'E'};
  if (line.letter == 'M') {
    if (line.number == 82 || line.number == 83) relative_e_ = line.number == 83;
    return;
  }
  if (line.letter != 'G') return;
  switch (line.number) {
    case 0:
    case 1:
    case 2:
    case 3:
      for (int axis = 0; axis < 4; ++axis) {
        const std::optional<double> value = line.number_of(letters[axis]);
        if (!value) continue;
        const bool relative = axis == 3 ? relative_e_ : relative_xyz_;
        *axes[axis] = (relative ? *axes[axis] : 0.0) + *value * units_mm_;
      }
      break;
    case 20:
    case 21:
      units_mm_ = line.number == 20 ? 25.4 : 1.0;
      break;
    case 28: {  // the homed axes (all when none is named) are at 0
      const bool all = !line.has('X') && !line.has('Y') && !line.has('Z');
      for (int axis = 0; axis < 3; ++axis) {
        if (all || line.has(letters[axis])) *axes[axis] = 0.0;
      }
      break;
    }
    case 90:
    case 91:  // Marlin: E follows G90/G91 (a later M82/M83 overrides)
      relative_xyz_ = relative_e_ = line.number == 91;
      break;
    case 92:  // the axes named take the values given; a bare G92 does nothing
      for (int axis = 0; axis < 4; ++axis) {
        if (const std::optional<double> value = line.number_of(letters[axis])) *axes[axis] = *value * units_mm_;
      }
      break;
    default:
      break;
  }
}

}  // namespace layerscan::testing
