// MoonrakerAgent (moonraker_agent.h): follows a Klipper printer through Moonraker and runs the scans of its
// prints in hold mode, as a host of this service's bridge API (like the OctoPrint plugin).
#include "layerscan/daemon/moonraker_agent.h"

#include <spdlog/spdlog.h>

#include <condition_variable>
#include <deque>
#include <filesystem>
#include <map>
#include <mutex>
#include <optional>
#include <regex>
#include <sstream>
#include <thread>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/text.h"
#include "layerscan/common/version.h"
#include "layerscan/gcode/klipper_blocks.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/printer/moonraker_client.h"
// After the layerscan headers (Eigen): <resolv.h>, which httplib includes, defines _res.
#include <httplib.h>

namespace layerscan::daemon {
namespace fs = std::filesystem;
using nlohmann::json;

std::vector<std::int64_t> line_offsets(const std::string& text) {
  std::vector<std::int64_t> offsets{0};
  for (std::size_t i = 0; i < text.size(); ++i) {
    if (text[i] == '\n' && i + 1 < text.size()) offsets.push_back(static_cast<std::int64_t>(i + 1));
  }
  return offsets;
}

namespace {

// G0-G3 with an X or Y word and an E word: a move that lays plastic (the layer has begun).
bool is_extruding_move(const std::string& text) {
  gcode::Line line;
  gcode::parse_line(text, line);
  const bool move = line.is('G', 0) || line.is('G', 1) || line.is('G', 2) || line.is('G', 3);
  return move && (line.has('X') || line.has('Y')) && line.has('E');
}

// A path segment: everything but unreserved characters (RFC 3986) as %XX.
std::string percent_encoded(const std::string& text) {
  std::string out;
  for (const unsigned char c : text) {
    if (std::isalnum(c) || c == '-' || c == '.' || c == '_' || c == '~') {
      out += static_cast<char>(c);
    } else {
      char escaped[4];
      std::snprintf(escaped, sizeof escaped, "%%%02X", c);
      out += escaped;
    }
  }
  return out;
}

}  // namespace

std::vector<HoldWindow> hold_windows(const std::string& text, const json& scans) {
  const std::vector<std::int64_t> offsets = line_offsets(text);
  std::vector<std::string> lines;
  {
    std::istringstream in(text);
    for (std::string line; std::getline(in, line);) lines.push_back(line);
  }
  std::vector<HoldWindow> windows;
  for (const json& scan : scans) {
    HoldWindow window;
    window.layer = scan.at("layer").get<int>();
    window.before_line = scan.at("before_line").get<std::size_t>();
    if (window.before_line < 1 || window.before_line > offsets.size()) {
      throw ConfigError("the scan of layer " + std::to_string(window.layer) + " goes before line " +
                        std::to_string(window.before_line) + ", beyond the file's " + std::to_string(offsets.size()) +
                        " lines");
    }
    window.from_byte = offsets[window.before_line - 1];
    window.until_byte = static_cast<std::int64_t>(text.size());
    for (std::size_t line = window.before_line; line <= lines.size(); ++line) {
      if (is_extruding_move(lines[line - 1])) {
        window.until_byte = offsets[line - 1];
        break;
      }
    }
    windows.push_back(window);
  }
  std::sort(windows.begin(), windows.end(),
            [](const HoldWindow& a, const HoldWindow& b) { return a.from_byte < b.from_byte; });
  return windows;
}

std::optional<std::pair<std::string, json>> parse_respond_call(const std::string& line) {
  static const std::string kPrefix = "layerscan_call ";
  if (line.rfind(kPrefix, 0) != 0) return std::nullopt;
  std::istringstream words(line.substr(kPrefix.size()));
  std::string method;
  if (!(words >> method)) return std::nullopt;
  json params = json::object();
  for (std::string word; words >> word;) {
    const std::size_t equals = word.find('=');
    if (equals == std::string::npos || equals == 0) continue;
    const std::string key = word.substr(0, equals), value = word.substr(equals + 1);
    char* end = nullptr;
    const long long integer = std::strtoll(value.c_str(), &end, 10);
    if (!value.empty() && *end == '\0') {
      params[key] = integer;
      continue;
    }
    const double number = std::strtod(value.c_str(), &end);
    if (!value.empty() && *end == '\0') {
      params[key] = number;
    } else {
      params[key] = value;
    }
  }
  return std::make_pair(method, params);
}

std::vector<std::string> hold_step_commands(const std::vector<std::string>& commands) {
  std::vector<std::string> kept;
  gcode::Line line;
  for (const std::string& command : commands) {
    gcode::parse_line(command, line);
    if (line.kind == gcode::LineKind::kEmpty || line.is('M', 82) || line.is('M', 83)) continue;
    const bool move = line.is('G', 0) || line.is('G', 1);
    const bool axes = line.has('X') || line.has('Y') || line.has('Z');
    if (move && line.has('E') && !axes) continue;  // the planner's retract or un-retract: the macros own those
    kept.push_back(command);
  }
  return kept;
}

// ---------------------------------------------------------------------------------------------------------------

struct MoonrakerAgent::Impl {
  struct Event {
    std::string method;  // a Moonraker notification, or "closed"
    json params;
  };
  // The print Klipper is running, as this agent follows it.
  struct Print {
    std::string filename;
    std::int64_t file_size = -1;
    std::string job_id;  // empty: not scanned (joined mid-print, or the job could not start)
    std::vector<HoldWindow> windows;
    std::size_t next = 0;         // the first window not yet met
    bool injected = false;        // the file carries its blocks (inject --klipper): no holds, the macros call
    std::map<int, json> offsets;  // injected: each begun block's coordinate_offset_mm
  };

  MoonrakerAgentOptions options;
  std::mutex mutex;
  std::condition_variable ready;
  std::deque<Event> events;
  std::mutex client_mutex;  // client's lifetime against interrupt()
  std::unique_ptr<printer::MoonrakerClient> client;
  json status = json::object();
  std::string print_state;
  std::optional<Print> print;
  double watchdog_s = 60.0;
  std::string host_name = "Klipper";
  bool respond_calls = false;  // the macros call by RESPOND lines (Moonraker before v0.9, or asked for)

  explicit Impl(MoonrakerAgentOptions agent_options) : options(std::move(agent_options)) {}

  void push(std::string method, json params) {
    {
      std::lock_guard lock(mutex);
      events.push_back({std::move(method), std::move(params)});
    }
    ready.notify_one();
  }

  std::optional<Event> pop(std::chrono::milliseconds timeout) {
    std::unique_lock lock(mutex);
    ready.wait_for(lock, timeout, [&] { return !events.empty(); });
    if (events.empty()) return std::nullopt;
    Event event = std::move(events.front());
    events.pop_front();
    return event;
  }

  // --- Moonraker ---------------------------------------------------------------------------------------------

  json call(const std::string& method, const json& params = json::object(), double timeout_s = 30.0) {
    return client->call(method, params, std::chrono::milliseconds(static_cast<long long>(timeout_s * 1000)));
  }

  void script(const std::string& gcode, double timeout_s = 60.0) {
    call("printer.gcode.script", {{"script", gcode}}, timeout_s);
  }

  void set_variable(const std::string& name, const std::string& value) {
    script("SET_GCODE_VARIABLE MACRO=_LAYERSCAN VARIABLE=" + name + " VALUE=" + value);
  }

  // The macros' state: which print was planned and from which byte the next layer change holds.
  void tell_macros(std::int64_t file_size, std::int64_t next_hold) {
    set_variable("next_hold", std::to_string(next_hold));
    set_variable("file_size", std::to_string(file_size));
  }

  void connect() {
    auto connected = std::make_unique<printer::MoonrakerClient>(
        options.address, [this](const std::string& method, const json& params) { push(method, params); },
        [this](const std::string& why) { push("closed", why); });
    {
      std::lock_guard lock(client_mutex);
      client = std::move(connected);
    }
    call("server.connection.identify", {{"client_name", "layerscan"},
                                        {"version", kVersion},
                                        {"type", "agent"},
                                        {"url", "https://github.com/layerscan/layerscan"}});
    respond_calls = options.calls == "respond";
    for (const char* method : {"layerscan_hold", "layerscan_block", "layerscan_capture", "layerscan_block_done"}) {
      if (respond_calls) break;
      try {
        call("connection.register_remote_method", {{"method_name", method}});
      } catch (const printer::MoonrakerError& error) {
        if (options.calls == "remote" || error.code() != -32601) throw;  // -32601: Moonraker before v0.9
        spdlog::warn("moonraker: no agent remote methods ({}): the macros call by RESPOND lines", error.what());
        respond_calls = true;
      }
    }
    spdlog::info("moonraker {}: connected as agent \"layerscan\", {}", options.address,
                 respond_calls ? "macros call by RESPOND lines" : "remote methods registered");
    const json info = call("server.info");
    if (info.value("klippy_state", "") == "ready") {
      setup_klippy();
    } else {
      spdlog::info("moonraker: Klipper is {} ({}); waiting for it to be ready", info.value("klippy_state", "?"),
                   info.value("klippy_connected", false) ? "connected" : "not connected");
    }
  }

  // Klipper is ready (at connect or after a restart, which resets the macros' variables).
  void setup_klippy() {
    const json objects = call("printer.objects.list").value("objects", json::array());
    const auto has = [&](const char* name) { return std::find(objects.begin(), objects.end(), name) != objects.end(); };
    for (const char* needed :
         {"gcode_macro _LAYERSCAN", "gcode_macro LAYERSCAN_LAYER", "virtual_sdcard", "pause_resume"}) {
      if (!has(needed)) {
        throw printer::MoonrakerError(std::string("Klipper has no [") + needed +
                                      "]: add [include layerscan.cfg] (and [pause_resume], [virtual_sdcard]) to "
                                      "printer.cfg (integrations/klipper/README.md)");
      }
    }
    const json info = call("printer.info");
    host_name = "Klipper " + info.value("software_version", std::string("?"));
    const json subscribed = call("printer.objects.subscribe",
                                 {{"objects",
                                   {{"print_stats", {"state", "filename", "message"}},
                                    {"virtual_sdcard", {"file_path", "file_size", "file_position", "is_active"}},
                                    {"gcode_macro _LAYERSCAN", nullptr}}}});
    status = subscribed.value("status", json::object());
    watchdog_s = status["gcode_macro _LAYERSCAN"].value("watchdog_s", 60.0);
    print_state = status["print_stats"].value("state", "");
    const bool running = print_state == "printing" || print_state == "paused";
    const std::int64_t size = status["virtual_sdcard"].value("file_size", std::int64_t{-1});
    if (print && !print->job_id.empty()) {  // followed before the link broke
      if (running && size == print->file_size) {
        spdlog::info("moonraker: still following {} (job {})", print->filename, print->job_id);
        tell_macros(print->file_size, next_hold());
        set_variable("respond_calls", respond_calls ? "True" : "False");
        set_variable("armed", "True");
        return;
      }
      end_print(print_state);
    }
    if (running) {
      Print joined;
      joined.filename = status["print_stats"].value("filename", "");
      joined.file_size = size;
      print = joined;
      spdlog::warn("moonraker: {} is already printing: it is not scanned (no reference scan); the next print is",
                   joined.filename);
      tell_macros(joined.file_size, -1);
    } else {
      print.reset();
      tell_macros(-1, -1);
    }
    set_variable("respond_calls", respond_calls ? "True" : "False");
    set_variable("armed", "True");
    spdlog::info("moonraker: {} ready, layerscan.cfg armed (watchdog {:.0f} s)", host_name, watchdog_s);
  }

  // --- this service's bridge ---------------------------------------------------------------------------------

  httplib::Client service_client(double timeout_s) const {
    httplib::Client http(options.service_url);
    http.set_connection_timeout(5);
    http.set_read_timeout(static_cast<time_t>(timeout_s));
    http.set_write_timeout(static_cast<time_t>(timeout_s));
    http.set_default_headers({{"X-Api-Key", options.api_key}});
    return http;
  }

  static json answer_json(const httplib::Result& result, const std::string& what, bool strict = true) {
    if (!result) throw Error(what + ": the service did not answer (" + httplib::to_string(result.error()) + ")");
    json body = json::parse(result->body, nullptr, false);
    if (strict && (result->status < 200 || result->status >= 300)) {
      const std::string message = body.is_object() && body.contains("error") ? body["error"].dump() : result->body;
      throw Error(what + ": " + std::to_string(result->status) + " " + message);
    }
    if (body.is_discarded()) body = json::object();
    return body;
  }

  json post(const std::string& path, const json& body, double timeout_s = 60.0) {
    httplib::Client http = service_client(timeout_s);
    return answer_json(http.Post(path, body.dump(), "application/json"), "POST " + path);
  }

  json post_lenient(const std::string& path, const json& body) {
    httplib::Client http = service_client(60.0);
    return answer_json(http.Post(path, body.dump(), "application/json"), "POST " + path, false);
  }

  void upload(const std::string& name, const std::string& content, const std::string& type) {
    httplib::Client http = service_client(120.0);
    httplib::MultipartFormDataItems items = {{"file", content, name, type}};
    answer_json(http.Post("/api/files/local", items), "upload " + name);
  }

  // --- prints ------------------------------------------------------------------------------------------------

  void start_print() {
    const json& sd = status["virtual_sdcard"];
    Print started;
    started.filename = status["print_stats"].value("filename", "");
    started.file_size = sd.value("file_size", std::int64_t{-1});
    print = started;
    try {
      set_variable("armed", "True");  // again: a watchdog that fired in the last print turned scans off
      const fs::path path = sd.value("file_path", "");
      if (path.empty()) throw Error("virtual_sdcard reports no file_path");
      const std::string printed = read_file(path);
      const std::optional<std::string> original = gcode::strip_klipper_blocks(printed);
      print->injected = original.has_value();
      const std::string& text = original ? *original : printed;
      const std::string name = path.filename().string();
      upload(name, text, "text/x.gcode");
      json job = {{"file", name}, {"host", host_name + " (Moonraker agent)"}};
      const fs::path model = fs::path(path).replace_extension(".stl");
      if (fs::exists(model)) {
        upload(model.filename().string(), read_file(model), "model/stl");
        job["model"] = model.filename().string();
      } else {  // an STL of that name uploaded for an earlier print is not this print's model
        httplib::Client http = service_client(30.0);
        http.Delete("/api/files/local/" + percent_encoded(model.filename().string()));
      }
      if (!options.scan.empty()) job["scan"] = options.scan;
      if (!options.on_defect.empty()) job["on_defect"] = options.on_defect;
      const json created = post("/api/layerscan/bridge/jobs", job);
      if (print->injected) {
        check_injected_blocks(printed, created.at("scans"));
      } else {
        print->windows = hold_windows(text, created.at("scans"));
      }
      print->job_id = created.at("id").get<std::string>();
      spdlog::info("moonraker: {} started: job {}, {} scans planned{}{}", started.filename, print->job_id,
                   created.at("scans").size(),
                   job.contains("model") ? ", model " + job["model"].get<std::string>() : "",
                   print->injected ? " (injected: the file runs its own blocks)" : " (hold mode)");
    } catch (const std::exception& error) {
      spdlog::warn("moonraker: {} is printed without scans: {}", started.filename, error.what());
      print->job_id.clear();
      print->windows.clear();
    }
    tell_macros(print->file_size, next_hold());
  }

  // An injected file's blocks against the job's plan (the same planner; another profile or schedule differs):
  // the frames of a block the job did not plan would be refused one by one, so say it once, now.
  static void check_injected_blocks(const std::string& printed, const json& scans) {
    std::map<int, int> in_file;
    static const std::regex snap(R"(^_LAYERSCAN_SNAP LAYER=(-?\d+) STEP=\d+)");
    std::istringstream in(printed);
    for (std::string line; std::getline(in, line);) {
      std::smatch match;
      if (std::regex_search(line, match, snap)) ++in_file[std::stoi(match[1])];
    }
    std::map<int, int> planned;
    for (const json& scan : scans) planned[scan.at("layer").get<int>()] = scan.at("steps").get<int>();
    if (in_file != planned) {
      spdlog::warn(
          "moonraker: the file's blocks ({} blocks, {} frames) are not what this service plans for it ({} "
          "blocks): inject it with the profile and --scan of `serve` (frames off the plan are refused)",
          in_file.size(),
          [&] {
            int n = 0;
            for (auto& [l, c] : in_file) n += c;
            return n;
          }(),
          planned.size());
    }
  }

  std::int64_t next_hold() const {
    if (!print || print->job_id.empty() || print->injected || print->next >= print->windows.size()) return -1;
    return print->windows[print->next].from_byte;
  }

  void end_print(const std::string& state) {
    if (print && !print->job_id.empty()) {
      const std::string outcome = state == "complete" ? "finished" : state == "error" ? "failed" : "cancelled";
      try {
        json done = post("/api/layerscan/bridge/jobs/" + print->job_id + "/finish",
                         {{"state", outcome}, {"message", status["print_stats"].value("message", "")}}, 180.0);
        spdlog::info("moonraker: {} {} in Klipper: job {} {}, {} defects", print->filename, state, print->job_id,
                     done.value("state", "?"), done.value("defect_count", 0));
      } catch (const std::exception& error) {
        spdlog::warn("moonraker: finishing job {}: {}", print->job_id, error.what());
      }
    }
    print.reset();
    try {
      tell_macros(-1, -1);
      // A print cancelled during a hold ends held: the next print must not inherit it or its watchdog.
      script(
          "UPDATE_DELAYED_GCODE ID=layerscan_watchdog DURATION=0\nSET_GCODE_VARIABLE MACRO=_LAYERSCAN VARIABLE=holding "
          "VALUE=False");
    } catch (const std::exception& error) {
      spdlog::warn("moonraker: {}", error.what());
    }
  }

  void on_status(const json& changes) {
    for (const auto& [object, fields] : changes.items()) {
      if (fields.is_object()) status[object].update(fields);
    }
    const std::string now = status["print_stats"].value("state", "");
    const bool was_running = print_state == "printing" || print_state == "paused";
    const bool running = now == "printing" || now == "paused";
    print_state = now;
    if (was_running && !running) end_print(now);
    if (!was_running && running) start_print();
  }

  // --- holds -------------------------------------------------------------------------------------------------

  void on_hold(const json& params) {
    const std::int64_t position = params.value("file_position", std::int64_t{-1});
    const std::int64_t size = params.value("file_size", std::int64_t{-1});
    if (!print || print->file_size != size) {  // the call overtook the status update of a new print
      const json current =
          call("printer.objects.query", {{"objects", {{"print_stats", nullptr}, {"virtual_sdcard", nullptr}}}});
      on_status(current.value("status", json::object()));
    }
    std::string action = "continue";
    if (print && !print->job_id.empty() && print->file_size == size) action = run_due_scans(position);
    release(action);
  }

  // The scans due at file position `position`: the last window begun runs, earlier ones were missed.
  std::string run_due_scans(std::int64_t position) {
    std::optional<std::size_t> due;
    while (print->next < print->windows.size() && print->windows[print->next].from_byte <= position) {
      if (due) {
        spdlog::warn("moonraker: the scan of layer {} was missed: no layer-change call between lines {} and {}",
                     print->windows[*due].layer, print->windows[*due].before_line,
                     print->windows[print->next].before_line);
      }
      due = print->next++;
    }
    if (!due) return "continue";
    const HoldWindow& window = print->windows[*due];
    if (position >= window.until_byte) {
      spdlog::warn(
          "moonraker: the scan of layer {} is skipped: the layer-change call came after the next layer "
          "began (byte {} of line {}'s window {}-{}); put LAYERSCAN_LAYER in the layer-change G-code",
          window.layer, position, window.before_line, window.from_byte, window.until_byte);
      return "continue";
    }
    return run_block(window);
  }

  std::string run_block(const HoldWindow& window) {
    const std::string base = "/api/layerscan/bridge/jobs/" + print->job_id;
    httplib::Client http = service_client(60.0);
    const json block = answer_json(http.Get(base + "/scans/" + std::to_string(window.layer)),
                                   "scan block " + std::to_string(window.layer));
    const json offset = block.value("coordinate_offset_mm", json::array({0.0, 0.0, 0.0}));
    const std::string feed = "_LAYERSCAN_IN_HOLD";  // an error once the watchdog resumed; else feeds it
    int captured = 0, refused = 0;
    try {
      bool first = true;
      for (const json& step : block.at("steps")) {
        std::string gcode = feed;
        // Up to the scan's height before anything else: the planner may count on a height the print had (its
        // reference scan starts where the start G-code left the head), and the hold has changed it.
        if (std::exchange(first, false))
          gcode += "\nG90\nG1 Z" + format_number(step.at("snapshot").at("z").get<double>(), 3) + " F600";
        for (const std::string& command : hold_step_commands(step.at("commands").get<std::vector<std::string>>())) {
          gcode += "\n" + command;
        }
        script(gcode + "\nM400", options.script_timeout_s);
        const json position = call("printer.objects.query", {{"objects", {{"toolhead", {"position"}}}}})
                                  .at("status")
                                  .at("toolhead")
                                  .at("position");
        const json& snapshot = step.at("snapshot");
        const json capture =
            post_lenient(base + "/capture", {{"layer", window.layer},
                                             {"step", snapshot.at("step")},
                                             {"x", position[0].get<double>() - offset[0].get<double>()},
                                             {"y", position[1].get<double>() - offset[1].get<double>()},
                                             {"z", position[2].get<double>() - offset[2].get<double>()}});
        if (capture.value("captured", false)) {
          ++captured;
        } else {
          ++refused;
          spdlog::warn("moonraker: layer {} step {}: {}", window.layer, snapshot.at("step").dump(),
                       capture.value("error", capture.dump()));
        }
      }
    } catch (const printer::MoonrakerError& error) {
      spdlog::warn("moonraker: the scan of layer {} broke off: {}", window.layer, error.what());
    }
    const json done = post_lenient(base + "/scan_done", {{"layer", window.layer}});
    spdlog::info("moonraker: layer {} scanned: {} frames, {} refused; {}", window.layer, captured, refused,
                 done.value("action", "continue"));
    return done.value("action", "continue");
  }

  // Injected mode: the file's own blocks call as they run; the print never waits for these answers.
  void on_injected(const std::string& method, const json& params) {
    if (!print || print->job_id.empty() || !print->injected) return;
    const int layer = params.value("layer", -2);
    const std::string base = "/api/layerscan/bridge/jobs/" + print->job_id;
    if (method == "layerscan_block") {
      httplib::Client http = service_client(60.0);
      const json block =
          answer_json(http.Get(base + "/scans/" + std::to_string(layer)), "scan block " + std::to_string(layer));
      print->offsets[layer] = block.value("coordinate_offset_mm", json::array({0.0, 0.0, 0.0}));
    } else if (method == "layerscan_capture") {
      const json offset = print->offsets.count(layer) ? print->offsets[layer] : json::array({0.0, 0.0, 0.0});
      const json capture = post_lenient(base + "/capture", {{"layer", layer},
                                                            {"step", params.value("step", -1)},
                                                            {"x", params.value("x", 0.0) - offset[0].get<double>()},
                                                            {"y", params.value("y", 0.0) - offset[1].get<double>()},
                                                            {"z", params.value("z", 0.0) - offset[2].get<double>()}});
      if (!capture.value("captured", false)) {
        spdlog::warn("moonraker: layer {} step {}: {}", layer, params.value("step", -1),
                     capture.value("error", capture.dump()));
      }
    } else {
      const json done = post_lenient(base + "/scan_done", {{"layer", layer}});
      const std::string action = done.value("action", "continue");
      spdlog::info("moonraker: layer {} scanned (injected); {}", layer, action);
      if (action == "pause") script("PAUSE");
      if (action == "stop") script("CANCEL_PRINT");
    }
  }

  // Back to the print (the next hold's offset first, so that the print never meets a stale one).
  void release(const std::string& action) {
    try {
      if (print) tell_macros(print->file_size, next_hold());
      std::string gcode = "_LAYERSCAN_RESUME";
      if (action == "pause") gcode += "\nPAUSE";
      if (action == "stop") gcode += "\nCANCEL_PRINT";
      script(gcode, options.script_timeout_s);
    } catch (const printer::MoonrakerError& error) {
      spdlog::warn("moonraker: releasing the hold: {} (the watchdog resumes the print)", error.what());
    }
  }

  // --- the loop ----------------------------------------------------------------------------------------------

  // Handles events until the link closes or `stop` is raised.
  void follow(const std::atomic<bool>& stop) {
    while (!stop) {
      std::optional<Event> event = pop(std::chrono::milliseconds(200));
      if (!event) continue;
      if (event->method == "closed")
        throw printer::MoonrakerError("Moonraker closed the link: " + event->params.dump());
      try {
        handle(*event);
      } catch (const std::exception& error) {
        if (!client->connected()) throw;  // the link is gone: reconnect
        spdlog::warn("moonraker: {}: {}", event->method, error.what());
      }
    }
    try {
      set_variable("armed", "False");
    } catch (const std::exception&) {
    }
  }

  void handle(const Event& event) {
    if (event.method == "notify_status_update" && event.params.is_array() && !event.params.empty()) {
      on_status(event.params[0]);
    } else if (event.method == "notify_gcode_response" && event.params.is_array() && !event.params.empty() &&
               event.params[0].is_string()) {
      if (auto respond_call = parse_respond_call(event.params[0].get<std::string>())) {
        handle({respond_call->first, respond_call->second});
      }
    } else if (event.method == "layerscan_hold") {
      on_hold(event.params.is_object() ? event.params : json::object());
    } else if (event.method == "layerscan_block" || event.method == "layerscan_capture" ||
               event.method == "layerscan_block_done") {
      on_injected(event.method, event.params.is_object() ? event.params : json::object());
    } else if (event.method == "notify_klippy_ready") {
      setup_klippy();
    } else if (event.method == "notify_klippy_shutdown" || event.method == "notify_klippy_disconnected") {
      spdlog::warn("moonraker: Klipper {}", event.method.substr(13));
      if (print && !print->job_id.empty()) end_print("error");
      print_state.clear();
    }
  }
};

MoonrakerAgent::MoonrakerAgent(MoonrakerAgentOptions options) : impl_(std::make_unique<Impl>(std::move(options))) {}
MoonrakerAgent::~MoonrakerAgent() = default;

void MoonrakerAgent::run(const std::atomic<bool>& stop) {
  std::string last_problem;
  while (!stop) {
    try {
      impl_->connect();
      last_problem.clear();
      impl_->follow(stop);
    } catch (const std::exception& error) {
      if (error.what() != last_problem)
        spdlog::warn("moonraker: {} (retrying every {:.0f} s)", error.what(), impl_->options.reconnect_s);
      last_problem = error.what();
    }
    {
      std::lock_guard lock(impl_->client_mutex);
      impl_->client.reset();
    }
    {
      std::lock_guard lock(impl_->mutex);
      impl_->events.clear();
    }
    for (double waited = 0; !stop && waited < impl_->options.reconnect_s; waited += 0.1) {
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
    }
  }
}

void MoonrakerAgent::interrupt() {
  std::lock_guard lock(impl_->client_mutex);
  if (impl_->client) impl_->client->close();
}

}  // namespace layerscan::daemon
