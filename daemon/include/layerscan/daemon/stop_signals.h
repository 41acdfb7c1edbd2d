// Turns SIGINT/SIGTERM into a flag without a signal handler or a global: the signals are blocked in every
// thread started after construction, and one watcher thread takes them with sigwait(). Create it before any
// other thread so they inherit the mask.
#pragma once

#include <pthread.h>

#include <atomic>
#include <csignal>
#include <thread>

namespace layerscan::daemon {

class StopSignals {
 public:
  StopSignals();
  ~StopSignals();
  StopSignals(const StopSignals&) = delete;
  StopSignals& operator=(const StopSignals&) = delete;

  const std::atomic<bool>& requested() const { return requested_; }
  // Also raise the flag when a signal arrives (e.g. a job's own stop flag).
  void forward_to(std::atomic<bool>* flag) { forward_ = flag; }

 private:
  sigset_t signals_{};
  sigset_t previous_{};
  std::atomic<bool> requested_{false};
  std::atomic<bool> closing_{false};
  std::atomic<std::atomic<bool>*> forward_{nullptr};
  std::thread watcher_;
};

}  // namespace layerscan::daemon
