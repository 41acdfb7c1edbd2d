#include "layerscan/daemon/job_setup.h"

#include <cstdlib>
#include <ctime>
#include <sstream>
#include <stdexcept>

#include "layerscan/common/error.h"

namespace layerscan::daemon {

std::string local_time(const char* strftime_format) {
  const std::time_t now = std::time(nullptr);
  std::tm local{};
  localtime_r(&now, &local);
  char text[64];
  std::strftime(text, sizeof text, strftime_format, &local);
  return text;
}

std::filesystem::path data_dir() {
  if (const char* override_dir = std::getenv("LAYERSCAN_DATA_DIR")) return override_dir;
  return LAYERSCAN_DATA_DIR;
}

void apply_scan_schedule(const std::string& spec, gcode::ScanSchedule& schedule, const std::string& option) {
  if (spec == "profile") return;
  gcode::ScanSchedule chosen;
  chosen.every_n_layers = 0;
  chosen.include_last = true;
  try {
    if (spec == "every") {
      chosen.every_n_layers = 1;
    } else if (spec.size() > 2 && spec.compare(spec.size() - 2, 2, "mm") == 0) {
      chosen.every_mm = std::stod(spec.substr(0, spec.size() - 2));
      if (!(chosen.every_mm > 0)) throw std::invalid_argument("height");
    } else if (spec.find(',') != std::string::npos) {
      std::stringstream list(spec);
      for (std::string item; std::getline(list, item, ',');) chosen.layers.push_back(std::stoi(item));
    } else {
      std::size_t used = 0;
      chosen.every_n_layers = std::stoi(spec, &used);
      if (used != spec.size() || chosen.every_n_layers < 1) throw std::invalid_argument("count");
    }
  } catch (const std::logic_error&) {
    std::string message = option;
    message += " ";
    message += spec;
    message += ": expected every, N (every N layers), Hmm (every H mm) or a list 0,5,9";
    throw ConfigError(message);
  }
  schedule = chosen;
}

}  // namespace layerscan::daemon
