// The bridge's daemon side end to end: `layerscan serve` in host mode (no printer of its own, a camera), and a
// host that prints the bundled part itself on the virtual printer (real pty, MarlinClient) and runs the scan
// blocks the daemon hands out, the way the OctoPrint plugin does: fetch the block at the layer change, each
// step's moves, M400 + M114, capture at the reported position, the return to the print, scan_done; finish.
// The plugin's own test (integrations/octoprint-layerscan/tests) drives the same API from Python and printcore.
#include <catch2/catch.hpp>
#include <map>
#include <nlohmann/json.hpp>
#include <thread>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/config.h"
#include "layerscan/daemon/service.h"
#include "layerscan/printer/marlin_client.h"
#include "layerscan/printer/marlin_line.h"
#include "layerscan/sim/virtual_rig.h"
#include "temp_folder.h"
// After Eigen: <resolv.h>, which httplib includes, defines _res, an Eigen parameter name.
#include <httplib.h>

using namespace layerscan;
using namespace layerscan::daemon;
using namespace layerscan::sim;
using layerscan::testing::TempFolder;

namespace {

const std::filesystem::path kSource = LAYERSCAN_SOURCE_DIR;
const std::string kKey = "bridge-test-key-0123";

// The rig's camera, lent to the service (it sees the head wherever the host has moved it).
class LentCamera : public printer::Camera {
 public:
  explicit LentCamera(printer::Camera& inner) : inner_(inner) {}
  printer::Snapshot capture() override { return inner_.capture(); }
  std::string describe() const override { return inner_.describe(); }

 private:
  printer::Camera& inner_;
};

// A running service in host mode, the virtual printer, and an HTTP client.
struct BridgeRig {
  TempFolder work;
  ConfigNode profile = load_config(kSource / "configs/ender3-virtual.json");
  VirtualRig rig;
  std::atomic<bool> stop{false};
  std::unique_ptr<Service> service;
  std::thread serving;
  std::unique_ptr<httplib::Client> http;

  explicit BridgeRig(const std::string& defects = {}) : rig(profile, rig_options(defects)) {
    ServiceOptions options;
    options.data_folder = work / "data";
    options.http_port = 0;
    options.api_key = kKey;
    options.web_folder = kSource / "daemon/web";
    PrinterAccess access;  // no printer: the host prints
    access.open_camera = [this] { return std::make_unique<LentCamera>(rig.camera()); };
    access.description = "host mode";
    service = std::make_unique<Service>(options, profile, access);
    serving = std::thread([this] { service->run(stop); });
    http = std::make_unique<httplib::Client>("127.0.0.1", service->port());
    http->set_read_timeout(60, 0);
    http->set_default_headers({{"X-Api-Key", kKey}});
  }
  ~BridgeRig() {
    stop = true;
    serving.join();
  }
  static VirtualRigOptions rig_options(const std::string& defects) {
    VirtualRigOptions options;
    options.defects = sim::parse_print_defects(defects);
    options.speedup = 2000.0;
    return options;
  }

  void upload(const std::filesystem::path& file) {
    httplib::MultipartFormDataItems items{
        {"file", read_file(file), file.filename().string(), "application/octet-stream"}};
    const auto response = http->Post("/api/files/local", items);
    REQUIRE(response);
    REQUIRE(response->status == 201);
  }
  std::pair<int, nlohmann::json> post(const std::string& path, const nlohmann::json& body) {
    const auto response = http->Post(path, body.dump(), "application/json");
    REQUIRE(response);
    return {response->status, nlohmann::json::parse(response->body)};
  }
  std::pair<int, nlohmann::json> get(const std::string& path) {
    const auto response = http->Get(path);
    REQUIRE(response);
    return {response->status, nlohmann::json::parse(response->body)};
  }
};

// What the host saw along its print.
struct HostRun {
  int captures_refused = 0;
  std::map<int, std::string> actions;  // layer -> what scan_done told the host
  std::vector<std::string> sent;       // every command the host sent, in order
};

// The host: prints `gcode` line by line through its own link, with the daemon's scan blocks at their lines.
// `misplace_step`: the (layer, step) whose position it misreports once, to see a refused capture.
HostRun print_as_host(BridgeRig& bridge, const std::filesystem::path& gcode, const std::string& id,
                      const nlohmann::json& scans, std::pair<int, int> misplace_step = {-9, -9},
                      const std::function<void(int layer)>& before_scan = {}) {
  HostRun run;
  printer::MarlinClient::Options link;
  link.long_command_timeout = std::chrono::milliseconds(600000);
  printer::MarlinClient client(bridge.rig.port(), link);
  client.connect();
  std::map<std::size_t, int> scan_at;  // before_line -> layer
  for (const auto& scan : scans) scan_at[scan["before_line"].get<std::size_t>()] = scan["layer"].get<int>();
  const std::string text = read_file(gcode);
  std::vector<std::string> batch;
  const auto send = [&](const std::vector<std::string>& lines, bool synchronize) {
    printer::StreamCallbacks callbacks;
    callbacks.synchronize = synchronize;
    for (const auto& line : lines) run.sent.push_back(line);
    return client.stream(lines, callbacks);
  };
  const auto run_scan = [&](int layer) {
    if (before_scan) before_scan(layer);
    send(batch, false);
    batch.clear();
    const auto [status, block] = bridge.get("/api/layerscan/bridge/jobs/" + id + "/scans/" + std::to_string(layer));
    REQUIRE(status == 200);
    for (const auto& step : block["steps"]) {
      const printer::StreamResult result = send(step["commands"].get<std::vector<std::string>>(), true);
      REQUIRE(result.final_position);
      nlohmann::json report = {{"layer", layer},
                               {"step", step["snapshot"]["step"]},
                               {"x", result.final_position->x_mm},
                               {"y", result.final_position->y_mm},
                               {"z", result.final_position->z_mm}};
      if (misplace_step == std::pair<int, int>{layer, step["snapshot"]["step"].get<int>()}) report["x"] = 0.0;
      const auto [capture_status, captured] = bridge.post("/api/layerscan/bridge/jobs/" + id + "/capture", report);
      if (capture_status != 200) {
        ++run.captures_refused;
        CHECK(capture_status == 409);
        CHECK_FALSE(captured["captured"].get<bool>());
      }
    }
    send(block["finish"].get<std::vector<std::string>>(), false);
    const auto [done_status, done] = bridge.post("/api/layerscan/bridge/jobs/" + id + "/scan_done", {{"layer", layer}});
    REQUIRE(done_status == 200);
    run.actions[layer] = done["action"];
  };
  std::size_t number = 0;
  for (std::size_t start = 0; start <= text.size();) {
    std::size_t end = text.find('\n', start);
    if (end == std::string::npos) end = text.size();
    ++number;
    if (const auto scan = scan_at.find(number); scan != scan_at.end()) run_scan(scan->second);
    std::string line = printer::strip_gcode_comment(text.substr(start, end - start));
    if (!line.empty()) batch.push_back(std::move(line));
    start = end + 1;
  }
  if (const auto scan = scan_at.find(number + 1); scan != scan_at.end()) run_scan(scan->second);
  send(batch, true);
  return run;
}

}  // namespace

TEST_CASE("bridge: a host prints the part, runs the daemon's scan blocks, and the daemon reports every layer",
          "[bridge]") {
  BridgeRig bridge;
  bridge.upload(kSource / "daemon/demo/demo_step.gcode");
  bridge.upload(kSource / "daemon/demo/demo_step.stl");

  // Printing through the daemon is refused in host mode: it has no printer of its own.
  CHECK(bridge.post("/api/layerscan/jobs", {{"file", "demo_step.gcode"}}).first == 409);
  // Bad requests name what is wrong.
  CHECK(bridge.post("/api/layerscan/bridge/jobs", nlohmann::json::object()).first == 400);
  CHECK(bridge.post("/api/layerscan/bridge/jobs", {{"file", "missing.gcode"}}).first == 404);

  const auto [status, job] = bridge.post("/api/layerscan/bridge/jobs",
                                         {{"file", "demo_step.gcode"}, {"scan", "0,9,19"}, {"host", "test host"}});
  REQUIRE(status == 201);
  const std::string id = job["id"];
  CHECK(job["model"] == "demo_step.stl");
  CHECK(job["printed_by"] == "test host");
  const nlohmann::json scans = job["scans"];
  REQUIRE(scans.size() == 4);  // the reference and layers 0, 9, 19
  CHECK(scans[0]["layer"] == -1);
  CHECK(scans[0]["before_line"].get<int>() <= scans[1]["before_line"].get<int>());
  CHECK(bridge.get("/api/layerscan/bridge/jobs/" + id + "/scans/5").first == 404);  // not planned
  CHECK(bridge.post("/api/layerscan/bridge/jobs/" + id + "/capture", {{"layer", 9}, {"step", 0}}).first == 400);

  const HostRun run = print_as_host(bridge, kSource / "daemon/demo/demo_step.gcode", id, scans, {9, 3});
  CHECK(run.captures_refused == 1);  // the misreported position, and only it
  CHECK(run.actions ==
        std::map<int, std::string>{{-1, "continue"}, {0, "continue"}, {9, "continue"}, {19, "continue"}});

  const auto [finish_status, finished] =
      bridge.post("/api/layerscan/bridge/jobs/" + id + "/finish", {{"state", "finished"}});
  REQUIRE(finish_status == 200);
  CHECK(finished["state"] == "finished");
  CHECK_FALSE(finished["running"].get<bool>());
  const auto [report_status, report] = bridge.get("/api/layerscan/jobs/" + id);
  REQUIRE(report_status == 200);
  REQUIRE(report["layers"].size() == 3);
  for (const auto& layer : report["layers"]) {
    INFO(layer.dump());
    CHECK(layer["scanned"].get<bool>());
    CHECK(layer["coverage"].get<double>() > 0.5);
    CHECK(layer["defects"].empty());
  }
  CHECK(report["layers"][1]["frames_failed"] == 1);
  CHECK(std::filesystem::is_regular_file(bridge.work / "data/jobs" / id / "reference.json"));
  CHECK(std::filesystem::is_regular_file(bridge.work / "data/jobs" / id / "report.html"));
  // The job has ended: further calls say so.
  CHECK(bridge.post("/api/layerscan/bridge/jobs/" + id + "/scan_done", {{"layer", 9}}).first == 409);
}

TEST_CASE("bridge: a defect is found in the host's print, and pause/cancel reach the host at its next scan",
          "[bridge]") {
  BridgeRig bridge("skip:z=2.35-3.05,box=100/106/104/110");
  bridge.upload(kSource / "daemon/demo/demo_step.gcode");
  bridge.upload(kSource / "daemon/demo/demo_step.stl");
  const auto [status, job] =
      bridge.post("/api/layerscan/bridge/jobs", {{"file", "demo_step.gcode"}, {"scan", "4,8,12,16"}});
  REQUIRE(status == 201);
  const std::string id = job["id"];
  // The user pauses in layerscan's page before the host's scan of layer 12, and cancels before the last one.
  const HostRun run =
      print_as_host(bridge, kSource / "daemon/demo/demo_step.gcode", id, job["scans"], {-9, -9}, [&](int layer) {
        if (layer == 12) CHECK(bridge.post("/api/layerscan/job/pause", nlohmann::json::object()).first == 200);
        if (layer == 16) CHECK(bridge.post("/api/layerscan/job/cancel", nlohmann::json::object()).first == 200);
      });
  CHECK(run.actions.at(8) == "continue");  // a defect, but on_defect is continue
  CHECK(run.actions.at(12) == "pause");
  CHECK(run.actions.at(16) == "stop");
  const auto [finish_status, finished] =
      bridge.post("/api/layerscan/bridge/jobs/" + id + "/finish", {{"state", "cancelled"}});
  REQUIRE(finish_status == 200);
  CHECK(finished["state"] == "stopped");
  const auto [report_status, report] = bridge.get("/api/layerscan/jobs/" + id);
  REQUIRE(report_status == 200);
  int missing = 0;
  for (const auto& layer : report["layers"]) {
    for (const auto& defect : layer["defects"]) missing += defect["type"] == "missing_material";
  }
  CHECK(missing >= 1);
}
