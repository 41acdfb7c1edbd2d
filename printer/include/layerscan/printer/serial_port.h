// Byte links to a printer: a real serial port through libserialport, or a pseudo-terminal (pty) for the
// virtual printer and tests. Everything above this layer (protocol client, virtual firmware) sees only
// SerialPort, so the same code runs against a USB printer and against a pty.
#pragma once

#include <chrono>
#include <cstddef>
#include <filesystem>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <vector>

namespace layerscan::printer {

// A bidirectional byte stream. read() and write() may be called from different threads (one reader, one or
// more writers: writes are serialised so an emergency M112 never interleaves with a protocol line).
class SerialPort {
 public:
  virtual ~SerialPort() = default;
  // Reads what is available (up to `max_bytes`), waiting at most `timeout` for the first byte.
  // Returns the bytes read; empty on timeout. Throws SerialError when the link is gone.
  virtual std::string read(std::size_t max_bytes, std::chrono::milliseconds timeout) = 0;
  // Writes all of `bytes` (blocking until the OS took them). Throws SerialError on failure.
  virtual void write(std::string_view bytes) = 0;
  virtual void close() = 0;
  // The device name, for messages.
  virtual const std::string& name() const = 0;
};

struct SerialPortInfo {
  std::string device;       // "/dev/ttyUSB0"
  std::string description;  // "USB-Serial Controller" or the transport
  std::string usb_ids;      // "1a86:7523" when known, else empty
};

// Ports libserialport can see on this machine (ptys are not listed: they are not hardware).
std::vector<SerialPortInfo> list_serial_ports();

// Opens `device` at `baud_rate` (8N1, no flow control). A pty (e.g. /dev/pts/3 or a symlink to one, as made
// by `layerscan virtual-printer --pty`) is opened as a raw POSIX terminal, since libserialport refuses ptys;
// anything else goes through libserialport. Throws SerialError naming the device.
std::unique_ptr<SerialPort> open_serial_port(const std::string& device, int baud_rate);

// A SerialPort over an already open file descriptor (a pty master or slave); takes ownership of `fd`.
std::unique_ptr<SerialPort> make_fd_serial_port(int fd, std::string name);

// A pseudo-terminal pair in raw mode (no echo, no line editing, no CR/LF translation). The firmware side
// talks through the master; hosts open slave_path() like a serial device. The slave stays open here as well
// so the master never reads EIO while no host is connected.
class Pty {
 public:
  Pty();  // openpty + raw mode; throws SerialError
  ~Pty();
  Pty(const Pty&) = delete;
  Pty& operator=(const Pty&) = delete;

  const std::string& slave_path() const { return slave_path_; }
  // The firmware end's descriptor (owned by the Pty), for a transport that polls it directly.
  int master_fd() const { return master_fd_; }
  // The firmware end as a SerialPort (a dup of the master descriptor; callable once or more).
  std::unique_ptr<SerialPort> master_port() const;
  // A new host-side connection to the slave (opens slave_path() again, raw).
  std::unique_ptr<SerialPort> open_slave_port() const;
  // Makes `link` a symlink to slave_path() (replacing an old symlink, never a regular file). Removed in the
  // destructor.
  void create_symlink(const std::filesystem::path& link);

 private:
  int master_fd_ = -1;
  int slave_fd_ = -1;
  std::string slave_path_;
  std::filesystem::path symlink_;
};

}  // namespace layerscan::printer
