#include "layerscan/common/check.h"

#include <filesystem>

namespace layerscan {

void fail_check(const char* condition, const std::string& message, const char* file, int line) {
  throw InternalError("internal check failed at " + std::filesystem::path(file).filename().string() + ":" +
                      std::to_string(line) + ": " + message + " (" + condition + ")");
}

}  // namespace layerscan
