// The service's pieces that need no printer: the event bus's bounded fan-out and the file-name rules.
// The HTTP API end to end is tests/daemon/serve_api_test.sh (curl), the page tests/web/browser_test.py.
#include <catch2/catch.hpp>
#include <thread>

#include "layerscan/daemon/service.h"

using namespace layerscan::daemon;
using Status = EventBus::Subscription::Status;

TEST_CASE("serve: file names that could leave the upload folder or hide in it are refused", "[serve]") {
  for (const char* bad :
       {"", ".", "..", "../evil.gcode", "a/../b.gcode", "sub/part.gcode", "sub\\part.gcode", "/etc/passwd",
        ".hidden.gcode", ".upload-123", "-rf.gcode", "part.gcode ", "tab\tname.gcode"}) {
    INFO(bad);
    CHECK_FALSE(file_name_problem(bad).empty());
  }
  CHECK_FALSE(file_name_problem(std::string("nul\0byte.gcode", 14)).empty());
  CHECK_FALSE(file_name_problem(std::string(201, 'a')).empty());
  for (const char* good : {"demo_step.gcode", "Benchy 0.2mm PLA_MK3S.gcode", "part-v2.stl", "a.b.c.gco", "x"}) {
    INFO(good);
    CHECK(file_name_problem(good).empty());
  }
}

TEST_CASE("serve: event subscribers get every event in order, as SSE text", "[serve]") {
  EventBus bus;
  auto first = bus.subscribe();
  auto second = bus.subscribe();
  REQUIRE(first);
  REQUIRE(second);
  bus.publish("layer", {{"index", 3}});
  bus.publish("defect", {{"type", "missing_material"}});
  for (auto* subscription : {&first, &second}) {
    std::shared_ptr<const std::string> event;
    REQUIRE((*subscription)->next(std::chrono::milliseconds(100), event) == Status::kEvent);
    CHECK(*event == "id: 1\nevent: layer\ndata: {\"index\":3}\n\n");
    REQUIRE((*subscription)->next(std::chrono::milliseconds(100), event) == Status::kEvent);
    CHECK(*event == "id: 2\nevent: defect\ndata: {\"type\":\"missing_material\"}\n\n");
    CHECK((*subscription)->next(std::chrono::milliseconds(10), event) == Status::kTimeout);
  }
}

TEST_CASE("serve: a subscriber that stops reading is closed, never holding up the publisher", "[serve]") {
  EventBus::Options options;
  options.queue_events = 16;
  EventBus bus(options);
  auto stalled = bus.subscribe();
  auto reader = bus.subscribe();
  std::atomic<int> received{0};
  std::thread reading([&] {
    std::shared_ptr<const std::string> event;
    for (;;) {
      const Status status = reader->next(std::chrono::milliseconds(2000), event);
      if (status != Status::kEvent) break;
      ++received;
    }
  });
  constexpr int kEvents = 2000;
  for (int i = 0; i < kEvents; ++i) {
    bus.publish("progress", {{"layer", i}});
    // Rounds of 8 (half a queue): the reader catches up after each, the stalled one never does.
    if (i % 8 == 7) {
      for (int wait = 0; received < i + 1 && wait < 20000; ++wait)
        std::this_thread::sleep_for(std::chrono::microseconds(100));
    }
  }
  // The stalled subscriber was dropped once its queue was full; the reader is still subscribed.
  CHECK(stalled->overflowed());
  CHECK(bus.subscribers() == 1);
  CHECK(bus.counters().closed_when_full == 1);
  std::shared_ptr<const std::string> event;
  CHECK(stalled->next(std::chrono::milliseconds(10), event) == Status::kClosed);
  bus.close();
  reading.join();
  CHECK(received == kEvents);  // (publish() never waits on a reader: with the stalled one it would hang here)
}

TEST_CASE("serve: the subscriber limit is enforced and closing the bus ends every stream", "[serve]") {
  EventBus::Options options;
  options.max_subscribers = 3;
  EventBus bus(options);
  std::vector<std::shared_ptr<EventBus::Subscription>> subscriptions;
  for (int i = 0; i < 3; ++i) subscriptions.push_back(bus.subscribe());
  CHECK(bus.subscribe() == nullptr);
  bus.unsubscribe(subscriptions.back());
  subscriptions.back() = bus.subscribe();
  REQUIRE(subscriptions.back());
  bus.publish("state", {{"printer", "Operational"}});
  bus.close();
  for (const auto& subscription : subscriptions) {
    std::shared_ptr<const std::string> event;
    CHECK(subscription->next(std::chrono::milliseconds(100), event) == Status::kEvent);  // published before close
    CHECK(subscription->next(std::chrono::milliseconds(100), event) == Status::kClosed);
  }
  CHECK(bus.subscribe() == nullptr);
}
