// The service's event bus: server-sent events fanned out to bounded per-subscriber queues.
#include <algorithm>

#include "layerscan/daemon/service.h"

namespace layerscan::daemon {

std::string EventBus::Options::check() const {
  if (max_subscribers < 1) return "events: max_subscribers must be at least 1";
  if (max_subscribers_per_client < 1) return "events: max_subscribers_per_client must be at least 1";
  if (queue_events < 2) return "events: queue_events must be at least 2";
  return {};
}

EventBus::EventBus() : EventBus(Options{}) {}

EventBus::EventBus(Options options) : options_(options) {
  if (const auto problem = options_.check(); !problem.empty()) throw ConfigError(problem);
}

std::shared_ptr<EventBus::Subscription> EventBus::subscribe(const std::string& client) {
  std::lock_guard lock(mutex_);
  if (closed_ || subscribers_.size() >= options_.max_subscribers) return nullptr;
  if (!client.empty()) {
    const auto from_client = std::count_if(subscribers_.begin(), subscribers_.end(),
                                           [&](const auto& subscriber) { return subscriber->client_ == client; });
    if (static_cast<std::size_t>(from_client) >= options_.max_subscribers_per_client) return nullptr;
  }
  auto subscription = std::make_shared<Subscription>();
  subscription->client_ = client;
  subscribers_.push_back(subscription);
  ++counters_.subscribed;
  return subscription;
}

void EventBus::unsubscribe(const std::shared_ptr<Subscription>& subscription) {
  {
    std::lock_guard lock(mutex_);
    subscribers_.erase(std::remove(subscribers_.begin(), subscribers_.end(), subscription), subscribers_.end());
  }
  std::lock_guard lock(subscription->mutex_);
  subscription->closed_ = true;
  subscription->queue_.clear();
  subscription->ready_.notify_all();
}

void EventBus::publish(const std::string& type, const nlohmann::json& data) {
  std::string text;
  std::lock_guard lock(mutex_);
  if (closed_) return;
  text += "id: ";
  text += std::to_string(next_id_++);
  text += "\nevent: ";
  text += type;
  text += "\ndata: ";
  text += data.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);  // one line: dump() has no newlines
  text += "\n\n";
  const auto event = std::make_shared<const std::string>(std::move(text));
  ++counters_.published;
  for (auto it = subscribers_.begin(); it != subscribers_.end();) {
    Subscription& subscriber = **it;
    bool full = false;
    {
      std::lock_guard subscriber_lock(subscriber.mutex_);
      if (subscriber.queue_.size() >= options_.queue_events) {
        // Too far behind: end its stream rather than hold events (or the job) for it.
        subscriber.overflowed_ = true;
        subscriber.closed_ = true;
        subscriber.queue_.clear();
        full = true;
      } else {
        subscriber.queue_.push_back(event);
      }
    }
    subscriber.ready_.notify_one();
    if (full) {
      ++counters_.closed_when_full;
      it = subscribers_.erase(it);
    } else {
      ++it;
    }
  }
}

void EventBus::close() {
  std::vector<std::shared_ptr<Subscription>> ending;
  {
    std::lock_guard lock(mutex_);
    closed_ = true;
    ending.swap(subscribers_);
  }
  for (const auto& subscription : ending) {
    std::lock_guard lock(subscription->mutex_);
    subscription->closed_ = true;
    subscription->ready_.notify_all();
  }
}

std::size_t EventBus::subscribers() const {
  std::lock_guard lock(mutex_);
  return subscribers_.size();
}

EventBus::Counters EventBus::counters() const {
  std::lock_guard lock(mutex_);
  return counters_;
}

EventBus::Subscription::Status EventBus::Subscription::next(std::chrono::milliseconds timeout,
                                                            std::shared_ptr<const std::string>& event) {
  std::unique_lock lock(mutex_);
  if (!ready_.wait_for(lock, timeout, [&] { return closed_ || !queue_.empty(); })) return Status::kTimeout;
  if (queue_.empty()) return Status::kClosed;  // events published before a shutdown are still delivered
  event = std::move(queue_.front());
  queue_.pop_front();
  return Status::kEvent;
}

bool EventBus::Subscription::overflowed() const {
  std::lock_guard lock(mutex_);
  return overflowed_;
}

}  // namespace layerscan::daemon
