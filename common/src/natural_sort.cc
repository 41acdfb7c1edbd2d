#include "layerscan/common/natural_sort.h"

#include <algorithm>
#include <cctype>

#include "layerscan/common/error.h"

namespace layerscan {

bool natural_less(std::string_view a, std::string_view b) {
  std::size_t i = 0;
  std::size_t j = 0;
  while (i < a.size() && j < b.size()) {
    const bool a_digit = std::isdigit(static_cast<unsigned char>(a[i])) != 0;
    const bool b_digit = std::isdigit(static_cast<unsigned char>(b[j])) != 0;
    if (a_digit && b_digit) {
      std::size_t a_end = i;
      std::size_t b_end = j;
      while (a_end < a.size() && std::isdigit(static_cast<unsigned char>(a[a_end]))) ++a_end;
      while (b_end < b.size() && std::isdigit(static_cast<unsigned char>(b[b_end]))) ++b_end;
      std::size_t a_start = i;
      std::size_t b_start = j;
      while (a_start + 1 < a_end && a[a_start] == '0') ++a_start;
      while (b_start + 1 < b_end && b[b_start] == '0') ++b_start;
      const std::size_t a_length = a_end - a_start;
      const std::size_t b_length = b_end - b_start;
      if (a_length != b_length) return a_length < b_length;
      const int order = a.substr(a_start, a_length).compare(b.substr(b_start, b_length));
      if (order != 0) return order < 0;
      // Equal values: fewer leading zeros first, so the order is total.
      if ((a_end - i) != (b_end - j)) return (a_end - i) < (b_end - j);
      i = a_end;
      j = b_end;
    } else {
      if (a[i] != b[j]) return a[i] < b[j];
      ++i;
      ++j;
    }
  }
  return (a.size() - i) < (b.size() - j);
}

std::vector<std::filesystem::path> list_files_naturally(const std::filesystem::path& directory,
                                                        const std::vector<std::string>& extensions) {
  std::error_code error;
  if (!std::filesystem::is_directory(directory, error)) {
    throw FileError(directory.string() + ": not a directory (or it does not exist)");
  }
  std::vector<std::filesystem::path> files;
  std::filesystem::directory_iterator it(directory, error);
  if (error) throw FileError(directory.string() + ": cannot list: " + error.message());
  for (const auto& entry : it) {
    std::string extension = entry.path().extension().string();
    std::transform(extension.begin(), extension.end(), extension.begin(),
                   [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
    if (std::find(extensions.begin(), extensions.end(), extension) == extensions.end()) continue;
    // A link to nowhere would drop out silently and shift every later frame's pairing: name it instead.
    if (entry.is_symlink(error) && !entry.exists(error)) {
      std::error_code ignored;
      const auto target = std::filesystem::read_symlink(entry.path(), ignored);
      throw FileError(entry.path().string() + ": a symbolic link to " + target.string() +
                      ", which does not exist (remove the link or restore its file)");
    }
    if (entry.is_regular_file(error)) files.push_back(entry.path());
  }
  std::sort(files.begin(), files.end(),
            [](const auto& a, const auto& b) { return natural_less(a.filename().string(), b.filename().string()); });
  return files;
}

}  // namespace layerscan
