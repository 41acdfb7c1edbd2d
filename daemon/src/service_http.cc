// The service's HTTP side: authentication, the routes of layerscan's own API, the OctoPrint-compatible subset,
// the event stream and the web page. Every error is JSON {"error": "..."} with a status code that means it.
#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <map>
#include <random>
#include <string_view>
#include <utility>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/version.h"
#include "service_impl.h"
// After service_impl.h, which orders httplib after Eigen.
#include "connection_threads.h"
#include "upload_receiver.h"

namespace layerscan::daemon {
namespace {

namespace fs = std::filesystem;
using httplib::Request;
using httplib::Response;

constexpr const char* kOctoPrintVersion = "1.10.0";
constexpr std::size_t kMaxFormFieldBytes = 4096;
constexpr std::size_t kMultipartOverheadBytes = 64 * 1024;  // part headers and the small fields around the file

void reply(Response& response, int status, const nlohmann::json& body) {
  response.status = status;
  response.set_header("Cache-Control", "no-store");
  response.set_content(body.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace), "application/json");
}

void reply_error(Response& response, int status, const std::string& message) {
  reply(response, status, {{"error", message}});
}

std::string status_text(int status) {
  switch (status) {
    case 400:
      return "bad request";
    case 401:
      return "an API key is required (X-Api-Key header)";
    case 403:
      return "the API key is not valid";
    case 404:
      return "not found";
    case 405:
      return "method not allowed";
    case 409:
      return "conflict";
    case 413:
      return "the request is larger than the upload limit";
    case 414:
      return "the request URI is too long";
    case 415:
      return "unsupported media type";
    case 503:
      return "service unavailable";
    default:
      return status >= 500 ? "internal error" : "error";
  }
}

// The key from a header only: keys in URLs end up in logs, histories and Referer headers.
std::string presented_key(const Request& request) {
  if (const std::string key = request.get_header_value("X-Api-Key"); !key.empty()) return key;
  const std::string authorization = request.get_header_value("Authorization");
  if (authorization.rfind("Bearer ", 0) == 0) return authorization.substr(7);
  return {};
}

// The page's session cookie (layerscan_session=TOKEN), or empty.
std::string session_cookie(const Request& request) {
  const std::string cookies = request.get_header_value("Cookie");
  constexpr std::string_view kName = "layerscan_session=";
  for (std::size_t start = 0; start < cookies.size();) {
    while (start < cookies.size() && (cookies[start] == ' ' || cookies[start] == ';')) ++start;
    const std::size_t end = std::min(cookies.find(';', start), cookies.size());
    const std::string_view cookie = std::string_view(cookies).substr(start, end - start);
    if (cookie.rfind(kName, 0) == 0) return std::string(cookie.substr(kName.size()));
    start = end;
  }
  return {};
}

bool truthy(const std::string& value) {
  std::string lower = value;
  std::transform(lower.begin(), lower.end(), lower.begin(), [](unsigned char c) { return std::tolower(c); });
  return lower == "true" || lower == "1" || lower == "yes" || lower == "on";
}

bool json_flag(const nlohmann::json& body, const std::string& key) {
  if (!body.contains(key)) return false;
  const nlohmann::json& value = body[key];
  if (value.is_boolean()) return value.get<bool>();
  if (value.is_string()) return truthy(value.get<std::string>());
  return value.is_number() && value.get<double>() != 0.0;
}

nlohmann::json json_body(const Request& request) {
  nlohmann::json body = nlohmann::json::parse(request.body, nullptr, false);
  if (body.is_discarded() || !body.is_object()) throw HttpError(400, "the request body must be a JSON object");
  return body;
}

std::string string_field(const nlohmann::json& body, const std::string& key, const std::string& fallback = {}) {
  if (!body.contains(key) || body[key].is_null()) return fallback;
  if (!body[key].is_string()) throw HttpError(400, "\"" + key + "\" must be a string");
  return body[key].get<std::string>();
}

std::string content_type_for(const fs::path& path) {
  const std::string extension = path.extension().string();
  if (extension == ".html") return "text/html; charset=utf-8";
  if (extension == ".js") return "text/javascript; charset=utf-8";
  if (extension == ".css") return "text/css; charset=utf-8";
  if (extension == ".json") return "application/json";
  if (extension == ".png") return "image/png";
  if (extension == ".tiff") return "image/tiff";
  if (extension == ".md" || extension == ".txt") return "text/plain; charset=utf-8";
  return "application/octet-stream";
}

// Streams a file in 64 KiB pieces (job folders hold surface PLYs of several MB).
void reply_file(Response& response, const fs::path& path) {
  std::error_code error;
  const auto size = fs::file_size(path, error);
  auto stream = std::make_shared<std::ifstream>(path, std::ios::binary);
  if (error || !*stream) throw HttpError(404, "not found: " + path.filename().string());
  response.status = 200;
  response.set_header("Cache-Control", "no-cache");
  response.set_content_provider(static_cast<std::size_t>(size), content_type_for(path),
                                [stream](std::size_t offset, std::size_t length, httplib::DataSink& sink) {
                                  char buffer[64 * 1024];
                                  stream->seekg(static_cast<std::streamoff>(offset));
                                  stream->read(buffer, static_cast<std::streamsize>(std::min(length, sizeof buffer)));
                                  const auto count = stream->gcount();
                                  return count > 0 && sink.write(buffer, static_cast<std::size_t>(count));
                                });
}

std::string base_url(const Request& request, const std::string& bind_address, int port) {
  std::string host = request.get_header_value("Host");
  if (host.empty() || host.find_first_of("/\\ \r\n") != std::string::npos)
    host = bind_address + ":" + std::to_string(port);
  return "http://" + host;
}

bool has_gcode_extension(const std::string& name) {
  std::string lower = fs::path(name).extension().string();
  std::transform(lower.begin(), lower.end(), lower.begin(), [](unsigned char c) { return std::tolower(c); });
  return lower == ".gcode" || lower == ".gco" || lower == ".g";
}

bool has_model_extension(const std::string& name) {
  std::string lower = fs::path(name).extension().string();
  std::transform(lower.begin(), lower.end(), lower.begin(), [](unsigned char c) { return std::tolower(c); });
  return lower == ".stl";
}

// "7", "-1" or "reference" (the bed's reference scan) as a scan layer.
ScanLayer layer_number(const std::string& text) {
  if (text == "-1") return ScanLayer::reference();
  if (const std::optional<ScanLayer> layer = ScanLayer::parse(text)) return *layer;
  throw HttpError(400, "layer " + text + ": expected a layer index, -1 or \"reference\"");
}

int int_field(const nlohmann::json& body, const char* key) {
  if (!body.contains(key) || !body[key].is_number_integer()) {
    throw HttpError(400, std::string("\"") + key + "\" (an integer) is required");
  }
  return body[key].get<int>();
}

// The bridge's "layer": a layer index, or -1 for the reference bed scan.
ScanLayer layer_field(const nlohmann::json& body) {
  const int index = int_field(body, "layer");
  if (const std::optional<ScanLayer> layer = ScanLayer::from_json_index(index)) return *layer;
  throw HttpError(400, "\"layer\": " + std::to_string(index) + " is neither a layer index nor -1 (the reference scan)");
}

double number_field(const nlohmann::json& body, const char* key) {
  if (!body.contains(key) || !body[key].is_number())
    throw HttpError(400, std::string("\"") + key + "\" (mm) is required");
  return body[key].get<double>();
}

// How long a bridge call waits for the job thread's answer.
constexpr std::chrono::milliseconds kHostCallTimeout{30000};

}  // namespace

std::string Service::Impl::new_session() {
  std::random_device device;
  std::string token;
  for (int i = 0; i < 4; ++i) {
    char part[9];
    std::snprintf(part, sizeof part, "%08x", device());
    token += part;
  }
  const auto now = std::chrono::steady_clock::now();
  std::lock_guard lock(session_mutex);
  for (auto it = sessions.begin(); it != sessions.end();) it = it->second < now ? sessions.erase(it) : std::next(it);
  if (sessions.size() >= 1000) sessions.erase(sessions.begin());  // bounded: the oldest token goes
  sessions[token] = now + kSessionLifetime;
  return token;
}

bool Service::Impl::session_valid(const std::string& token) const {
  if (token.empty()) return false;
  std::lock_guard lock(session_mutex);
  const auto it = sessions.find(token);
  return it != sessions.end() && it->second > std::chrono::steady_clock::now();
}

HttpAccessDecision Service::Impl::access_decision(const Request& request) const {
  const std::string key = presented_key(request);
  const std::string host = request.get_header_value("Host");  // kept: the request below only views it
  HttpAccessRequest asked;
  asked.method = request.method;
  asked.path = request.path;
  asked.remote_address = request.remote_addr;
  asked.host_header = host;
  asked.presented_key = key;
  asked.valid_session = key.empty() && session_valid(session_cookie(request));
  return access_policy.decide(asked);
}

// Routes, in the groups API.md documents; each names its handler below.
void Service::Impl::setup_routes() {
  configure_server();
  add_page_routes();
  add_octoprint_routes();
  add_layerscan_routes();
  add_bridge_routes();
}

void Service::Impl::configure_server() {
  // A thread per connection (connection_threads.h): slow, idle and streaming clients cannot starve the others.
  const std::size_t max_connections = options.max_connections;
  server.new_task_queue = [max_connections] { return new ConnectionThreads(max_connections); };
  server.set_payload_max_length(options.max_upload_bytes + kMultipartOverheadBytes);
  server.set_keep_alive_max_count(100);
  server.set_keep_alive_timeout(5);  // an idle keep-alive connection is closed after 5 s
  server.set_read_timeout(5, 0);     // a request whose next bytes do not come within 5 s is dropped
  server.set_write_timeout(5, 0);    // a reader this slow loses its event stream

  // One access rule for every route (http_access.h): anything that changes something needs the key; reads are
  // open to loopback clients; a wrong key is refused everywhere, so a slicer's connection test tells its user.
  const auto access_status = [this](const Request& request) { return access_decision(request); };
  server.set_pre_routing_handler([access_status](const Request& request, Response& response) {
    if (const HttpAccessDecision decision = access_status(request); !decision.allowed()) {
      reply_error(response, decision.status, decision.reason);
      spdlog::debug("{} {} from {}: {} ({})", request.method, request.path, request.remote_addr, decision.status,
                    decision.reason);
      return httplib::Server::HandlerResponse::Handled;
    }
    return httplib::Server::HandlerResponse::Unhandled;
  });
  // No framing by other sites, no scripts but our own, no sniffing, no Referer carrying paths elsewhere.
  server.set_default_headers(
      {{"X-Frame-Options", "DENY"},
       {"Content-Security-Policy",
        "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' "
        "data: blob:; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"},
       {"X-Content-Type-Options", "nosniff"},
       {"Referrer-Policy", "no-referrer"}});
  // Before the client sends a large body: refuse it early when it could not be accepted anyway.
  const std::size_t payload_limit = options.max_upload_bytes + kMultipartOverheadBytes;
  const std::size_t upload_mb = options.max_upload_bytes >> 20;
  server.set_expect_100_continue_handler(
      [access_status, payload_limit, upload_mb](const Request& request, Response& response) {
        if (const HttpAccessDecision decision = access_status(request); !decision.allowed()) {
          reply_error(response, decision.status, decision.reason);
          return decision.status;
        }
        if (request.has_header("Content-Length") &&
            std::strtoull(request.get_header_value("Content-Length").c_str(), nullptr, 10) > payload_limit) {
          reply_error(response, 413, status_text(413) + " (" + std::to_string(upload_mb) + " MB)");
          return 413;
        }
        return 100;
      });
  server.set_error_handler([upload_mb](const Request& request, Response& response) {
    if (!response.body.empty()) return;
    std::string message = status_text(response.status);
    if (response.status == 413) message += " (" + std::to_string(upload_mb) + " MB)";
    if (response.status == 404) message += ": " + request.path;
    reply(response, response.status, {{"error", message}});
  });
  server.set_exception_handler([](const Request& request, Response& response, std::exception_ptr failure) {
    try {
      if (failure) std::rethrow_exception(failure);
    } catch (const HttpError& error) {
      reply_error(response, error.status(), error.what());
    } catch (const Error& error) {
      reply_error(response, 400, error.what());
    } catch (const std::exception& error) {
      spdlog::error("{} {}: {}", request.method, request.path, error.what());
      reply_error(response, 500, error.what());
    }
  });
  server.set_logger([](const Request& request, const Response& response) {
    spdlog::debug("{} {} from {}: {}", request.method, request.path, request.remote_addr, response.status);
  });
}

// The web page, and its session: the key once in a header, then a cookie for reads (images, links, the event
// stream), so that the key never travels in a URL. SameSite=Strict: other sites' pages do not send it.
void Service::Impl::add_page_routes() {
  static constexpr std::pair<const char*, const char*> kPageFiles[] = {
      {"/", "index.html"}, {"/app.js", "app.js"}, {"/style.css", "style.css"}, {"/API.md", "API.md"}};
  for (const auto& [route, file] : kPageFiles) {
    add_route("GET", route, [this, file](const Request&, Response& response) { get_page_file(file, response); });
  }
  add_route("POST", "/api/layerscan/session", bind(&Impl::post_session));
  add_route("DELETE", "/api/layerscan/session", bind(&Impl::delete_session));
}

// The OctoPrint-compatible subset: what slicers and OctoPrint clients call.
void Service::Impl::add_octoprint_routes() {
  add_route("GET", "/api/version", bind(&Impl::get_version));
  add_route("GET", "/api/server", bind(&Impl::get_server));
  add_route("GET", "/api/files", bind(&Impl::get_files));
  add_route("GET", "/api/files/local", bind(&Impl::get_files));
  add_route("GET", R"(/api/files/local/([^/]+))", bind(&Impl::get_file));
  add_route("GET", R"(/downloads/files/local/([^/]+))", bind(&Impl::download_file));
  add_route("POST", "/api/files/local",
            [this](const Request& request, Response& response, const httplib::ContentReader& reader) {
              post_upload(request, response, reader);
            });
  add_route("POST", R"(/api/files/local/([^/]+))", bind(&Impl::post_file_command));
  add_route("DELETE", R"(/api/files/local/([^/]+))", bind(&Impl::delete_file));
  add_route("GET", "/api/job", bind(&Impl::get_job));
  add_route("POST", "/api/job", bind(&Impl::post_job_command));
  add_route("GET", "/api/printer", bind(&Impl::get_printer));
  add_route("GET", "/api/connection", bind(&Impl::get_connection));
  add_route("POST", "/api/connection", bind(&Impl::post_connection_command));
}

// layerscan's own API, and the live events.
void Service::Impl::add_layerscan_routes() {
  add_route("GET", "/api/layerscan/state",
            [this](const Request&, Response& response) { reply(response, 200, state_json()); });
  add_route("GET", "/api/layerscan/calibration",
            [this](const Request&, Response& response) { reply(response, 200, calibration_json()); });
  add_route("POST", "/api/layerscan/calibration/z-steps", bind(&Impl::post_z_steps));
  add_route("GET", "/api/layerscan/jobs",
            [this](const Request&, Response& response) { reply(response, 200, history_json()); });
  add_route("POST", "/api/layerscan/jobs", bind(&Impl::post_layerscan_job));
  add_route("POST", R"(/api/layerscan/job/(pause|resume|cancel))", [this](const Request& request, Response& response) {
    command_job(request.matches[1]);
    reply(response, 200, state_json());
  });
  add_route("GET", R"(/api/layerscan/jobs/([^/]+))", bind(&Impl::get_layerscan_job));
  add_route("GET", R"(/api/layerscan/jobs/([^/]+)/(.+))", bind(&Impl::get_job_folder_file));
  add_route("GET", "/api/layerscan/events", bind(&Impl::get_events));
}

// The bridge: a host (OctoPrint with the OctoPrint-Layerscan plugin) prints, layerscan scans.
void Service::Impl::add_bridge_routes() {
  add_route("POST", "/api/layerscan/bridge/jobs", bind(&Impl::post_bridge_job));
  add_route("GET", R"(/api/layerscan/bridge/jobs/([^/]+)/scans/([^/]+))", bind(&Impl::get_bridge_scan));
  add_route("POST", R"(/api/layerscan/bridge/jobs/([^/]+)/capture)", bind(&Impl::post_bridge_capture));
  add_route("POST", R"(/api/layerscan/bridge/jobs/([^/]+)/scan_done)", bind(&Impl::post_bridge_scan_done));
  add_route("POST", R"(/api/layerscan/bridge/jobs/([^/]+)/finish)", bind(&Impl::post_bridge_finish));
}

// --- the page and its session ------------------------------------------------------------------------------

void Service::Impl::get_page_file(const char* file, Response& response) {
  const fs::path path = options.web_folder / file;
  if (!fs::is_regular_file(path)) throw HttpError(404, path.string() + " is missing (set LAYERSCAN_DATA_DIR)");
  response.set_header("Cache-Control", "no-cache");
  response.set_content(read_file(path), content_type_for(path));
}

void Service::Impl::post_session(const Request&, Response& response) {
  const std::string token = new_session();
  const long long seconds = std::chrono::duration_cast<std::chrono::seconds>(kSessionLifetime).count();
  response.set_header("Set-Cookie", "layerscan_session=" + token +
                                        "; Path=/; HttpOnly; SameSite=Strict; Max-Age=" + std::to_string(seconds));
  reply(response, 200, {{"expires_in_s", seconds}});
}

void Service::Impl::delete_session(const Request& request, Response& response) {
  {
    std::lock_guard lock(session_mutex);
    sessions.erase(session_cookie(request));
  }
  response.set_header("Set-Cookie", "layerscan_session=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0");
  response.status = 204;
}

// --- the OctoPrint-compatible subset -----------------------------------------------------------------------

void Service::Impl::get_version(const Request&, Response& response) {
  reply(response, 200,
        {{"api", "0.1"},
         {"server", kOctoPrintVersion},
         {"text", std::string("OctoPrint ") + kOctoPrintVersion + " (layerscan " + kVersion + ")"}});
}

void Service::Impl::get_server(const Request&, Response& response) {
  reply(response, 200, {{"version", kOctoPrintVersion}, {"safemode", nullptr}});
}

void Service::Impl::get_files(const Request& request, Response& response) {
  reply(response, 200, files_json(base_url(request, options.bind_address, port)));
}

void Service::Impl::get_file(const Request& request, Response& response) {
  const std::string name = request.matches[1];
  if (!file_name_problem(name).empty() || !fs::is_regular_file(uploads / name)) {
    throw HttpError(404, "file " + name + " has not been uploaded");
  }
  reply(response, 200, file_json(name, base_url(request, options.bind_address, port)));
}

void Service::Impl::download_file(const Request& request, Response& response) {
  const std::string name = request.matches[1];
  if (!file_name_problem(name).empty()) throw HttpError(404, "file " + name + " has not been uploaded");
  reply_file(response, uploads / name);
}

// Upload (multipart "file", optional "select" / "print" / "path"), streamed to disk: memory stays small.
void Service::Impl::post_upload(const Request& request, Response& response, const httplib::ContentReader& reader) {
  UploadReceiver upload(
      uploads, {options.max_upload_bytes, options.max_upload_bytes + kMultipartOverheadBytes, kMaxFormFieldBytes});
  try {
    upload.receive(request, reader);
  } catch (const HttpError& error) {
    if (error.status() == 413) response.set_header("Connection", "close");  // the rest of the body is not read
    throw;
  }
  const std::string& name = upload.file_name();
  const std::string folder = upload.field("path");
  if (!folder.empty() && folder != "/") throw HttpError(400, "folders are not supported (path \"" + folder + "\")");
  if (!has_gcode_extension(name) && !has_model_extension(name)) {
    throw HttpError(415, name + ": only G-code (.gcode, .gco, .g) and STL (.stl) files are accepted");
  }
  {
    std::lock_guard lock(mutex);
    if (job && job->running && (job->file == name || job->model == name)) {
      throw HttpError(409, name + " is in use by the running job; upload it under another name");
    }
  }
  upload.store();
  spdlog::info("upload {} ({} bytes) from {}", name, upload.file_bytes(), request.remote_addr);

  const bool print = truthy(upload.field("print")) && has_gcode_extension(name);
  const bool select = (truthy(upload.field("select")) || print) && has_gcode_extension(name);
  if (select) {
    std::lock_guard lock(mutex);
    selected_file = name;
  }
  const std::string url = base_url(request, options.bind_address, port);
  nlohmann::json answer = {{"files", {{"local", file_json(name, url)}}},
                           {"done", true},
                           {"effectiveSelect", select},
                           {"effectivePrint", print}};
  response.set_header("Location", url + "/api/files/local/" + name);
  if (print) {
    try {
      start_job(StartRequest{name, {}, {}, "continue", false, {}});
    } catch (const HttpError& failure) {
      // Stored, but not printing: say so with the status of the reason.
      answer["error"] = failure.what();
      answer["effectivePrint"] = false;
      reply(response, failure.status(), answer);
      return;
    }
  }
  reply(response, 201, answer);
}

// File commands: {"command": "select", "print": true}.
void Service::Impl::post_file_command(const Request& request, Response& response) {
  const std::string name = request.matches[1];
  const nlohmann::json body = json_body(request);
  if (!file_name_problem(name).empty() || !fs::is_regular_file(uploads / name)) {
    throw HttpError(404, "file " + name + " has not been uploaded");
  }
  const std::string command = string_field(body, "command");
  if (command != "select") throw HttpError(400, "unsupported file command \"" + command + "\" (only select)");
  if (!has_gcode_extension(name)) throw HttpError(415, name + " is not a G-code file");
  {
    std::lock_guard lock(mutex);
    if (busy()) throw HttpError(409, "the printer is busy");
    selected_file = name;
  }
  if (json_flag(body, "print")) start_job(StartRequest{name, {}, {}, "continue", false, {}});
  response.status = 204;
}

void Service::Impl::delete_file(const Request& request, Response& response) {
  const std::string name = request.matches[1];
  if (!file_name_problem(name).empty() || !fs::is_regular_file(uploads / name)) {
    throw HttpError(404, "file " + name + " has not been uploaded");
  }
  std::lock_guard lock(mutex);
  if (job && job->running && (job->file == name || job->model == name)) {
    throw HttpError(409, name + " is in use by the running job");
  }
  fs::remove(uploads / name);
  if (selected_file == name) selected_file.clear();
  response.status = 204;
}

void Service::Impl::get_job(const Request&, Response& response) {
  std::lock_guard lock(mutex);
  const std::string state = octoprint_state_locked();
  const std::string name = job ? job->file : selected_file;
  nlohmann::json file = {{"name", nullptr},   {"path", nullptr}, {"display", nullptr},
                         {"origin", nullptr}, {"size", nullptr}, {"date", nullptr}};
  if (!name.empty()) {
    file = {{"name", name},      {"path", name},    {"display", name},
            {"origin", "local"}, {"size", nullptr}, {"date", nullptr}};
    std::error_code error;
    const auto size = fs::file_size(uploads / name, error);
    if (!error) file["size"] = size;
    if (job && job->file == name) file["date"] = job->file_date;
  }
  nlohmann::json progress = {{"completion", nullptr},
                             {"filepos", nullptr},
                             {"printTime", nullptr},
                             {"printTimeLeft", nullptr},
                             {"printTimeLeftOrigin", nullptr}};
  if (job) {
    const nlohmann::json current = job_json_locked();
    progress["completion"] = current["completion"];
    progress["printTime"] = static_cast<long long>(current["elapsed_s"].get<double>());
  }
  nlohmann::json answer = {
      {"job",
       {{"file", file},
        {"estimatedPrintTime", nullptr},
        {"lastPrintTime", nullptr},
        {"filament", nullptr},
        {"user", nullptr}}},
      {"progress", progress},
      {"state", state},
  };
  if (job && job->state == JobState::kFailed) answer["error"] = job->message;
  if (job)
    answer["layerscan"] = {{"id", job->id},
                           {"state", to_string(job->state)},
                           {"layer", job->layer.value_or(-1)},
                           {"layer_count", job->layer_count},
                           {"layers_scanned", job->layers_scanned},
                           {"defect_count", job->defect_count}};
  reply(response, 200, answer);
}

void Service::Impl::post_job_command(const Request& request, Response& response) {
  const nlohmann::json body = json_body(request);
  const std::string command = string_field(body, "command");
  if (command == "start") {
    std::string file;
    {
      std::lock_guard lock(mutex);
      if (busy()) throw HttpError(409, "a print job is already active");
      file = selected_file;
    }
    if (file.empty()) throw HttpError(409, "no file is selected");
    start_job(StartRequest{file, {}, {}, "continue", false, {}});
  } else if (command == "cancel") {
    command_job("cancel");
  } else if (command == "pause") {
    const std::string action = string_field(body, "action", "toggle");
    if (action != "pause" && action != "resume" && action != "toggle") {
      throw HttpError(400, "unknown pause action \"" + action + "\" (pause, resume or toggle)");
    }
    command_job(action);
  } else if (command == "restart") {
    throw HttpError(409, "restart is not supported: cancel, then start");
  } else {
    throw HttpError(400, "unknown job command \"" + command + "\" (start, cancel or pause)");
  }
  response.status = 204;
}

void Service::Impl::get_printer(const Request&, Response& response) {
  std::string state;
  bool is_busy = false;
  // As the firmware last reported them during the running job (heating waits, M105 answers); 0 otherwise.
  nlohmann::json temperature = {{"tool0", {{"actual", 0.0}, {"target", 0.0}, {"offset", 0}}},
                                {"bed", {{"actual", 0.0}, {"target", 0.0}, {"offset", 0}}}};
  {
    std::lock_guard lock(mutex);
    state = octoprint_state_locked();
    is_busy = busy();
    if (job && job->running && job->temperatures.is_object()) {
      for (const auto& [name, heater] : job->temperatures.items()) temperature[name] = heater;
    }
  }
  reply(response, 200,
        {{"temperature", temperature},
         {"sd", {{"ready", false}}},
         {"state",
          {{"text", state},
           {"flags",
            {{"operational", true},
             {"printing", state == "Printing" || state == "Starting"},
             {"pausing", state == "Pausing"},
             {"paused", state == "Paused"},
             {"cancelling", state == "Cancelling"},
             {"resuming", false},
             {"finishing", false},
             {"sdReady", false},
             {"error", false},
             {"ready", !is_busy},
             {"closedOrError", false}}}}}});
}

void Service::Impl::get_connection(const Request&, Response& response) {
  std::string state;
  {
    std::lock_guard lock(mutex);
    state = octoprint_state_locked();
  }
  const nlohmann::json profiles = nlohmann::json::array({{{"id", "_default"}, {"name", profile.file()}}});
  reply(response, 200,
        {{"current",
          {{"state", state}, {"port", printer.port_name}, {"baudrate", printer.baud}, {"printerProfile", "_default"}}},
         {"options",
          {{"ports", {printer.port_name}},
           {"baudrates", {printer.baud}},
           {"printerProfiles", profiles},
           {"portPreference", printer.port_name},
           {"baudratePreference", printer.baud},
           {"printerProfilePreference", "_default"},
           {"autoconnect", true}}}});
}

void Service::Impl::post_connection_command(const Request& request, Response& response) {
  const std::string command = string_field(json_body(request), "command");
  if (command == "disconnect") {
    std::lock_guard lock(mutex);
    if (busy()) throw HttpError(409, "a print job is active: cancel it first");
  } else if (command != "connect" && command != "fake_ack") {
    throw HttpError(400, "unknown connection command \"" + command + "\" (connect, disconnect or fake_ack)");
  }
  // The serial link is opened for each job and closed after it: connect and disconnect change nothing.
  response.status = 204;
}

// --- layerscan's own API ------------------------------------------------------------------------------------

void Service::Impl::post_layerscan_job(const Request& request, Response& response) {
  const nlohmann::json body = json_body(request);
  StartRequest start;
  start.file = string_field(body, "file");
  start.model = string_field(body, "model");
  start.scan = string_field(body, "scan", start.scan);
  start.on_defect = string_field(body, "on_defect", start.on_defect);
  if (start.file.empty()) throw HttpError(400, "\"file\" (an uploaded G-code file) is required");
  const nlohmann::json job_state = start_job(start);
  response.set_header("Location", "/api/layerscan/jobs/" + job_state["id"].get<std::string>());
  reply(response, 201, job_state);
}

// {"from_mm", "to_mm", "levels", "positions", "at_mm": [x, y], "home"}, each optional (calibrate z-steps' defaults).
void Service::Impl::post_z_steps(const Request& request, Response& response) {
  const nlohmann::json body = request.body.empty() ? nlohmann::json::object() : json_body(request);
  ZStepPlan plan;
  if (body.contains("from_mm")) plan.from_mm = number_field(body, "from_mm");
  if (body.contains("to_mm")) plan.to_mm = number_field(body, "to_mm");
  if (body.contains("levels")) plan.levels = int_field(body, "levels");
  if (body.contains("positions")) plan.positions = int_field(body, "positions");
  if (body.contains("home")) plan.home = json_flag(body, "home");
  if (body.contains("at_mm")) {
    const nlohmann::json& at = body["at_mm"];
    if (!at.is_array() || at.size() != 2 || !at[0].is_number() || !at[1].is_number()) {
      throw HttpError(400, "\"at_mm\" must be [x, y] in mm");
    }
    plan.at_mm = Eigen::Vector2d(at[0].get<double>(), at[1].get<double>());
  }
  reply(response, 202, start_z_steps(plan));
}

void Service::Impl::get_layerscan_job(const Request& request, Response& response) {
  const std::string id = request.matches[1];
  if (!file_name_problem(id).empty() || !fs::is_directory(jobs / id)) throw HttpError(404, "no job " + id);
  if (fs::is_regular_file(jobs / id / "report.json")) {
    reply_file(response, jobs / id / "report.json");
    return;
  }
  std::lock_guard lock(mutex);
  if (!job || job->id != id) throw HttpError(404, "job " + id + " has no report");
  reply(response, 200, job_json_locked());  // started, no layer reported yet
}

// Any file of a job folder: report.html (and the pictures it links to relatively), report.json, points.ply,
// reference.json, layers/NNNN/{measured,expected,deviation}.png, *.tiff, layer.json.
void Service::Impl::get_job_folder_file(const Request& request, Response& response) {
  const std::string id = request.matches[1];
  if (!file_name_problem(id).empty()) throw HttpError(404, "no job " + id);
  fs::path path = jobs / id;
  std::vector<std::string> parts;
  std::string rest = request.matches[2];
  for (std::size_t start = 0; start <= rest.size();) {
    const std::size_t end = std::min(rest.find('/', start), rest.size());
    parts.push_back(rest.substr(start, end - start));
    start = end + 1;
  }
  if (parts.size() > 3) throw HttpError(404, "not found: " + rest);
  for (std::size_t i = 0; i < parts.size(); ++i) {
    std::string part = parts[i];
    if (!file_name_problem(part).empty()) throw HttpError(404, "not found: " + rest);
    // layers/7/... means layers/0007/...
    if (i == 1 && parts[0] == "layers" && part.find_first_not_of("0123456789") == std::string::npos) {
      char padded[16];
      std::snprintf(padded, sizeof padded, "%04d", std::stoi(part.substr(0, 9)));
      part = padded;
    }
    path /= part;
  }
  if (!fs::is_regular_file(path)) throw HttpError(404, "not found: " + rest);
  reply_file(response, path);
}

// Live events: state, progress, layer, defect; a comment line every heartbeat keeps proxies and dead-peer
// detection going.
void Service::Impl::get_events(const Request& request, Response& response) {
  // Loopback clients are not counted per address: a local reverse proxy brings every browser from 127.0.0.1.
  auto subscription =
      bus.subscribe(HttpAccessPolicy::is_loopback(request.remote_addr) ? std::string() : request.remote_addr);
  if (!subscription) {
    throw HttpError(503, "too many event subscribers (" + std::to_string(options.events.max_subscribers) + ", " +
                             std::to_string(options.events.max_subscribers_per_client) + " per client address)");
  }
  spdlog::debug("event subscriber from {} ({} now)", request.remote_addr, bus.subscribers());
  std::string greeting = "retry: 3000\nevent: state\ndata: ";
  greeting += state_json().dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  greeting += "\n\n";
  auto first = std::make_shared<std::string>(std::move(greeting));
  const auto heartbeat = options.heartbeat;
  response.set_header("Cache-Control", "no-store");
  response.set_header("X-Accel-Buffering", "no");
  response.set_chunked_content_provider(
      "text/event-stream",
      [subscription, first, heartbeat](std::size_t, httplib::DataSink& sink) mutable {
        if (first) {
          const bool ok = sink.write(first->data(), first->size());
          first.reset();
          return ok;
        }
        std::shared_ptr<const std::string> event;
        switch (subscription->next(heartbeat, event)) {
          case EventBus::Subscription::Status::kEvent:
            return sink.write(event->data(), event->size());
          case EventBus::Subscription::Status::kTimeout: {
            static constexpr char kHeartbeat[] = ": heartbeat\n\n";
            return sink.write(kHeartbeat, sizeof kHeartbeat - 1);
          }
          case EventBus::Subscription::Status::kClosed:
            sink.done();
            return true;
        }
        return false;
      },
      [this, subscription](bool) { bus.unsubscribe(subscription); });
}

// --- the bridge ----------------------------------------------------------------------------------------------

void Service::Impl::post_bridge_job(const Request& request, Response& response) {
  const nlohmann::json body = json_body(request);
  StartRequest start;
  start.for_host = true;
  start.file = string_field(body, "file");
  start.model = string_field(body, "model");
  start.scan = string_field(body, "scan", start.scan);
  start.on_defect = string_field(body, "on_defect", start.on_defect);
  start.host = string_field(body, "host");
  if (start.file.empty()) throw HttpError(400, "\"file\" (the uploaded G-code file the host prints) is required");
  nlohmann::json answer = start_job(start);
  const std::string id = answer["id"];
  nlohmann::json scans = nlohmann::json::array();
  {
    std::lock_guard lock(mutex);
    if (host_blocks) {
      for (const HostScanBlock& block : *host_blocks) {
        scans.push_back({{"layer", block.layer.json_index()},
                         {"before_line", block.before_line},
                         {"z_mm", block.z_mm},
                         {"steps", block.steps.size()}});
      }
    }
  }
  answer["scans"] = scans;
  response.set_header("Location", "/api/layerscan/jobs/" + id);
  reply(response, 201, answer);
}

void Service::Impl::get_bridge_scan(const Request& request, Response& response) {
  const std::string id = request.matches[1];
  const ScanLayer layer = layer_number(request.matches[2]);
  nlohmann::json block = host_block_json(id, layer);
  HostEvent begin;
  begin.kind = HostEvent::Kind::kBegin;
  begin.layer = layer;
  host_call(id, begin, kHostCallTimeout);  // the scan starts now (progress, timing)
  reply(response, 200, block);
}

void Service::Impl::post_bridge_capture(const Request& request, Response& response) {
  const nlohmann::json body = json_body(request);
  HostEvent event;
  event.kind = HostEvent::Kind::kCapture;
  event.layer = layer_field(body);
  event.step = int_field(body, "step");
  event.position_mm = {number_field(body, "x"), number_field(body, "y"), number_field(body, "z")};
  const HostReply answer = host_call(request.matches[1], event, kHostCallTimeout);
  nlohmann::json out = {{"captured", answer.status == 200}};
  if (!answer.error.empty()) out["error"] = answer.error;
  reply(response, answer.status, out);
}

void Service::Impl::post_bridge_scan_done(const Request& request, Response& response) {
  const nlohmann::json body = json_body(request);
  HostEvent event;
  event.kind = HostEvent::Kind::kScanDone;
  event.layer = layer_field(body);
  const HostReply answer = host_call(request.matches[1], event, kHostCallTimeout);
  nlohmann::json out = {{"action", to_string(answer.action)}, {"message", answer.message}};
  if (!answer.error.empty()) out["error"] = answer.error;
  reply(response, answer.status, out);
}

void Service::Impl::post_bridge_finish(const Request& request, Response& response) {
  const nlohmann::json body = json_body(request);
  const std::string id = request.matches[1];
  HostEvent event;
  event.kind = HostEvent::Kind::kFinish;
  const std::string state = string_field(body, "state", "finished");
  event.message = string_field(body, "message");
  const std::optional<HostState> host_state = parse_host_state(state);
  if (!host_state) {
    host_channel_for(id);  // no such job, or ended: that answer first, as for any other call
    throw HttpError(400, "state " + state + ": expected finished, cancelled or failed");
  }
  event.state = *host_state;
  const HostReply answer = host_call(id, event, kHostCallTimeout);
  if (answer.status != 200) throw HttpError(answer.status, answer.error);
  wait_until_ended(id, std::chrono::milliseconds(120000));  // the worker's last layers and the report
  std::lock_guard lock(mutex);
  reply(response, 200, job && job->id == id ? job_json_locked() : nlohmann::json{{"id", id}});
}

}  // namespace layerscan::daemon
