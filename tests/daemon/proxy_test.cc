// The proxy engine between a host and the virtual printer, over real ptys: this test plays the host as printcore
// does (numbered, checksummed lines, one in flight, waiting for each ok), and checks the printer's side.
#include "layerscan/daemon/proxy.h"

#include <catch2/catch.hpp>

#include <atomic>
#include <chrono>
#include <fstream>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <thread>

#include "layerscan/common/atomic_file.h"
#include "layerscan/sim/virtual_rig.h"
#include "temp_folder.h"

using namespace layerscan;
using namespace layerscan::daemon;

namespace {

// The file's commands as a host sends them: comments stripped, trimmed, blank lines skipped.
std::vector<std::string> host_commands(const std::filesystem::path& file) {
  std::vector<std::string> commands;
  std::istringstream lines(read_file(file));
  for (std::string line; std::getline(lines, line);) {
    line = line.substr(0, line.find(';'));
    const auto first = line.find_first_not_of(" \t\r");
    if (first == std::string::npos) continue;
    commands.push_back(line.substr(first, line.find_last_not_of(" \t\r") - first + 1));
  }
  return commands;
}

std::string numbered(long long number, const std::string& command) {
  std::string line = "N" + std::to_string(number) + " " + command;
  int checksum = 0;
  for (const char c : line) checksum ^= static_cast<unsigned char>(c);
  return line + "*" + std::to_string(checksum) + "\n";
}

// One host: sends a line and reads until its "ok", answering a Resend by sending the line again.
class Host {
 public:
  explicit Host(std::unique_ptr<printer::SerialPort> port) : port_(std::move(port)) {}

  void send(long long number, const std::string& command) {
    const std::string line = numbered(number, command);
    port_->write(line);
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(60);
    while (std::chrono::steady_clock::now() < deadline) {
      const std::string reply = next_line();
      replies_.push_back(reply);
      if (reply.rfind("Resend:", 0) == 0) resend_ = true;
      if (reply.rfind("ok", 0) == 0) {
        if (!resend_) return;
        resend_ = false;
        port_->write(line);
      }
    }
    FAIL("no ok for " << command);
  }
  const std::vector<std::string>& replies() const { return replies_; }

 private:
  std::string next_line() {
    for (;;) {
      if (const auto end = buffer_.find('\n'); end != std::string::npos) {
        std::string line = buffer_.substr(0, end);
        buffer_.erase(0, end + 1);
        if (!line.empty() && line.back() == '\r') line.pop_back();
        return line;
      }
      buffer_ += port_->read(4096, std::chrono::milliseconds(100));
    }
  }

  std::unique_ptr<printer::SerialPort> port_;
  std::string buffer_;
  std::vector<std::string> replies_;
  bool resend_ = false;
};

std::vector<nlohmann::json> read_jsonl(const std::filesystem::path& file) {
  std::vector<nlohmann::json> entries;
  std::istringstream lines(read_file(file));
  for (std::string line; std::getline(lines, line);) {
    if (!line.empty()) entries.push_back(nlohmann::json::parse(line));
  }
  return entries;
}

}  // namespace

TEST_CASE("proxy: a host's print reaches the printer whole and in order, with scan blocks at layer changes",
          "[proxy]") {
  testing::TempFolder work;
  const ConfigNode profile = load_config(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "configs/ender3-virtual.json");
  sim::VirtualRigOptions rig_options;
  rig_options.speedup = 2000;
  rig_options.executed_log = work / "executed.jsonl";
  sim::VirtualRig rig(profile, rig_options);

  printer::Pty host_pty;
  const std::unique_ptr<printer::SerialPort> host_end = host_pty.master_port();
  std::atomic<bool> stop{false};
  ProxyOptions options;
  options.out = work / "scans";
  options.scan = "10";
  options.fast_link = true;
  Proxy proxy(options, profile, rig.port(), rig.camera(), *host_end, stop);
  proxy.connect();
  std::thread serving([&] { proxy.run(); });

  const std::vector<std::string> file =
      host_commands(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "daemon/demo/demo_step.gcode");
  REQUIRE(file.size() > 1000);
  {
    Host host(host_pty.open_slave_port());
    host.send(0, "M110 N0");
    for (std::size_t i = 0; i < file.size(); ++i) host.send(static_cast<long long>(i) + 1, file[i]);
    host.send(static_cast<long long>(file.size()) + 1, "M400");  // printcore's end: the printer has finished
  }
  stop = true;
  serving.join();
  proxy.write_records();
  INFO(proxy.summary());

  // Every host command went on once, in order; the proxy's own lines are scan blocks and its syncs.
  const std::vector<nlohmann::json> forwarded = read_jsonl(work / "scans/forwarded.jsonl");
  std::vector<std::string> from_host;
  std::size_t scan_lines = 0;
  for (const nlohmann::json& entry : forwarded) {
    CHECK(entry["acknowledged"].get<bool>());
    if (entry["source"] == "host") from_host.push_back(entry["command"]);
    if (entry["source"] == "scan") ++scan_lines;
  }
  std::vector<std::string> expected = file;
  expected.push_back("M400");
  CHECK(from_host == expected);
  CHECK(scan_lines > 0);

  // The printer executed exactly what was forwarded, in that order (its log: one line per command started), as
  // tests/printer/proxy_interop.py checks with printcore.
  std::vector<std::string> executed;
  for (int attempt = 0; attempt < 50; ++attempt) {
    executed.clear();
    // The link's own M110 (line numbering) is not a forwarded command.
    for (const nlohmann::json& entry : read_jsonl(work / "executed.jsonl")) {
      if (entry["command"].get<std::string>().rfind("M110", 0) != 0) executed.push_back(entry["command"]);
    }
    if (executed.size() >= forwarded.size()) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  std::vector<std::string> sent;
  for (const nlohmann::json& entry : forwarded) sent.push_back(entry["command"]);
  std::size_t same = 0;
  while (same < executed.size() && same < sent.size() && executed[same] == sent[same]) ++same;
  INFO("executed " << executed.size() << ", forwarded " << sent.size() << "; they part at " << same << ": executed \""
                   << (same < executed.size() ? executed[same] : "(end)") << "\", forwarded \""
                   << (same < sent.size() ? sent[same] : "(end)") << "\"");
  CHECK(same == sent.size());
  CHECK(executed.size() == sent.size());

  // Layers 0, 10 and the last were scanned (every 10th, and the finished part), every snapshot at its position.
  const nlohmann::json scans = nlohmann::json::parse(read_file(work / "scans/scans.json"));
  std::set<int> layers;
  for (const nlohmann::json& snapshot : scans["snapshots"]) {
    INFO(snapshot.dump());
    CHECK_FALSE(snapshot.contains("problem"));
    CHECK(std::filesystem::is_regular_file(work / "scans" / snapshot["image"].get<std::string>()));
    layers.insert(snapshot["layer"].get<int>());
  }
  CHECK(layers.count(0) == 1);
  CHECK(layers.count(10) == 1);
  CHECK(layers.size() >= 3);
}
