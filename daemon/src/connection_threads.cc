#include "connection_threads.h"

#include <spdlog/spdlog.h>

#include <system_error>
#include <thread>

namespace layerscan::daemon {

ConnectionThreads::ConnectionThreads(std::size_t max_connections) : max_connections_(max_connections) {}

ConnectionThreads::~ConnectionThreads() { shutdown(); }

void ConnectionThreads::enqueue(std::function<void()> serve_connection) {
  {
    std::unique_lock lock(mutex_);
    if (active_ >= max_connections_) {
      spdlog::warn("http: {} connections open, the limit; new ones wait", active_);
      changed_.wait(lock, [this] { return active_ < max_connections_; });
    }
    ++active_;
  }
  auto run = [this, serve_connection = std::move(serve_connection)] {
    serve_connection();
    std::lock_guard lock(mutex_);
    --active_;
    changed_.notify_all();  // under the lock: shutdown() cannot return (and destroy us) before this is done
  };
  try {
    std::thread(run).detach();
  } catch (const std::system_error& error) {  // no thread to be had: serve it on the accept loop's
    spdlog::warn("http: cannot start a connection thread ({}); serving it in line", error.what());
    run();
  }
}

void ConnectionThreads::shutdown() {
  std::unique_lock lock(mutex_);
  changed_.wait(lock, [this] { return active_ == 0; });
}

std::size_t ConnectionThreads::active() const {
  std::lock_guard lock(mutex_);
  return active_;
}

}  // namespace layerscan::daemon
