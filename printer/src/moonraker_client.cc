// MoonrakerClient (moonraker_client.h): JSON-RPC over Moonraker's Unix socket, one reader thread.
#include "layerscan/printer/moonraker_client.h"

#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <cerrno>
#include <cstdlib>
#include <cstring>

namespace layerscan::printer {
namespace {

constexpr char kEtx = '\x03';
// Moonraker's own limit for a Unix-socket message (components/extensions.py UNIX_BUFFER_LIMIT, 20 MiB).
constexpr std::size_t kMaxMessageBytes = std::size_t{20} << 20;

// "unix:~/printer_data/comms/moonraker.sock" as Moonraker's docs write it: the shell leaves a "~" after "unix:"
// alone, so it is expanded here.
std::string expand_home(std::string path) {
  const char* home = std::getenv("HOME");
  if (path.rfind("~/", 0) == 0 && home && *home) path = std::string(home) + path.substr(1);
  return path;
}

std::string socket_path(const std::string& address) {
  if (address.rfind("unix:", 0) == 0) return expand_home(address.substr(5));
  if (address.rfind("ws://", 0) == 0 || address.rfind("wss://", 0) == 0 || address.rfind("http", 0) == 0) {
    throw MoonrakerError("moonraker " + address +
                         ": only Moonraker's Unix socket is supported (unix:PATH, e.g. "
                         "unix:~/printer_data/comms/moonraker.sock); it needs no API key");
  }
  return expand_home(address);
}

}  // namespace

void EtxFramer::feed(const char* data, std::size_t size) { buffer_.append(data, size); }

std::optional<std::string> EtxFramer::next() {
  const std::size_t end = buffer_.find(kEtx);
  if (end == std::string::npos) return std::nullopt;
  std::string message = buffer_.substr(0, end);
  buffer_.erase(0, end + 1);
  return message;
}

MoonrakerClient::MoonrakerClient(const std::string& address, NotificationHandler on_notification,
                                 ClosedHandler on_closed)
    : address_(address), on_notification_(std::move(on_notification)), on_closed_(std::move(on_closed)) {
  const std::string path = socket_path(address);
  sockaddr_un socket_address{};
  if (path.empty() || path.size() >= sizeof socket_address.sun_path) {
    throw MoonrakerError("moonraker " + address + ": the socket path is empty or too long");
  }
  socket_ = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (socket_ < 0) throw MoonrakerError("moonraker " + address + ": socket: " + std::strerror(errno));
  socket_address.sun_family = AF_UNIX;
  std::memcpy(socket_address.sun_path, path.c_str(), path.size() + 1);
  if (::connect(socket_, reinterpret_cast<sockaddr*>(&socket_address), sizeof socket_address) != 0) {
    const std::string why = std::strerror(errno);
    ::close(socket_);
    socket_ = -1;
    throw MoonrakerError("moonraker " + address + ": cannot connect to " + path + ": " + why +
                         " (is Moonraker running, and is this its comms/moonraker.sock?)");
  }
  connected_ = true;
  reader_ = std::thread([this] { read_loop(); });
}

MoonrakerClient::~MoonrakerClient() {
  close();
  if (reader_.joinable()) reader_.join();
  if (socket_ >= 0) ::close(socket_);
}

void MoonrakerClient::close() {
  if (socket_ >= 0) ::shutdown(socket_, SHUT_RDWR);  // wakes the reader, which fails the pending calls
}

nlohmann::json MoonrakerClient::call(const std::string& method, const nlohmann::json& params,
                                     std::chrono::milliseconds timeout) {
  long long id = 0;
  {
    std::lock_guard lock(mutex_);
    if (!connected_) throw MoonrakerError("moonraker " + address_ + ": " + method + ": " + closed_reason_);
    id = next_id_++;
    pending_[id] = Pending{};
  }
  const nlohmann::json request = {{"jsonrpc", "2.0"}, {"method", method}, {"params", params}, {"id", id}};
  const std::string bytes = request.dump() + kEtx;
  {
    std::lock_guard lock(write_mutex_);
    std::size_t sent = 0;
    while (sent < bytes.size()) {
      const ssize_t n = ::send(socket_, bytes.data() + sent, bytes.size() - sent, MSG_NOSIGNAL);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) {
        std::lock_guard pending_lock(mutex_);
        pending_.erase(id);
        throw MoonrakerError("moonraker " + address_ + ": " + method + ": send: " + std::strerror(errno));
      }
      sent += static_cast<std::size_t>(n);
    }
  }
  std::unique_lock lock(mutex_);
  const bool answered = answered_.wait_for(lock, timeout, [&] { return pending_[id].response.has_value(); });
  nlohmann::json response = answered ? std::move(*pending_[id].response) : nlohmann::json();
  pending_.erase(id);
  if (!answered) {
    throw MoonrakerError("moonraker " + address_ + ": " + method + ": no answer within " +
                         std::to_string(timeout.count() / 1000.0).substr(0, 5) + " s");
  }
  if (response.contains("closed")) {
    throw MoonrakerError("moonraker " + address_ + ": " + method + ": " + response["closed"].get<std::string>());
  }
  if (response.contains("error")) {
    const nlohmann::json& error = response["error"];
    const std::string message = error.is_object() ? error.value("message", error.dump()) : error.dump();
    const int code = error.is_object() ? error.value("code", 0) : 0;
    throw MoonrakerError("moonraker " + address_ + ": " + method + ": " + message, code);
  }
  return response.value("result", nlohmann::json());
}

void MoonrakerClient::read_loop() {
  EtxFramer framer;
  char chunk[65536];
  std::string why = "Moonraker closed the connection";
  for (;;) {
    const ssize_t n = ::recv(socket_, chunk, sizeof chunk, 0);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) {
      if (n < 0) why = std::string("receive: ") + std::strerror(errno);
      break;
    }
    framer.feed(chunk, static_cast<std::size_t>(n));
    while (std::optional<std::string> message = framer.next()) dispatch(*message);
    if (framer.buffered() > kMaxMessageBytes) {
      why = "a message longer than 20 MiB without its 0x03 end";
      break;
    }
  }
  fail_all(why);
  if (on_closed_) on_closed_(why);
}

void MoonrakerClient::dispatch(const std::string& message) {
  nlohmann::json parsed = nlohmann::json::parse(message, nullptr, false);
  if (parsed.is_discarded() || !parsed.is_object()) {
    spdlog::warn("moonraker {}: ignored a message that is not a JSON object: {}", address_, message.substr(0, 200));
    return;
  }
  if (parsed.contains("id") && parsed["id"].is_number_integer() && !parsed.contains("method")) {
    std::lock_guard lock(mutex_);
    const auto it = pending_.find(parsed["id"].get<long long>());
    if (it != pending_.end()) it->second.response = std::move(parsed);
    answered_.notify_all();
    return;
  }
  if (parsed.contains("method") && parsed["method"].is_string() && on_notification_) {
    const nlohmann::json params = parsed.value("params", nlohmann::json());
    try {
      on_notification_(parsed["method"].get<std::string>(), params);
    } catch (const std::exception& error) {
      spdlog::warn("moonraker {}: notification {}: {}", address_, parsed["method"].get<std::string>(), error.what());
    }
  }
}

void MoonrakerClient::fail_all(const std::string& why) {
  std::lock_guard lock(mutex_);
  connected_ = false;
  closed_reason_ = why;
  for (auto& [id, pending] : pending_) {
    if (!pending.response) pending.response = nlohmann::json{{"closed", why}};
  }
  answered_.notify_all();
}

}  // namespace layerscan::printer
