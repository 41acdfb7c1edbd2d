// `layerscan serve`: one printer, its monitored jobs, and the HTTP API and live web page around them.
//
//   HTTP threads        -> Service (one mutex-guarded job record) -> starts the job thread (PrintJob::run)
//   job/worker threads  -> hooks -> job record + EventBus::publish (never blocks: a full queue ends that stream)
//   event-stream client -> one Subscription, drained by that connection's HTTP thread
//
// The routes are listed in daemon/web/API.md: layerscan's own JSON API under /api/layerscan/ and the subset of
// OctoPrint's REST API that the slicers' "send to OctoPrint" uses (/api/version, /api/files/local, /api/job,
// /api/printer, /api/connection), with OctoPrint's field names and status codes.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <filesystem>
#include <functional>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <string>
#include <string_view>
#include <vector>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "layerscan/printer/camera.h"
#include "layerscan/printer/serial_port.h"

namespace layerscan::daemon {

// Bad input at the HTTP boundary, with the status code that says what was wrong.
class HttpError : public Error {
 public:
  HttpError(int status, const std::string& message) : Error(message), status_(status) {}
  int status() const { return status_; }

 private:
  int status_;
};

// Why `name` is not acceptable as the name of an uploaded file or a job (one path component: no "..", no
// slashes or backslashes, no NUL or control characters, not hidden, at most 200 bytes); empty when it is.
std::string file_name_problem(std::string_view name);

// Server-sent events to any number of subscribers. publish() formats an event once and hands every subscriber
// a shared pointer to it; a subscriber whose queue is full is closed (its client reconnects and re-reads the
// state) instead of slowing the publisher. Memory: at most queue_events events per subscriber, shared.
class EventBus {
 public:
  struct Options {
    std::size_t max_subscribers = 200;
    std::size_t max_subscribers_per_client = 50;  // per client address: one client cannot take every stream
    std::size_t queue_events = 128;

    std::string check() const;
  };

  class Subscription {
   public:
    enum class Status { kEvent, kTimeout, kClosed };
    // The next event ("id: N\nevent: TYPE\ndata: JSON\n\n"), or Timeout after `timeout`, or Closed (the bus
    // closed, or this subscriber fell behind by a whole queue).
    Status next(std::chrono::milliseconds timeout, std::shared_ptr<const std::string>& event);
    bool overflowed() const;

   private:
    friend class EventBus;
    mutable std::mutex mutex_;
    std::condition_variable ready_;
    std::deque<std::shared_ptr<const std::string>> queue_;
    std::string client_;  // the subscriber's address
    bool closed_ = false;
    bool overflowed_ = false;
  };

  struct Counters {
    std::uint64_t published = 0;
    std::uint64_t subscribed = 0;
    std::uint64_t closed_when_full = 0;
  };

  EventBus();
  explicit EventBus(Options options);
  // nullptr when max_subscribers are already subscribed, or max_subscribers_per_client from `client` (an
  // address; empty: not counted per client), or the bus is closed.
  std::shared_ptr<Subscription> subscribe(const std::string& client = {});
  void unsubscribe(const std::shared_ptr<Subscription>& subscription);
  void publish(const std::string& type, const nlohmann::json& data);
  // Ends every subscription and refuses new ones (shutdown).
  void close();
  std::size_t subscribers() const;
  Counters counters() const;

 private:
  Options options_;
  mutable std::mutex mutex_;
  std::vector<std::shared_ptr<Subscription>> subscribers_;
  bool closed_ = false;
  std::uint64_t next_id_ = 1;
  Counters counters_;
};

// One opened printer for the duration of one job: its serial link and its camera.
class PrinterSession {
 public:
  virtual ~PrinterSession() = default;
  virtual printer::SerialPort& port() = 0;
  virtual printer::Camera& camera() = 0;
  virtual std::string describe() const = 0;
};

// How the service reaches its printer. The link is opened for each job (a virtual printer gets a fresh bed).
struct PrinterAccess {
  std::function<std::unique_ptr<PrinterSession>()> open;  // empty: no printer (host mode: bridge jobs only)
  // The camera alone, for the jobs a host (OctoPrint with the bridge plugin) prints itself; empty: none.
  std::function<std::unique_ptr<printer::Camera>()> open_camera;
  std::string description;  // "virtual printer (speed-up 400x)", "/dev/ttyUSB0 at 115200 baud"
  std::string port_name;    // for /api/connection
  int baud = 115200;
  bool is_virtual = false;
  // At a speed-up the printer's seconds pass quickly: the link's timeouts must not be shorter than its work.
  bool long_link_timeouts = false;
  std::string time_scale_note;
  double time_scale = 1.0;  // printer seconds per host second (PrintJobSettings::printer_time_scale)
};

struct ServiceOptions {
  std::filesystem::path data_folder = "layerscan-data";  // uploads/, jobs/, api_key
  std::string bind_address = "127.0.0.1";
  int http_port = 8080;  // 0: any free port (see Service::port())
  std::string api_key;   // empty: DATA/api_key, generated on first start
  std::size_t max_upload_bytes = std::size_t{256} << 20;
  std::string default_scan = "profile";        // scan schedule of jobs that name none (slicer uploads)
  std::string calibration_file;                // calibration file every job's triangulation comes from ("": profile)
  std::filesystem::path web_folder;            // index.html, app.js, style.css
  std::chrono::milliseconds heartbeat{15000};  // comment line on idle event streams
  // Open HTTP connections at once, each on its own thread (event streams included); more wait in the backlog.
  std::size_t max_connections = 1024;
  std::vector<std::string> allowed_hosts;  // Host header names besides IP literals and localhost
  EventBus::Options events;

  std::string check() const;
};

struct HttpRoute {
  std::string method;   // GET, POST, DELETE
  std::string pattern;  // as registered (a regular expression for paths with parameters)
};

class Service {
 public:
  // Creates DATA/uploads and DATA/jobs, reads or creates the API key, binds the port. Throws layerscan::Error.
  Service(ServiceOptions options, ConfigNode profile, PrinterAccess printer);
  ~Service();
  Service(const Service&) = delete;
  Service& operator=(const Service&) = delete;

  int port() const;
  const std::filesystem::path& api_key_file() const;  // empty when the key was given
  const std::string& api_key() const;                 // what clients of its API (the Moonraker agent) present
  const std::vector<HttpRoute>& routes() const;       // every HTTP route, for tests of the access rule
  // Serves until `stop` is raised; then stops a running job safely (keeping its results) and returns.
  void run(const std::atomic<bool>& stop);

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace layerscan::daemon
