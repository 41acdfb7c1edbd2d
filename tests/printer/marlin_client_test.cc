// The protocol client against a scripted printer: the test reads exactly what the client put on the wire and
// answers like (mis)behaving firmware would. Printer and client run in the test's thread on a manual clock, so
// every timeout the client decides on follows the script, whatever the machine's load.
#include "layerscan/printer/marlin_client.h"

#include <algorithm>
#include <atomic>
#include <catch2/catch.hpp>
#include <functional>
#include <random>
#include <utility>

#include "layerscan/common/error.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/printer/marlin_reply.h"

using namespace layerscan::printer;
using namespace std::chrono_literals;

namespace {

// Time that moves only when the test, or a simulated wait (below), says so.
class ManualClock : public SteadyClock {
 public:
  time_point now() const override { return now_; }
  void advance(std::chrono::milliseconds step) { now_ += step; }
  std::chrono::milliseconds elapsed() const {
    return std::chrono::duration_cast<std::chrono::milliseconds>(now_ - time_point{});
  }

 private:
  time_point now_{};
};

// The link with the printer's end in memory. What the client writes is collected line by line and shown to
// `firmware` (when set), which may answer at once; what the printer writes is readable at once.
struct Link : SerialPort {
  enum class Time {
    passes_while_waiting,  // a read that finds nothing waits its whole timeout, i.e. advances the clock by it
    moves_when_told,       // reads never move the clock; only the test does
  };
  explicit Link(Time time = Time::passes_while_waiting) : time(time) {}

  // Lines the client wrote since the last call.
  std::vector<std::string> sent() { return std::exchange(written, {}); }
  void reply(const std::string& text) { incoming += text; }

  std::string read(std::size_t max_bytes, std::chrono::milliseconds timeout) override {
    if (incoming.empty()) {
      if (time == Time::passes_while_waiting) clock.advance(std::max(timeout, 1ms));  // even a 0 ms read takes time
      return {};
    }
    std::string bytes = incoming.substr(0, max_bytes);
    incoming.erase(0, bytes.size());
    return bytes;
  }
  void write(std::string_view bytes) override {
    for (const std::string& line : splitter.feed(bytes)) {
      written.push_back(line);
      if (firmware) firmware(line);
    }
  }
  void close() override {}
  const std::string& name() const override { return port_name; }

  const Time time;
  ManualClock clock;
  std::function<void(const std::string& line)> firmware;

 private:
  std::string port_name = "scripted";
  LineSplitter splitter;
  std::vector<std::string> written;
  std::string incoming;
};

MarlinClient::Options fast_options() {
  MarlinClient::Options options;
  options.reply_timeout = 150ms;
  options.long_command_timeout = 2000ms;
  options.probe_timeout = 150ms;
  options.probe_attempts = 2;
  options.resend_ok_grace = 40ms;
  options.connect_timeout = 1000ms;
  return options;
}

// A client on the link's clock, past its M110 handshake.
std::unique_ptr<MarlinClient> connect(Link& link, MarlinClient::Options options = fast_options()) {
  options.clock = &link.clock;
  auto client = std::make_unique<MarlinClient>(link, options);
  link.firmware = [&link](const std::string& line) {
    if (line == frame_marlin_line(0, "M110 N0")) link.reply("ok\n");
  };
  client->connect();
  link.firmware = nullptr;
  link.sent();
  return client;
}

// Polls until `duration` has passed on the link's clock (which the client's waits advance).
void pump(Link& link, MarlinClient& client, std::chrono::milliseconds duration) {
  REQUIRE(link.time == Link::Time::passes_while_waiting);
  const auto end = link.clock.now() + duration;
  while (link.clock.now() < end) {
    client.poll(std::min(5ms, std::chrono::duration_cast<std::chrono::milliseconds>(end - link.clock.now())));
  }
}

std::string framed(long long number, const std::string& command) { return frame_marlin_line(number, command); }

// One poll; the link's error message if it stopped.
std::string poll_once(MarlinClient& client, std::chrono::milliseconds wait = 5ms) {
  try {
    client.poll(wait);
  } catch (const layerscan::SerialError& error) {
    return error.what();
  }
  return {};
}

}  // namespace

TEST_CASE("client frames lines, skips blanks and keeps one command in flight", "[printer][client]") {
  Link link;
  auto client = connect(link);
  CHECK(client->enqueue("G28 ; home") != 0);
  CHECK(client->enqueue("   ") == 0);
  CHECK(client->enqueue("; comment only") == 0);
  client->enqueue("G1 X10 Y10 F3000");
  pump(link, *client, 20ms);
  CHECK(link.sent() == std::vector<std::string>{framed(1, "G28")});
  pump(link, *client, 50ms);
  CHECK(link.sent().empty());  // nothing more until the ok
  link.reply("ok\n");
  pump(link, *client, 20ms);
  CHECK(link.sent() == std::vector<std::string>{framed(2, "G1 X10 Y10 F3000")});
  link.reply("ok\n");
  pump(link, *client, 20ms);
  CHECK(client->idle());
  REQUIRE(client->log().size() == 2);
  CHECK(client->log()[0].state == CommandRecord::State::kAcknowledged);
  CHECK(client->log()[1].times_sent == 1);
}

TEST_CASE("client refuses lines beyond Marlin's 96-byte buffer before sending anything", "[printer][client]") {
  Link link;
  auto client = connect(link);
  const std::string long_line = "M117 " + std::string(90, 'x');
  CHECK_THROWS_AS(client->enqueue(long_line), layerscan::GcodeError);
  CHECK_THROWS_WITH(client->stream({"G28", "G1 X1", long_line}),
                    Catch::Contains("line 3") && Catch::Contains("nothing was sent"));
  pump(link, *client, 20ms);
  CHECK(link.sent().empty());
  // 95 bytes on the wire with "N1 " and "*cs" is still fine.
  const std::string fitting = "M117 " + std::string(95 - 5 - 7 - 4, 'y');
  CHECK(framed(1, fitting).size() <= 95);
  CHECK_NOTHROW(client->enqueue(fitting));
}

TEST_CASE("client honours Resend with and without the following ok", "[printer][client][resend]") {
  Link link;
  auto client = connect(link);
  client->enqueue("G1 X1");
  client->enqueue("G1 X2");
  pump(link, *client, 20ms);
  REQUIRE(link.sent() == std::vector<std::string>{framed(1, "G1 X1")});
  SECTION("Marlin: error, Resend, ok") { link.reply("Error:checksum mismatch, Last Line: 0\nResend: 1\nok\n"); }
  SECTION("Resend without ok") { link.reply("Resend:1\n"); }
  SECTION("Teacup/RepRap style rs") { link.reply("rs N1\nok\n"); }
  pump(link, *client, 80ms);
  CHECK(link.sent() == std::vector<std::string>{framed(1, "G1 X1")});  // exactly once more, not twice
  link.reply("ok\n");
  pump(link, *client, 20ms);
  CHECK(link.sent() == std::vector<std::string>{framed(2, "G1 X2")});
  CHECK(client->statistics().resends_honoured == 1);
  CHECK(client->log()[0].times_sent == 2);
}

TEST_CASE("client ignores the repeated requests that follow Marlin's buffer flush", "[printer][client][resend]") {
  Link link;
  MarlinClient::Options options = fast_options();
  options.window = 3;
  auto client = connect(link, options);
  for (int i = 1; i <= 3; ++i) client->enqueue("G1 X" + std::to_string(i));
  pump(link, *client, 20ms);
  REQUIRE(link.sent().size() == 3);
  // Line 1 was damaged; lines 2 and 3 arrive afterwards and draw the same request again.
  link.reply(
      "Error:checksum mismatch, Last Line: 0\nResend: 1\nok\n"
      "Error:Line Number is not Last Line Number+1, Last Line: 0\nResend: 1\nok\n"
      "Error:Line Number is not Last Line Number+1, Last Line: 0\nResend: 1\nok\n");
  pump(link, *client, 100ms);
  CHECK(link.sent() == std::vector<std::string>{framed(1, "G1 X1"), framed(2, "G1 X2"), framed(3, "G1 X3")});
  CHECK(client->statistics().resends_honoured == 1);
  CHECK(client->statistics().duplicate_resends_ignored == 2);
  link.reply("ok\nok\nok\n");
  pump(link, *client, 20ms);
  CHECK(client->idle());
}

TEST_CASE("client stops on resend requests it cannot honour safely", "[printer][client][resend]") {
  Link link;
  MarlinClient::Options options = fast_options();
  options.history_lines = 10;
  auto client = connect(link, options);
  SECTION("older than the history") {
    for (int i = 1; i <= 20; ++i) {
      client->enqueue("G1 X" + std::to_string(i));
      pump(link, *client, 5ms);
      link.reply("ok\n");
      pump(link, *client, 5ms);
    }
    pump(link, *client, 20ms);
    link.sent();
    link.reply("Resend: 2\nok\n");
    CHECK_THROWS_WITH(pump(link, *client, 50ms), Catch::Contains("older than the 10 lines kept"));
  }
  SECTION("a line never sent") {
    client->enqueue("G1 X1");
    pump(link, *client, 20ms);
    CHECK(link.sent().size() == 1);
    link.reply("Resend: 99\nok\n");
    CHECK_THROWS_WITH(pump(link, *client, 50ms), Catch::Contains("implausible"));
  }
  SECTION("the same line over and over") {
    client->enqueue("G1 X1");
    CHECK_THROWS_WITH(
        [&] {
          for (int i = 0; i < 50; ++i) {
            pump(link, *client, 10ms);
            if (!link.sent().empty()) link.reply("Error:checksum mismatch, Last Line: 0\nResend: 1\nok\n");
          }
        }(),
        Catch::Contains("times in a row"));
  }
  // The job stops: later calls fail with the same message and nothing more goes out.
  CHECK_FALSE(client->failure().empty());
  CHECK_THROWS_AS(client->enqueue("G1 X5"), layerscan::SerialError);
  CHECK(link.sent().empty());
}

TEST_CASE("client ignores a Resend number contradicted by the error before it", "[printer][client][resend]") {
  Link link;
  auto client = connect(link);
  client->enqueue("G1 X1");
  client->enqueue("G1 X2");
  pump(link, *client, 20ms);
  link.sent();
  link.reply("Error:checksum mismatch, Last Line: 0\nResend: 9\nok\n");  // "1" damaged into "9" on the way back
  pump(link, *client, 60ms);
  CHECK(client->failure().empty());
  CHECK(client->statistics().corrupted_resends_ignored == 1);
  // The swallowed ok leaves line 1 in flight; a stall probe sorts it out through the firmware's own checks.
}

TEST_CASE("client probes a stalled printer with M105 and then gives up clearly", "[printer][client][timeout]") {
  Link link;
  auto client = connect(link);
  client->enqueue("G1 X1");
  pump(link, *client, 20ms);
  link.sent();
  SECTION("a lost ok is recovered by the probe") {
    pump(link, *client, 200ms);
    CHECK(link.sent() == std::vector<std::string>{framed(2, "M105")});
    link.reply("ok T:20.00 /0.00 B:20.00 /0.00 @:0 B@:0\n");
    pump(link, *client, 20ms);
    CHECK(client->idle());
    CHECK(client->statistics().stalls == 1);
    CHECK(client->temperatures().size() == 2);
  }
  SECTION("silence ends in a clear error") {
    CHECK_THROWS_WITH(pump(link, *client, 1000ms), Catch::Contains("not responding") && Catch::Contains("G1 X1"));
  }
}

TEST_CASE("a probe after a Resend whose ok was lost retransmits the rewound lines first",
          "[printer][client][timeout]") {
  // Found by the soak: line 2 arrives damaged and the Resend that answers it is lost; the client probes (3),
  // Marlin asks for 2 again, the client resends 2 (window 1) and keeps 3 back; 2's ok is lost. The next probe
  // (4) must not wait behind 3, or nothing ever moves again.
  Link link;
  auto client = connect(link);
  client->enqueue("G1 X1");
  client->enqueue("G1 X2");
  client->enqueue("G1 X3");
  pump(link, *client, 20ms);
  REQUIRE(link.sent() == std::vector<std::string>{framed(1, "G1 X1")});
  link.reply("ok\n");
  pump(link, *client, 20ms);
  REQUIRE(link.sent() == std::vector<std::string>{framed(2, "G1 X2")});
  pump(link, *client, 200ms);  // silence: the first probe
  REQUIRE(link.sent() == std::vector<std::string>{framed(3, "M105")});
  link.reply("Error:Line Number is not Last Line Number+1, Last Line: 1\nResend: 2\nok\n");
  pump(link, *client, 80ms);
  REQUIRE(link.sent() == std::vector<std::string>{framed(2, "G1 X2")});  // the resend; its ok never comes
  pump(link, *client, 200ms);
  const std::vector<std::string> probes = link.sent();
  REQUIRE(probes.size() >= 2);  // another probe may follow if the wire stays quiet long enough
  CHECK(probes[0] == framed(3, "M105"));
  CHECK(probes[1] == framed(4, "M105"));
  std::string oks;
  for (std::size_t i = 0; i < probes.size(); ++i) oks += "ok T:20.00 /0.00 B:20.00 /0.00 @:0 B@:0\n";
  link.reply("ok\n" + oks);  // line 2's ok after all, then every probe's
  pump(link, *client, 30ms);
  const std::vector<std::string> last = link.sent();
  REQUIRE(last.size() == 1);
  CHECK(parse_received_line(last[0]).command == "G1 X3");
  link.reply("ok\n");
  pump(link, *client, 30ms);
  CHECK(client->idle());
}

TEST_CASE("long commands may take long, busy keepalives extend the wait", "[printer][client][timeout]") {
  Link link;
  auto client = connect(link);
  client->enqueue("M190 S60");
  pump(link, *client, 400ms);  // far beyond reply_timeout, within long_command_timeout
  CHECK(link.sent() == std::vector<std::string>{framed(1, "M190 S60")});
  CHECK(client->statistics().stalls == 0);
  link.reply("ok\n");
  client->enqueue("G4 S1");
  pump(link, *client, 20ms);
  link.sent();
  // An ordinary command kept alive by busy lines is not a stall either.
  client->enqueue("G1 X1");
  for (int i = 0; i < 6; ++i) {
    link.reply("echo:busy: processing\n");
    pump(link, *client, 100ms);
  }
  link.reply("ok\n");
  pump(link, *client, 20ms);
  CHECK(link.sent() == std::vector<std::string>{framed(3, "G1 X1")});
  CHECK(client->statistics().stalls == 0);
  CHECK(client->statistics().busy_lines == 6);
}

TEST_CASE("a reset or a halt stops the job with a clear error", "[printer][client]") {
  Link link;
  auto client = connect(link);
  client->enqueue("G28");
  client->enqueue("G1 X10");
  client->enqueue("G1 X20");
  pump(link, *client, 20ms);
  link.reply("ok\n");
  pump(link, *client, 20ms);
  link.sent();
  SECTION("start") {
    link.reply("start\necho:Marlin 2.1.2\n");
    CHECK_THROWS_WITH(pump(link, *client, 50ms), Catch::Contains("reset") && Catch::Contains("homed again"));
    CHECK(client->needs_homing());
  }
  SECTION("halt") {
    link.reply("Error:Printer halted. kill() called!\n");
    CHECK_THROWS_WITH(pump(link, *client, 50ms), Catch::Contains("halted"));
  }
  SECTION("host action cancel") {
    link.reply("//action:cancel\n");
    CHECK_THROWS_WITH(pump(link, *client, 50ms), Catch::Contains("cancel"));
  }
  CHECK(link.sent().empty());
  CHECK(client->log()[2].state == CommandRecord::State::kDropped);
}

TEST_CASE("a duplicated ok does not acknowledge a line that was not sent", "[printer][client]") {
  Link link;
  auto client = connect(link);
  client->enqueue("G1 X1");
  pump(link, *client, 20ms);
  link.reply("ok\nok\n");
  pump(link, *client, 30ms);
  CHECK(client->statistics().unexpected_oks == 1);
  client->enqueue("G1 X2");
  pump(link, *client, 20ms);
  CHECK(link.sent() == std::vector<std::string>{framed(1, "G1 X1"), framed(2, "G1 X2")});
  CHECK_FALSE(client->idle());
}

TEST_CASE("M112 bypasses the queue and flow control", "[printer][client]") {
  Link link;
  auto client = connect(link);
  client->enqueue("G1 X1");
  client->enqueue("G1 X2");
  pump(link, *client, 20ms);
  link.sent();
  client->emergency_stop();
  CHECK(link.sent() == std::vector<std::string>{"M112"});
  CHECK_THROWS_WITH(client->poll(1ms), Catch::Contains("emergency stop"));
}

TEST_CASE("motion sync waits for M400 and reads M114", "[printer][client]") {
  Link link;
  auto client = connect(link);
  link.firmware = [&link](const std::string& line) {
    if (line == framed(1, "M400")) link.reply("echo:busy: processing\nok\n");
    // The first report is damaged in a way that still parses; only agreeing reports count.
    if (line == framed(2, "M114")) link.reply("X:12.50 Y:30900 Z:0.20 E:3.10 Count X:1000 Y:2400 Z:80\nok\n");
    if (line == framed(3, "M114")) link.reply("X:12.50 Y:30.00 Z:0.20 E:3.10 Count X:1000 Y:2400 Z:80\nok\n");
    if (line == framed(4, "M114")) link.reply("X:12.50 Y:30.00 Z:0.20 E:3.10 Count X:1000 Y:2400 Z:80\nok\n");
  };
  const PositionReport position = client->synchronize_motion();
  CHECK(link.sent().size() == 4);
  CHECK(position.x_mm == Approx(12.5));
  CHECK(position.y_mm == Approx(30.0));
  CHECK(position.z_mm == Approx(0.2));
}

TEST_CASE("a printer flooding random bytes ends the link: it sends no valid replies", "[printer][client][garbage]") {
  Link link(Link::Time::moves_when_told);  // the clock stands still: only the flood itself can end the link
  MarlinClient::Options options = fast_options();
  auto client = connect(link, options);
  client->enqueue("G1 X1");
  poll_once(*client);
  REQUIRE(link.sent() == std::vector<std::string>{framed(1, "G1 X1")});
  // Noise as from a printer at another baud rate: random bytes, a line end now and then.
  std::mt19937 random(7);
  std::string error;
  for (int i = 0; i < 2000 && error.empty(); ++i) {
    std::string bytes(512, '\0');
    for (char& byte : bytes) byte = static_cast<char>(random() & 0xff);
    link.reply(bytes);
    error = poll_once(*client, 20ms);
  }
  CHECK_THAT(error, Catch::Contains("sends no valid replies") && Catch::Contains("G1 X1"));
  CHECK(client->statistics().garbage_lines == static_cast<std::uint64_t>(options.max_unreadable_lines));
  CHECK_FALSE(client->failure().empty());
}

TEST_CASE("unreadable lines are no sign of life: a trickle of them ends the link in bounded time",
          "[printer][client][garbage]") {
  Link link(Link::Time::moves_when_told);
  ManualClock& clock = link.clock;
  MarlinClient::Options options = fast_options();
  options.reply_timeout = 1000ms;
  options.probe_timeout = 500ms;
  options.probe_attempts = 2;
  options.max_unreadable_lines = 100000;  // only the silence can end it here
  auto client = connect(link, options);
  client->enqueue("G1 X1");
  poll_once(*client);
  REQUIRE(link.sent() == std::vector<std::string>{framed(1, "G1 X1")});
  const auto start = clock.elapsed();
  std::string error;
  for (int i = 0; i < 200 && error.empty(); ++i) {  // one damaged line every 50 ms, for up to 10 s
    link.reply(std::string("o\x8b\x01 T:2\xf0\n"));
    clock.advance(50ms);
    error = poll_once(*client, 20ms);
  }
  CHECK_THAT(error, Catch::Contains("sends no valid replies") && Catch::Contains("G1 X1"));
  // The silence of a dead printer: reply_timeout, then two probes of probe_timeout each went unanswered.
  CHECK(client->statistics().probes_sent == 2);
  CHECK(clock.elapsed() - start == 2000ms);
}

TEST_CASE("connecting to a printer that answers only with noise says so", "[printer][client][garbage]") {
  Link link;
  MarlinClient::Options options = fast_options();
  options.connect_timeout = 300ms;
  options.clock = &link.clock;
  MarlinClient client(link, options);
  int answered = 0;
  link.firmware = [&](const std::string& line) {  // every M110 is answered, but at the wrong baud rate
    if (line == frame_marlin_line(0, "M110 N0")) {
      link.reply("\xf8\x80\xfe\x1c\x8f\n");
      ++answered;
    }
  };
  CHECK_THROWS_WITH(client.connect(), Catch::Contains("sends no valid replies") && Catch::Contains("M110"));
  CHECK(answered == 3);
  CHECK(link.clock.elapsed() >= 300ms);
}

namespace {

// The production timeouts (10 s reply, 3 s probe, 3 probes, 600 s long commands) on a manual clock.
MarlinClient::Options production_options(const ManualClock& clock) {
  MarlinClient::Options options;
  options.min_reply_timeout = 200ms;
  options.round_trip_factor = 4.0;
  options.clock = &clock;
  return options;
}

// Polls (the clock standing still) until the client has read what the printer wrote and has nothing in flight.
void settle(MarlinClient& client) {
  for (int i = 0; i < 200 && !client.idle(); ++i) poll_once(client, 10ms);
}

// `count` commands, each acknowledged `round_trip` after it went out.
void exchange(Link& link, MarlinClient& client, ManualClock& clock, int count, std::chrono::milliseconds round_trip) {
  for (int i = 0; i < count; ++i) {
    client.enqueue("G1 X" + std::to_string(i));
    poll_once(client);
    clock.advance(round_trip);
    link.reply("ok\n");
    settle(client);
  }
  link.sent();
}

// Advances the clock in 50 ms steps until the client writes something; returns how long that took (capped).
std::chrono::milliseconds time_to_next_line(Link& link, MarlinClient& client, ManualClock& clock,
                                            std::vector<std::string>& written, std::chrono::milliseconds cap) {
  std::chrono::milliseconds waited{0};
  written.clear();
  while (written.empty() && waited < cap) {
    clock.advance(50ms);
    waited += 50ms;
    poll_once(client);
    written = link.sent();
  }
  return waited;
}

const char* const kProbeAnswer = "ok T:20.00 /0.00 B:20.00 /0.00 @:0 B@:0\n";

}  // namespace

TEST_CASE("a lost ok is probed after a few of the link's round trips, not after reply_timeout",
          "[printer][client][timeout][adaptive]") {
  Link link(Link::Time::moves_when_told);
  ManualClock& clock = link.clock;
  auto client = connect(link, production_options(clock));
  exchange(link, *client, clock, 40, 100ms);  // this link answers in 100 ms
  client->enqueue("G1 X100");
  poll_once(*client);
  REQUIRE(link.sent() == std::vector<std::string>{framed(41, "G1 X100")});
  // Its ok is lost: the probe follows 4 round trips later, not after the 10 s ceiling.
  std::vector<std::string> written;
  CHECK(time_to_next_line(link, *client, clock, written, 12000ms) == 400ms);
  CHECK(written == std::vector<std::string>{framed(42, "M105")});
  link.reply(kProbeAnswer);
  settle(*client);
  CHECK(client->idle());
  CHECK(client->statistics().stalls == 1);
  CHECK(client->stall_timeout() == 400ms);
}

TEST_CASE("stalls one after another do not stretch the stall timeout", "[printer][client][timeout][adaptive]") {
  Link link(Link::Time::moves_when_told);
  ManualClock& clock = link.clock;
  auto client = connect(link, production_options(clock));
  exchange(link, *client, clock, 40, 30ms);  // 4 x 30 ms is under the floor: 200 ms
  long long line = 41;
  for (int lost = 0; lost < 10; ++lost) {
    INFO("lost ok " << lost + 1);
    client->enqueue("G1 Y" + std::to_string(lost));
    poll_once(*client);
    REQUIRE(link.sent() == std::vector<std::string>{framed(line++, "G1 Y" + std::to_string(lost))});
    std::vector<std::string> written;
    CHECK(time_to_next_line(link, *client, clock, written, 12000ms) == 200ms);
    CHECK(written == std::vector<std::string>{framed(line++, "M105")});
    clock.advance(30ms);
    link.reply(kProbeAnswer);
    settle(*client);
    REQUIRE(client->idle());
  }
  CHECK(client->statistics().stalls == 10);
  CHECK(client->stall_timeout() == 200ms);
}

TEST_CASE("a lost ok of a long command is probed after a few of the firmware's keepalive intervals",
          "[printer][client][timeout][adaptive]") {
  Link link(Link::Time::moves_when_told);
  ManualClock& clock = link.clock;
  auto client = connect(link, production_options(clock));
  exchange(link, *client, clock, 40, 20ms);
  // Homing, with the firmware saying it is busy every 250 ms: the link learns how long a working firmware is quiet.
  client->enqueue("G28");
  poll_once(*client);
  for (int i = 0; i < 12; ++i) {
    clock.advance(250ms);
    link.reply("echo:busy: processing\n");
    for (int k = 0; k < 20 && client->statistics().busy_lines < static_cast<std::uint64_t>(i + 1); ++k) {
      poll_once(*client, 10ms);
    }
  }
  link.reply("ok\n");
  settle(*client);
  link.sent();
  // An M400 whose ok is lost: probed after 4 keepalive intervals (1 s), not after the 10 s ceiling.
  client->enqueue("M400");
  poll_once(*client);
  REQUIRE(link.sent() == std::vector<std::string>{framed(42, "M400")});
  std::vector<std::string> written;
  CHECK(time_to_next_line(link, *client, clock, written, 12000ms) == 1000ms);
  CHECK(written == std::vector<std::string>{framed(43, "M105")});
}

TEST_CASE("long commands keep their long rule while the stall timeout is short",
          "[printer][client][timeout][adaptive]") {
  Link link(Link::Time::moves_when_told);
  ManualClock& clock = link.clock;
  MarlinClient::Options options = production_options(clock);
  options.long_command_timeout = 60000ms;
  auto client = connect(link, options);
  exchange(link, *client, clock, 40, 20ms);
  REQUIRE(client->stall_timeout() == 200ms);
  // Heating without keepalives: silence is what this firmware does while it waits, for up to a minute.
  client->enqueue("M190 S60");
  poll_once(*client);
  link.sent();
  for (int i = 0; i < 50; ++i) {
    clock.advance(1000ms);
    poll_once(*client, 1ms);
  }
  CHECK(link.sent().empty());
  link.reply("ok\n");
  settle(*client);
  // Homing with a busy line every 2 s (Marlin's HOST_KEEPALIVE): quiet for 2 s at a time is normal while working.
  client->enqueue("G28");
  poll_once(*client);
  link.sent();
  for (int i = 0; i < 12; ++i) {
    clock.advance(2000ms);
    link.reply("echo:busy: processing\n");
    for (int k = 0; k < 20 && client->statistics().busy_lines < static_cast<std::uint64_t>(i + 1); ++k) {
      poll_once(*client, 10ms);
    }
  }
  link.reply("ok\n");
  settle(*client);
  CHECK(link.sent().empty());
  CHECK(client->statistics().stalls == 0);
  // Ordinary commands still get the short timeout.
  CHECK(client->stall_timeout() == 200ms);
}

TEST_CASE("with a short stall timeout a silent printer still gets the full time before the link gives up",
          "[printer][client][timeout][adaptive]") {
  Link link(Link::Time::moves_when_told);
  ManualClock& clock = link.clock;
  auto client = connect(link, production_options(clock));
  exchange(link, *client, clock, 40, 20ms);
  client->enqueue("G1 X100");
  poll_once(*client);
  link.sent();
  std::string error;
  std::chrono::milliseconds waited{0};
  while (error.empty() && waited < 60000ms) {
    clock.advance(50ms);
    waited += 50ms;
    error = poll_once(*client, 1ms);
  }
  CHECK_THAT(error, Catch::Contains("not responding") && Catch::Contains("G1 X100"));
  // reply_timeout + probe_attempts x probe_timeout, as with fixed timeouts: 10 s + 3 x 3 s.
  CHECK(waited == 19000ms);
  // The probes back off (200 ms, doubling up to probe_timeout): a few, not one every 200 ms.
  const auto probes = client->statistics().probes_sent;
  CHECK(probes >= 3);
  CHECK(probes <= 12);
}

TEST_CASE("a false alarm during a long wait costs a few probes, not a flood", "[printer][client][timeout][adaptive]") {
  Link link(Link::Time::moves_when_told);
  ManualClock& clock = link.clock;
  auto client = connect(link, production_options(clock));
  exchange(link, *client, clock, 40, 20ms);
  // The firmware's keepalives have been seen, and its long commands so far were quick (M400s ending at once).
  link.reply("echo:busy: processing\n");
  for (int i = 0; i < 10; ++i) {
    client->enqueue("M400");
    poll_once(*client);
    clock.advance(20ms);
    link.reply("ok\n");
    settle(*client);
  }
  link.sent();
  // Bed levelling for a minute, a busy line every 2 s (Marlin's HOST_KEEPALIVE): quieter than ever seen so far.
  client->enqueue("G29");
  poll_once(*client);
  REQUIRE(link.sent() == std::vector<std::string>{framed(51, "G29")});
  std::size_t probes = 0;
  for (int second = 0; second < 60; ++second) {
    for (int step = 0; step < 20; ++step) {
      clock.advance(50ms);
      REQUIRE(poll_once(*client, 1ms).empty());
    }
    probes += link.sent().size();
    if (second % 2 == 1) link.reply("echo:busy: processing\n");
  }
  CHECK(probes >= 1);  // the silence was longer than this link's stall timeout: probed, once or a few times
  CHECK(probes <= 5);
  CHECK(client->failure().empty());
}

TEST_CASE("motion sync: unreadable reports between readable ones do not count against it", "[printer][client]") {
  // With many damaged replies, a readable report often has an unreadable one on either side; any two readable
  // reports after the M400 must agree, whatever came between them.
  Link link;
  auto client = connect(link);
  const std::string report = "X:12.50 Y:30.00 Z:0.20 E:3.10 Count X:1000 Y:2400 Z:80\n";
  const std::string damaged = "X:12.50 Y:30.00 Z:0.20 E:3.10 Co\x9ant X:1000 Y:2400 Z:80\n";
  int m114s = 0;
  link.firmware = [&](const std::string& line) {
    const ReceivedLine received = parse_received_line(line);
    if (received.command == "M400") link.reply("ok\n");
    if (received.command == "M114") link.reply((m114s++ % 2 == 0 ? report : damaged) + "ok\n");
  };
  std::optional<PositionReport> position;
  std::string error;
  try {
    position = client->synchronize_motion();
  } catch (const layerscan::SerialError& e) {
    error = e.what();
  }
  INFO(error);
  REQUIRE(position.has_value());
  CHECK(position->y_mm == Approx(30.0));
  CHECK(m114s == 3);  // readable, unreadable, readable
}

TEST_CASE("a cancel during a heating wait sends M108 at once, out of band, and keeps the ok count right",
          "[printer][client][cancel]") {
  Link link;
  auto client = connect(link);
  std::atomic<bool> cancel{false};
  bool m108_seen = false;
  bool heating = false;
  link.firmware = [&](const std::string& line) {
    const ReceivedLine received = parse_received_line(line);
    if (received.command == "M109 S200") {
      heating = true;
      link.reply(" T:25.0 /200.0 B:20.0 /0.0 @:127 B@:0 W:?\n");  // M109's wait output, no ok
    }
    if (line == "M108" && heating) {  // Marlin's emergency parser: the wait ends, M109's ok follows
      m108_seen = true;
      heating = false;
      link.reply("ok\n");
    }
    // The M108 line itself is read after the wait, as a no-op: its ok comes before the next line's.
    if (received.line_number && received.command == "M104 S0") link.reply("ok\n");
  };
  StreamCallbacks callbacks;
  callbacks.cancel = &cancel;
  callbacks.synchronize = false;
  std::size_t temperature_reports = 0;
  callbacks.temperatures = [&](const std::vector<TemperatureReading>& readings) {
    ++temperature_reports;
    REQUIRE_FALSE(readings.empty());
    CHECK(readings[0].target_c == 200.0);
    cancel = true;  // Ctrl-C while it heats
  };
  const StreamResult result = client->stream({"M109 S200", "G1 X10 F3000", "G1 X20"}, callbacks);
  CHECK(m108_seen);
  CHECK(temperature_reports >= 1);  // reported while the wait went on, not after it
  CHECK(result.commands_sent == 1);
  // After the cancel, the safe stop's first line gets its own ok, not the M108's.
  client->enqueue("M104 S0");
  pump(link, *client, 100ms);
  const std::vector<std::string> expected{framed(1, "M109 S200"), "M108", framed(2, "M104 S0")};
  CHECK(link.sent() == expected);  // what the printer received, in order
  CHECK(client->log().back().command == "M104 S0");
  CHECK(client->log().back().state == CommandRecord::State::kSent);  // the printer did not acknowledge it
  CHECK(client->statistics().unexpected_oks == 0);
  CHECK(client->statistics().heating_wait_breaks_sent == 1);
}
