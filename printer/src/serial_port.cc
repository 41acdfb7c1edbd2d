#include "layerscan/printer/serial_port.h"

#include <fcntl.h>
#include <libserialport.h>
#include <poll.h>
#include <pty.h>
#include <sys/stat.h>
#include <sys/sysmacros.h>
#include <termios.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>

#include "layerscan/common/error.h"

namespace layerscan::printer {
namespace {

std::string errno_text() { return std::strerror(errno); }

void make_raw(int fd, const std::string& name) {
  termios settings{};
  if (tcgetattr(fd, &settings) != 0) throw SerialError(name + ": tcgetattr failed: " + errno_text());
  cfmakeraw(&settings);
  settings.c_cflag |= CLOCAL | CREAD;
  settings.c_cc[VMIN] = 1;
  settings.c_cc[VTIME] = 0;
  if (tcsetattr(fd, TCSANOW, &settings) != 0) throw SerialError(name + ": tcsetattr failed: " + errno_text());
}

class FdSerialPort final : public SerialPort {
 public:
  FdSerialPort(int fd, std::string name) : fd_(fd), name_(std::move(name)) {}
  ~FdSerialPort() override { close(); }

  std::string read(std::size_t max_bytes, std::chrono::milliseconds timeout) override {
    if (fd_ < 0) throw SerialError(name_ + ": read on a closed port");
    pollfd descriptor{fd_, POLLIN, 0};
    const int ready = ::poll(&descriptor, 1, static_cast<int>(timeout.count()));
    if (ready < 0) {
      if (errno == EINTR) return {};
      throw SerialError(name_ + ": poll failed: " + errno_text());
    }
    if (ready == 0) return {};
    std::string bytes(max_bytes, '\0');
    const ssize_t count = ::read(fd_, bytes.data(), bytes.size());
    if (count < 0) {
      if (errno == EAGAIN || errno == EINTR) return {};
      throw SerialError(name_ + ": read failed: " + errno_text());
    }
    if (count == 0) throw SerialError(name_ + ": the other end closed the link");
    bytes.resize(static_cast<std::size_t>(count));
    return bytes;
  }

  void write(std::string_view bytes) override {
    std::lock_guard lock(write_mutex_);
    if (fd_ < 0) throw SerialError(name_ + ": write on a closed port");
    while (!bytes.empty()) {
      const ssize_t count = ::write(fd_, bytes.data(), bytes.size());
      if (count < 0) {
        if (errno == EINTR) continue;
        if (errno == EAGAIN) {
          pollfd descriptor{fd_, POLLOUT, 0};
          ::poll(&descriptor, 1, 100);
          continue;
        }
        throw SerialError(name_ + ": write failed: " + errno_text());
      }
      bytes.remove_prefix(static_cast<std::size_t>(count));
    }
  }

  void close() override {
    std::lock_guard lock(write_mutex_);
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
  }

  const std::string& name() const override { return name_; }

 private:
  int fd_;
  std::string name_;
  std::mutex write_mutex_;
};

class LibSerialPort final : public SerialPort {
 public:
  LibSerialPort(const std::string& device, int baud_rate) : name_(device) {
    if (sp_get_port_by_name(device.c_str(), &port_) != SP_OK) throw SerialError(device + ": no such serial port");
    if (sp_open(port_, SP_MODE_READ_WRITE) != SP_OK) {
      const std::string message = last_error();
      sp_free_port(port_);
      port_ = nullptr;
      throw SerialError(device + ": cannot open: " + message);
    }
    const bool configured = sp_set_baudrate(port_, baud_rate) == SP_OK && sp_set_bits(port_, 8) == SP_OK &&
                            sp_set_parity(port_, SP_PARITY_NONE) == SP_OK && sp_set_stopbits(port_, 1) == SP_OK &&
                            sp_set_flowcontrol(port_, SP_FLOWCONTROL_NONE) == SP_OK;
    if (!configured) {
      const std::string message = last_error();
      close();
      throw SerialError(device + ": cannot configure " + std::to_string(baud_rate) + " baud 8N1: " + message);
    }
  }
  ~LibSerialPort() override { close(); }

  std::string read(std::size_t max_bytes, std::chrono::milliseconds timeout) override {
    if (port_ == nullptr) throw SerialError(name_ + ": read on a closed port");
    std::string bytes(max_bytes, '\0');
    const sp_return count =
        sp_blocking_read_next(port_, bytes.data(), bytes.size(), static_cast<unsigned>(timeout.count()));
    if (count < 0) throw SerialError(name_ + ": read failed: " + last_error());
    bytes.resize(static_cast<std::size_t>(count));
    return bytes;
  }

  void write(std::string_view bytes) override {
    std::lock_guard lock(write_mutex_);
    if (port_ == nullptr) throw SerialError(name_ + ": write on a closed port");
    const sp_return count = sp_blocking_write(port_, bytes.data(), bytes.size(), 0);
    if (count < 0 || static_cast<std::size_t>(count) != bytes.size()) {
      throw SerialError(name_ + ": write failed: " + last_error());
    }
  }

  void close() override {
    std::lock_guard lock(write_mutex_);
    if (port_ != nullptr) {
      sp_close(port_);
      sp_free_port(port_);
    }
    port_ = nullptr;
  }

  const std::string& name() const override { return name_; }

 private:
  static std::string last_error() {
    char* message = sp_last_error_message();
    std::string text = message != nullptr ? message : "unknown error";
    sp_free_error_message(message);
    while (!text.empty() && (text.back() == '\n' || text.back() == '\r')) text.pop_back();
    return text;
  }

  sp_port* port_ = nullptr;
  std::string name_;
  std::mutex write_mutex_;
};

// Unix98 pty slaves have majors 136..143 on Linux.
bool is_pty(const std::string& device) {
  struct stat info {};
  if (::stat(device.c_str(), &info) != 0 || !S_ISCHR(info.st_mode)) return false;
  const unsigned device_major = major(info.st_rdev);
  return device_major >= 136 && device_major <= 143;
}

std::unique_ptr<SerialPort> open_tty_raw(const std::string& path, const std::string& name) {
  const int fd = ::open(path.c_str(), O_RDWR | O_NOCTTY | O_CLOEXEC);
  if (fd < 0) throw SerialError(name + ": cannot open: " + errno_text());
  try {
    make_raw(fd, name);
  } catch (...) {
    ::close(fd);
    throw;
  }
  return std::make_unique<FdSerialPort>(fd, name);
}

}  // namespace

std::vector<SerialPortInfo> list_serial_ports() {
  sp_port** ports = nullptr;
  if (sp_list_ports(&ports) != SP_OK) throw SerialError("cannot list serial ports (libserialport)");
  std::vector<SerialPortInfo> result;
  for (sp_port** port = ports; *port != nullptr; ++port) {
    SerialPortInfo info;
    info.device = sp_get_port_name(*port);
    const char* description = sp_get_port_description(*port);
    info.description = description != nullptr ? description : "";
    if (sp_get_port_transport(*port) == SP_TRANSPORT_USB) {
      int vendor = 0;
      int product = 0;
      if (sp_get_port_usb_vid_pid(*port, &vendor, &product) == SP_OK) {
        char ids[16];
        std::snprintf(ids, sizeof ids, "%04x:%04x", vendor & 0xffff, product & 0xffff);
        info.usb_ids = ids;
      }
    }
    result.push_back(std::move(info));
  }
  sp_free_port_list(ports);
  return result;
}

std::unique_ptr<SerialPort> open_serial_port(const std::string& device, int baud_rate) {
  if (baud_rate <= 0) throw SerialError(device + ": invalid baud rate " + std::to_string(baud_rate));
  if (is_pty(device)) return open_tty_raw(device, device);
  return std::make_unique<LibSerialPort>(device, baud_rate);
}

std::unique_ptr<SerialPort> make_fd_serial_port(int fd, std::string name) {
  return std::make_unique<FdSerialPort>(fd, std::move(name));
}

Pty::Pty() {
  char name[256] = {};
  if (::openpty(&master_fd_, &slave_fd_, name, nullptr, nullptr) != 0) {
    throw SerialError(std::string("openpty failed: ") + errno_text());
  }
  slave_path_ = name;
  ::fcntl(master_fd_, F_SETFD, FD_CLOEXEC);
  ::fcntl(slave_fd_, F_SETFD, FD_CLOEXEC);
  make_raw(slave_fd_, slave_path_);
}

Pty::~Pty() {
  if (!symlink_.empty()) {
    std::error_code ignored;
    if (std::filesystem::is_symlink(std::filesystem::symlink_status(symlink_, ignored))) {
      std::filesystem::remove(symlink_, ignored);
    }
  }
  if (slave_fd_ >= 0) ::close(slave_fd_);
  if (master_fd_ >= 0) ::close(master_fd_);
}

std::unique_ptr<SerialPort> Pty::master_port() const {
  const int fd = ::fcntl(master_fd_, F_DUPFD_CLOEXEC, 0);
  if (fd < 0) throw SerialError("pty master: dup failed: " + errno_text());
  return std::make_unique<FdSerialPort>(fd, "pty master of " + slave_path_);
}

std::unique_ptr<SerialPort> Pty::open_slave_port() const { return open_tty_raw(slave_path_, slave_path_); }

void Pty::create_symlink(const std::filesystem::path& link) {
  std::error_code error;
  const auto status = std::filesystem::symlink_status(link, error);
  if (std::filesystem::exists(status)) {
    if (!std::filesystem::is_symlink(status)) {
      throw SerialError(link.string() + ": exists and is not a symlink; refusing to replace it");
    }
    std::filesystem::remove(link, error);
  }
  std::filesystem::create_symlink(slave_path_, link, error);
  if (error) throw SerialError(link.string() + ": cannot create symlink to " + slave_path_ + ": " + error.message());
  symlink_ = link;
}

}  // namespace layerscan::printer
