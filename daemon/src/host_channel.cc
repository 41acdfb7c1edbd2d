// HostChannel (print_job.h): the rendezvous between the HTTP threads that serve a host's bridge calls and the
// job thread that answers them.
#include <future>
#include <memory>

#include "layerscan/daemon/print_job.h"

namespace layerscan::daemon {

HostReply HostChannel::call(HostEvent event, std::chrono::milliseconds timeout) {
  auto reply = std::make_shared<std::promise<HostReply>>();
  std::future<HostReply> answer = reply->get_future();
  {
    std::lock_guard lock(mutex_);
    if (closed_) return HostReply{409, "the job has ended", HostAction::kStop, ""};
    queue_.push_back({std::move(event), reply});
  }
  ready_.notify_one();
  if (answer.wait_for(timeout) != std::future_status::ready) {
    return HostReply{409, "the job did not answer within " + std::to_string(timeout.count() / 1000) + " s",
                     HostAction::kContinue, ""};
  }
  return answer.get();
}

std::optional<HostChannel::Pending> HostChannel::next(std::chrono::milliseconds timeout) {
  std::unique_lock lock(mutex_);
  ready_.wait_for(lock, timeout, [&] { return !queue_.empty() || closed_; });
  if (queue_.empty()) return std::nullopt;
  Pending pending = std::move(queue_.front());
  queue_.pop_front();
  return pending;
}

void HostChannel::close() {
  std::deque<Pending> refused;
  {
    std::lock_guard lock(mutex_);
    closed_ = true;
    refused.swap(queue_);
  }
  ready_.notify_all();
  for (Pending& pending : refused) pending.reply->set_value(HostReply{409, "the job has ended", HostAction::kStop, ""});
}

bool HostChannel::closed() const {
  std::lock_guard lock(mutex_);
  return closed_;
}

}  // namespace layerscan::daemon
