// The HTTP server's connection model. httplib serves each connection on one thread of its task queue, for as
// long as the connection lasts; its stock ThreadPool is a fixed set, so a few hundred slow or idle clients (or
// open event streams) leave none for `/api/version`, pause and cancel. Here each connection has a thread of its
// own, up to a cap far above any honest load; at the cap the accept loop waits (the kernel's backlog queues).
#pragma once

#include <condition_variable>
#include <cstddef>
#include <functional>
#include <mutex>

#include <httplib.h>

namespace layerscan::daemon {

class ConnectionThreads : public httplib::TaskQueue {
 public:
  explicit ConnectionThreads(std::size_t max_connections);
  ~ConnectionThreads() override;

  void enqueue(std::function<void()> serve_connection) override;
  void shutdown() override;  // waits until every connection's thread has ended

  std::size_t active() const;

 private:
  const std::size_t max_connections_;
  mutable std::mutex mutex_;
  std::condition_variable changed_;
  std::size_t active_ = 0;
};

}  // namespace layerscan::daemon
