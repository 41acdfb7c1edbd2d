// A client of Moonraker's JSON-RPC 2.0 API on its Unix socket, for an agent that follows a Klipper printer.
//
// Moonraker's docs/external_api/introduction.md ("Unix Socket Connection"): each message is a JSON object ended
// by one 0x03 (ETX) byte; the socket needs no authentication. Requests carry an id and get one response with the
// same id ("result" or "error" {code, message}); Moonraker's notifications ("notify_status_update",
// "notify_gcode_response", "notify_klippy_ready", an agent's registered remote methods) carry a "method" and no id.
//
// One reader thread per client: call() is thread-safe and waits for its response; notifications go to the
// handler on the reader thread, which must not block (hand them to a queue) and must not call call().
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <functional>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>

#include "layerscan/common/error.h"

namespace layerscan::printer {

// Moonraker cannot be reached, closed the connection, answered an error or did not answer in time. what() names
// the socket and the method.
class MoonrakerError : public Error {
 public:
  explicit MoonrakerError(const std::string& message, int code = 0) : Error(message), code_(code) {}
  int code() const { return code_; }  // JSON-RPC error code, or 0 for transport errors and time-outs

 private:
  int code_;
};

class MoonrakerClient {
 public:
  using NotificationHandler = std::function<void(const std::string& method, const nlohmann::json& params)>;
  using ClosedHandler = std::function<void(const std::string& why)>;

  // "unix:PATH" (or a plain path to the socket). Throws MoonrakerError naming the address when it cannot
  // connect or the address has another form.
  MoonrakerClient(const std::string& address, NotificationHandler on_notification, ClosedHandler on_closed = {});
  ~MoonrakerClient();
  MoonrakerClient(const MoonrakerClient&) = delete;
  MoonrakerClient& operator=(const MoonrakerClient&) = delete;

  // Sends {"jsonrpc":"2.0","method":M,"params":P,"id":N} and returns the response's "result". Throws
  // MoonrakerError on an "error" response (with its code and message), a closed link, or no answer in `timeout`.
  nlohmann::json call(const std::string& method, const nlohmann::json& params = nlohmann::json::object(),
                      std::chrono::milliseconds timeout = std::chrono::seconds(30));
  bool connected() const { return connected_; }
  const std::string& address() const { return address_; }
  // Closes the link (pending calls fail); the destructor does it too.
  void close();

 private:
  struct Pending {
    std::optional<nlohmann::json> response;
  };
  void read_loop();
  void dispatch(const std::string& message);
  void fail_all(const std::string& why);

  std::string address_;
  int socket_ = -1;
  NotificationHandler on_notification_;
  ClosedHandler on_closed_;
  std::atomic<bool> connected_{false};
  std::mutex write_mutex_;
  std::mutex mutex_;  // pending_, next_id_, closed_reason_
  std::condition_variable answered_;
  std::map<long long, Pending> pending_;
  long long next_id_ = 1;
  std::string closed_reason_;
  std::thread reader_;
};

// One ETX-framed message stream: feed bytes, take whole messages (without the 0x03). Public for its tests.
class EtxFramer {
 public:
  void feed(const char* data, std::size_t size);
  std::optional<std::string> next();
  std::size_t buffered() const { return buffer_.size(); }

 private:
  std::string buffer_;
};

}  // namespace layerscan::printer
