// The Moonraker agent's pure parts (byte offsets as Klipper counts them, hold windows, a block's commands in a
// hold) and the JSON-RPC client's framing against a Unix-socket peer that frames as Moonraker does
// (moonraker/components/extensions.py, UnixSocketClient: json + b"\x03" per message, read with readuntil(b"\x03")).
// The agent with the macros on a real Klipper + Moonraker: integrations/klipper/tests/real_klipper_agent.py.
#include "layerscan/daemon/moonraker_agent.h"

#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <catch2/catch.hpp>
#include <filesystem>
#include <thread>

#include "layerscan/common/error.h"
#include "layerscan/printer/moonraker_client.h"
#include "temp_folder.h"

namespace fs = std::filesystem;
using layerscan::daemon::hold_step_commands;
using layerscan::daemon::hold_windows;
using layerscan::daemon::line_offsets;
using layerscan::printer::MoonrakerClient;
using layerscan::printer::MoonrakerError;
using nlohmann::json;

TEST_CASE("line offsets count bytes as Klipper's virtual_sdcard does", "[moonraker]") {
  // virtual_sdcard.work_handler: next_file_position = file_position + len(line.encode()) + 1, lines split at \n.
  CHECK(line_offsets("G28\nG1 X1\r\nM84\n") == std::vector<std::int64_t>{0, 4, 11});
  CHECK(line_offsets("G28") == std::vector<std::int64_t>{0});
  // UTF-8 in a comment: bytes, not characters.
  CHECK(line_offsets("; \xc3\xa9t\xc3\xa9\nG1 X1\n") == std::vector<std::int64_t>{0, 8});
}

TEST_CASE("a hold window runs from the scan's line to the next layer's first extrusion", "[moonraker]") {
  const std::string text =
      "G28\n"                   // 1 @0
      ";LAYER_CHANGE\n"         // 2 @4
      "G1 Z0.3 F600\n"          // 3 @18
      "LAYERSCAN_LAYER\n"       // 4 @31
      "G1 E1 F1800\n"           // 5 @47  un-retract: not an extrusion of the layer
      "G1 X10 Y10 E2.5\n"       // 6 @59  first extrusion
      ";LAYER_CHANGE\n"         // 7 @75
      "G1 Z0.6\n"               // 8 @89
      "G1 X20 Y10\n"            // 9 @97  travel
      "G1 X20 Y20 E3 ; wall\n"  // 10 @108
      "M84\n";
  const json scans = json::parse(R"([{"layer": 0, "before_line": 7}, {"layer": -1, "before_line": 2}])");
  const auto windows = hold_windows(text, scans);
  REQUIRE(windows.size() == 2);
  CHECK(windows[0].layer == -1);  // in file order
  CHECK(windows[0].from_byte == 4);
  CHECK(windows[0].until_byte == 59);
  CHECK(windows[1].layer == 0);
  CHECK(windows[1].from_byte == 75);
  CHECK(windows[1].until_byte == 108);
  CHECK_THROWS_AS(hold_windows(text, json::parse(R"([{"layer": 3, "before_line": 40}])")), layerscan::ConfigError);
}

TEST_CASE("in a hold a block keeps its moves and leaves retraction and extruder modes to the macros", "[moonraker]") {
  const std::vector<std::string> planned = {"G90", "M83", "G1 E-5 F2700", "G1 Z5.3 F300", "G1 X43 Y110 F9000", "M400"};
  CHECK(hold_step_commands(planned) == std::vector<std::string>{"G90", "G1 Z5.3 F300", "G1 X43 Y110 F9000", "M400"});
  CHECK(hold_step_commands({"m82", "g1 e5 f2700", "G1 X1 Y2"}) == std::vector<std::string>{"G1 X1 Y2"});
}

namespace {

// One connection on a Unix socket, answering like Moonraker: responses by id, a notification, messages split
// and joined across writes.
class FramingPeer {
 public:
  FramingPeer() {
    path_ = (fs::temp_directory_path() / ("ls-moonraker-" + std::to_string(::getpid()) + ".sock")).string();
    fs::remove(path_);
    listener_ = ::socket(AF_UNIX, SOCK_STREAM, 0);
    sockaddr_un address{};
    address.sun_family = AF_UNIX;
    std::snprintf(address.sun_path, sizeof address.sun_path, "%s", path_.c_str());
    REQUIRE(::bind(listener_, reinterpret_cast<sockaddr*>(&address), sizeof address) == 0);
    REQUIRE(::listen(listener_, 1) == 0);
    thread_ = std::thread([this] { serve(); });
  }
  ~FramingPeer() {
    ::shutdown(listener_, SHUT_RDWR);
    if (thread_.joinable()) thread_.join();
    ::close(listener_);
    fs::remove(path_);
  }
  const std::string& path() const { return path_; }

 private:
  void send(int connection, const std::string& bytes) { (void)::write(connection, bytes.data(), bytes.size()); }

  void serve() {
    const int connection = ::accept(listener_, nullptr, nullptr);
    if (connection < 0) return;
    std::string buffer;
    char chunk[4096];
    for (bool open = true; open;) {
      const ssize_t n = ::read(connection, chunk, sizeof chunk);
      if (n <= 0) break;
      buffer.append(chunk, static_cast<std::size_t>(n));
      std::size_t end;
      while ((end = buffer.find('\x03')) != std::string::npos) {
        const json request = json::parse(buffer.substr(0, end));
        buffer.erase(0, end + 1);
        const std::string method = request["method"];
        const json id = request["id"];
        if (method == "echo") {
          // A notification before the answer, and the answer split over two writes.
          const std::string note =
              json{{"jsonrpc", "2.0"}, {"method", "notify_status_update"}, {"params", {{{"x", 1}}, 2.5}}}.dump();
          const std::string answer = json{{"jsonrpc", "2.0"}, {"result", request["params"]}, {"id", id}}.dump();
          send(connection, note + '\x03' + answer.substr(0, 5));
          std::this_thread::sleep_for(std::chrono::milliseconds(20));
          send(connection, answer.substr(5) + '\x03');
        } else if (method == "fail") {
          send(connection,
               json{{"jsonrpc", "2.0"}, {"error", {{"code", 400}, {"message", "Printer not ready"}}}, {"id", id}}
                       .dump() +
                   '\x03');
        } else if (method == "close") {
          open = false;  // hang up with the call unanswered
          break;
        }  // "silent": no answer
      }
    }
    ::close(connection);
  }

  std::string path_;
  int listener_ = -1;
  std::thread thread_;
};

}  // namespace

TEST_CASE("the Moonraker client frames, answers by id, passes notifications and fails cleanly", "[moonraker]") {
  FramingPeer peer;
  std::mutex mutex;
  std::vector<std::pair<std::string, json>> notes;
  std::string closed;
  MoonrakerClient client(
      "unix:" + peer.path(),
      [&](const std::string& method, const json& params) {
        std::lock_guard lock(mutex);
        notes.emplace_back(method, params);
      },
      [&](const std::string& why) {
        std::lock_guard lock(mutex);
        closed = why;
      });
  CHECK(client.call("echo", {{"script", "G28"}}) == json{{"script", "G28"}});
  {
    std::lock_guard lock(mutex);
    REQUIRE(notes.size() == 1);
    CHECK(notes[0].first == "notify_status_update");
    CHECK(notes[0].second[0]["x"] == 1);
  }
  try {
    client.call("fail");
    FAIL("no error");
  } catch (const MoonrakerError& error) {
    CHECK(error.code() == 400);
    CHECK(std::string(error.what()).find("fail: Printer not ready") != std::string::npos);
  }
  CHECK_THROWS_AS(client.call("silent", json::object(), std::chrono::milliseconds(100)), MoonrakerError);
  // The peer hangs up while a call waits: the call fails at once (not at its time-out), and so do later ones.
  const auto asked = std::chrono::steady_clock::now();
  CHECK_THROWS_AS(client.call("close", json::object(), std::chrono::seconds(20)), MoonrakerError);
  CHECK(std::chrono::steady_clock::now() - asked < std::chrono::seconds(10));
  CHECK_FALSE(client.connected());
  CHECK_THROWS_AS(client.call("echo"), MoonrakerError);
  for (int i = 0; i < 200; ++i) {  // the closed handler runs on the reader thread, just after the calls fail
    {
      std::lock_guard lock(mutex);
      if (!closed.empty()) break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  std::lock_guard lock(mutex);
  CHECK(closed == "Moonraker closed the connection");
}

TEST_CASE("the Moonraker client names the socket it cannot reach and refuses other addresses", "[moonraker]") {
  try {
    MoonrakerClient client("unix:/nonexistent/moonraker.sock", {});
    FAIL("connected");
  } catch (const MoonrakerError& error) {
    CHECK(std::string(error.what()).find("cannot connect to /nonexistent/moonraker.sock: ") != std::string::npos);
  }
  CHECK_THROWS_AS(MoonrakerClient("ws://printer.local:7125/websocket", {}), MoonrakerError);
  // "~/" as Moonraker's docs write the socket's path: the shell does not expand it after "unix:".
  try {
    MoonrakerClient client("unix:~/no-such-folder/moonraker.sock", {});
    FAIL("connected");
  } catch (const MoonrakerError& error) {
    CHECK(std::string(error.what())
              .find("cannot connect to " + std::string(std::getenv("HOME")) + "/no-such-folder/moonraker.sock") !=
          std::string::npos);
  }
}

TEST_CASE("a macro's call written as a RESPOND line reads back as the remote call", "[moonraker]") {
  // Klipper's RESPOND PREFIX=layerscan_call MSG="..." prints "layerscan_call ..." (klippy/extras/respond.py).
  const auto call = layerscan::daemon::parse_respond_call(
      "layerscan_call layerscan_capture layer=-1 step=12 x=43.0 y=110.25 z=5.0 note=abc");
  REQUIRE(call);
  CHECK(call->first == "layerscan_capture");
  CHECK(call->second == json{{"layer", -1}, {"step", 12}, {"x", 43.0}, {"y", 110.25}, {"z", 5.0}, {"note", "abc"}});
  CHECK(call->second["layer"].is_number_integer());
  CHECK_FALSE(layerscan::daemon::parse_respond_call("// layerscan held X:0.000"));
  CHECK_FALSE(layerscan::daemon::parse_respond_call("layerscan_call "));
}

TEST_CASE("serve --moonraker refuses what contradicts it and names the socket it cannot reach", "[moonraker][cli]") {
  const std::string layerscan = LAYERSCAN_BINARY_PATH;
  std::string output;
  CHECK(layerscan::testing::run_command(layerscan + " serve --moonraker unix:/nonexistent.sock --virtual 2>&1",
                                        output) != 0);
  CHECK_THAT(output, Catch::Contains("neither --port nor --virtual"));
  CHECK(layerscan::testing::run_command(layerscan + " serve --virtual --on-defect pause 2>&1", output) != 0);
  CHECK_THAT(output, Catch::Contains("--on-defect applies to --moonraker"));
  // Without --camera the camera comes from Moonraker's webcam database: the socket is named when it is not there.
  CHECK(layerscan::testing::run_command(layerscan + " serve --moonraker unix:/nonexistent.sock 2>&1", output) != 0);
  CHECK_THAT(output, Catch::Contains("cannot connect to /nonexistent.sock"));
}
