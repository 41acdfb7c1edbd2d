// One access rule for every route of `layerscan serve` (http_access.h): the test walks every route the service
// registers, over HTTP from loopback, and through the rule itself for a client on another machine. The same
// from a real second address (a network namespace) is in serve_api_test.sh.
#include <catch2/catch.hpp>
#include <regex>
#include <thread>

#include "layerscan/common/config.h"
#include "layerscan/daemon/http_access.h"
#include "layerscan/daemon/service.h"
#include "temp_folder.h"
// After Eigen: <resolv.h>, which httplib includes, defines _res, an Eigen parameter name.
#include <httplib.h>

using namespace layerscan;
using namespace layerscan::daemon;
using layerscan::testing::TempFolder;

namespace {

const std::filesystem::path kSource = LAYERSCAN_SOURCE_DIR;
const std::string kKey = "access-test-key-0123";

// A path that the route's pattern matches: every parameter is "x" (a job, file or layer that does not exist), an
// alternative its first choice.
std::string concrete(const std::string& pattern) {
  std::string path;
  for (std::size_t at = 0; at < pattern.size();) {
    if (pattern[at] != '(') {
      path += pattern[at++];
      continue;
    }
    const std::size_t close = pattern.find(')', at);
    const std::string group = pattern.substr(at + 1, close - at - 1);
    path += group.find('|') != std::string::npos ? group.substr(0, group.find('|')) : "x";
    at = close + 1;
  }
  INFO(pattern << " -> " << path);
  REQUIRE(std::regex_match(path, std::regex(pattern)));
  return path;
}

// A service in host mode (no printer), serving on a free loopback port.
struct RunningService {
  TempFolder work;
  std::atomic<bool> stop{false};
  std::unique_ptr<Service> service;
  std::thread serving;

  RunningService() {
    ServiceOptions options;
    options.data_folder = work / "data";
    options.http_port = 0;
    options.api_key = kKey;
    options.web_folder = kSource / "daemon/web";
    PrinterAccess access;
    access.open_camera = []() -> std::unique_ptr<printer::Camera> { throw CameraError("no camera in this test"); };
    access.description = "host mode";
    service = std::make_unique<Service>(options, load_config(kSource / "configs/ender3-virtual.json"), access);
    serving = std::thread([this] { service->run(stop); });
  }
  ~RunningService() {
    stop = true;
    serving.join();
  }
  httplib::Client client() const {
    httplib::Client http("127.0.0.1", service->port());
    http.set_read_timeout(std::chrono::seconds(10));
    return http;
  }
};

int status_of(const httplib::Result& result) { return result ? result->status : -1; }

httplib::Result send(httplib::Client& http, const std::string& method, const std::string& path,
                     const httplib::Headers& headers) {
  if (method == "GET") return http.Get(path.c_str(), headers);
  if (method == "POST") return http.Post(path.c_str(), headers, "{}", "application/json");
  if (method == "DELETE") return http.Delete(path.c_str(), headers);
  FAIL("no client call for " << method);
  return http.Get(path.c_str());
}

}  // namespace

TEST_CASE("serve access: every route, from loopback, without, with a wrong and with the right key", "[serve][access]") {
  RunningService running;
  const std::vector<HttpRoute>& routes = running.service->routes();
  REQUIRE(routes.size() > 25);
  httplib::Client http = running.client();
  for (const HttpRoute& route : routes) {
    if (route.pattern == "/api/layerscan/events") continue;  // a stream: its access is checked like the others below
    const std::string path = concrete(route.pattern);
    INFO(route.method << " " << path);
    const int anonymous = status_of(send(http, route.method, path, {}));
    if (HttpAccessPolicy::is_read(route.method)) {
      CHECK(anonymous != 401);  // loopback reads are open
      CHECK(anonymous != 403);
    } else {
      CHECK(anonymous == 401);
    }
    CHECK(status_of(send(http, route.method, path, {{"X-Api-Key", "wrong-key-0000"}})) == 403);
    const int keyed = status_of(send(http, route.method, path, {{"X-Api-Key", kKey}}));
    CHECK(keyed != 401);
    CHECK(keyed != 403);
    CHECK(keyed != -1);
    // A key in the URL is no key; a foreign Host is refused whatever the key.
    if (!HttpAccessPolicy::is_read(route.method)) {
      CHECK(status_of(send(http, route.method, path + "?apikey=" + kKey, {})) == 401);
    }
    CHECK(status_of(send(http, route.method, path, {{"X-Api-Key", kKey}, {"Host", "rebind.example"}})) == 403);
  }
  // The event stream: refused without the key off loopback (below), and with a wrong key here.
  CHECK(status_of(http.Get("/api/layerscan/events", {{"X-Api-Key", "wrong-key-0000"}})) == 403);
}

TEST_CASE("serve access: every route, for a client on another machine", "[serve][access]") {
  RunningService running;
  HttpAccessPolicy policy;
  policy.api_key = kKey;
  policy.allowed_hosts = {"octopi.local"};
  std::vector<std::string> public_routes;
  for (const HttpRoute& route : running.service->routes()) {
    const std::string path = concrete(route.pattern);
    INFO(route.method << " " << path);
    HttpAccessRequest request;
    request.method = route.method;
    request.path = path;
    request.remote_address = "192.168.1.7";
    request.host_header = "octopi.local:8080";
    const HttpAccessDecision anonymous = policy.decide(request);
    if (anonymous.allowed())
      public_routes.push_back(route.method + " " + path);
    else
      CHECK(anonymous.status == 401);
    request.valid_session = true;  // the page's cookie: reads only
    CHECK(policy.decide(request).allowed() == HttpAccessPolicy::is_read(route.method));
    request.valid_session = false;
    request.presented_key = kKey;
    CHECK(policy.decide(request).allowed());
    request.host_header = "rebind.example";
    CHECK(policy.decide(request).status == 403);
  }
  // Only the page itself is public; downloads, reports and the API all need the key.
  CHECK(public_routes == std::vector<std::string>{"GET /", "GET /app.js", "GET /style.css", "GET /API.md"});
}

TEST_CASE("serve access: Host names, loopback addresses and keys", "[serve][access]") {
  HttpAccessPolicy policy;
  policy.api_key = kKey;
  for (const char* host : {"", "127.0.0.1", "127.0.0.1:8080", "localhost:8080", "LOCALHOST", "[::1]:8080", "::1",
                           "192.168.1.7:80", "10.0.0.2"}) {
    INFO(host);
    CHECK(policy.host_allowed(host));
  }
  for (const char* host : {"rebind.example", "rebind.example:8080", "localhost.rebind.example", "127.0.0.1.nip.io"}) {
    INFO(host);
    CHECK_FALSE(policy.host_allowed(host));
  }
  policy.allowed_hosts = {"OctoPi.local"};
  CHECK(policy.host_allowed("octopi.local:5000"));
  CHECK(HttpAccessPolicy::is_loopback("127.0.0.1"));
  CHECK(HttpAccessPolicy::is_loopback("127.3.2.1"));
  CHECK(HttpAccessPolicy::is_loopback("::1"));
  CHECK(HttpAccessPolicy::is_loopback("::ffff:127.0.0.1"));
  CHECK_FALSE(HttpAccessPolicy::is_loopback("::ffff:10.0.0.1"));
  CHECK_FALSE(HttpAccessPolicy::is_loopback("128.0.0.1"));
  CHECK(keys_equal(kKey, kKey));
  CHECK_FALSE(keys_equal(kKey + "x", kKey));
  CHECK_FALSE(keys_equal("", kKey));
}

TEST_CASE("serve: one service per data folder", "[serve][access]") {
  RunningService running;
  ServiceOptions options;
  options.data_folder = running.work / "data";
  options.http_port = 0;
  options.api_key = kKey;
  PrinterAccess access;
  access.open_camera = []() -> std::unique_ptr<printer::Camera> { return nullptr; };
  CHECK_THROWS_WITH(Service(options, load_config(kSource / "configs/ender3-virtual.json"), access),
                    Catch::Contains("in use by another layerscan serve (pid "));
}

TEST_CASE("serve: every answer forbids framing and foreign scripts", "[serve][access]") {
  RunningService running;
  httplib::Client http = running.client();
  for (const char* path : {"/", "/api/version", "/api/layerscan/jobs/none"}) {
    INFO(path);
    const auto result = http.Get(path);
    REQUIRE(result);
    CHECK(result->get_header_value("X-Frame-Options") == "DENY");
    CHECK(result->get_header_value("Content-Security-Policy").find("frame-ancestors 'none'") != std::string::npos);
    CHECK(result->get_header_value("X-Content-Type-Options") == "nosniff");
  }
  // A session: the key once in a header, then a cookie; a made-up token is no session.
  const auto session = http.Post("/api/layerscan/session", {{"X-Api-Key", kKey}}, "", "text/plain");
  REQUIRE(session);
  CHECK(session->status == 200);
  const std::string cookie = session->get_header_value("Set-Cookie");
  CHECK(cookie.rfind("layerscan_session=", 0) == 0);
  CHECK(cookie.find("HttpOnly") != std::string::npos);
  CHECK(cookie.find("SameSite=Strict") != std::string::npos);
  CHECK(status_of(http.Post("/api/layerscan/session", httplib::Headers{}, "", "text/plain")) == 401);
}
