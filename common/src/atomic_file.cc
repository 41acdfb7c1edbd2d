#include "layerscan/common/atomic_file.h"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <fstream>
#include <random>
#include <sstream>

#include "layerscan/common/error.h"

namespace layerscan {
namespace {

std::filesystem::path temp_sibling(const std::filesystem::path& path) {
  static thread_local std::mt19937_64 random_engine{std::random_device{}()};
  std::ostringstream name;
  name << "." << path.stem().string() << ".tmp" << std::hex << random_engine() << path.extension().string();
  return path.parent_path() / name.str();
}

void fsync_path(const std::filesystem::path& path) {
  const int fd = ::open(path.c_str(), O_RDONLY);
  if (fd < 0) return;
  ::fsync(fd);
  ::close(fd);
}

void rename_into_place(const std::filesystem::path& temp, const std::filesystem::path& path) {
  std::error_code error;
  std::filesystem::rename(temp, path, error);
  if (error) {
    std::filesystem::remove(temp, error);
    throw FileError("cannot write " + path.string() + ": rename failed: " + error.message());
  }
  const auto directory = path.parent_path().empty() ? std::filesystem::path(".") : path.parent_path();
  fsync_path(directory);
}

}  // namespace

void write_file_atomically(const std::filesystem::path& path, std::string_view content) {
  const auto temp = temp_sibling(path);
  const int fd = ::open(temp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644);
  if (fd < 0) {
    throw FileError("cannot write " + path.string() + ": " + std::strerror(errno));
  }
  const char* data = content.data();
  std::size_t left = content.size();
  while (left > 0) {
    const ssize_t written = ::write(fd, data, left);
    if (written < 0) {
      if (errno == EINTR) continue;
      const std::string reason = std::strerror(errno);
      ::close(fd);
      ::unlink(temp.c_str());
      throw FileError("cannot write " + path.string() + ": " + reason);
    }
    data += written;
    left -= static_cast<std::size_t>(written);
  }
  if (::fsync(fd) != 0 || ::close(fd) != 0) {
    const std::string reason = std::strerror(errno);
    ::unlink(temp.c_str());
    throw FileError("cannot write " + path.string() + ": " + reason);
  }
  rename_into_place(temp, path);
}

void write_file_atomically_via(const std::filesystem::path& path,
                               const std::function<bool(const std::filesystem::path& temp_path)>& write_to) {
  const auto temp = temp_sibling(path);
  bool ok = false;
  try {
    ok = write_to(temp);
  } catch (...) {
    std::error_code ignored;
    std::filesystem::remove(temp, ignored);
    throw;
  }
  std::error_code ignored;
  if (!ok || !std::filesystem::exists(temp)) {
    std::filesystem::remove(temp, ignored);
    throw FileError("cannot write " + path.string());
  }
  fsync_path(temp);
  rename_into_place(temp, path);
}

std::string read_file(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw FileError("cannot read " + path.string() + ": " + std::strerror(errno));
  std::ostringstream content;
  content << in.rdbuf();
  if (in.bad()) throw FileError("cannot read " + path.string());
  return content.str();
}

}  // namespace layerscan
