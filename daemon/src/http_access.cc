#include "layerscan/daemon/http_access.h"

#include <arpa/inet.h>

#include <algorithm>
#include <cctype>

namespace layerscan::daemon {
namespace {

std::string lower(std::string_view text) {
  std::string result(text);
  std::transform(result.begin(), result.end(), result.begin(), [](unsigned char c) { return std::tolower(c); });
  return result;
}

// "name:port", "[v6]:port", "v6", "name" -> the host part.
std::string_view host_of(std::string_view header) {
  if (!header.empty() && header.front() == '[') {
    const std::size_t close = header.find(']');
    return close == std::string_view::npos ? header : header.substr(1, close - 1);
  }
  if (std::count(header.begin(), header.end(), ':') == 1) return header.substr(0, header.find(':'));
  return header;  // no port, or a bare IPv6 address
}

bool is_ip_literal(std::string_view host) {
  const std::string text(host);
  unsigned char buffer[16];
  return inet_pton(AF_INET, text.c_str(), buffer) == 1 || inet_pton(AF_INET6, text.c_str(), buffer) == 1;
}

}  // namespace

bool keys_equal(std::string_view presented, std::string_view expected) {
  unsigned difference = presented.size() == expected.size() ? 0u : 1u;
  for (std::size_t i = 0; i < expected.size(); ++i) {
    difference |=
        static_cast<unsigned char>(expected[i]) ^ static_cast<unsigned char>(i < presented.size() ? presented[i] : 0);
  }
  return difference == 0;
}

bool HttpAccessPolicy::is_public(std::string_view method, std::string_view path) {
  if (!is_read(method)) return false;
  return path == "/" || path == "/index.html" || path == "/app.js" || path == "/style.css" || path == "/API.md";
}

bool HttpAccessPolicy::is_loopback(std::string_view address) {
  return address.rfind("127.", 0) == 0 || address == "::1" || address.rfind("::ffff:127.", 0) == 0;
}

bool HttpAccessPolicy::host_allowed(std::string_view host_header) const {
  if (host_header.empty()) return true;  // HTTP/1.0 clients; browsers always send one
  const std::string host = lower(host_of(host_header));
  if (host == "localhost" || is_ip_literal(host)) return true;
  return std::any_of(allowed_hosts.begin(), allowed_hosts.end(),
                     [&](const std::string& allowed) { return lower(allowed) == host; });
}

HttpAccessDecision HttpAccessPolicy::decide(const HttpAccessRequest& request) const {
  if (!host_allowed(request.host_header)) {
    return {403, "the Host header \"" + std::string(request.host_header) +
                     "\" is not this service's (serve --allow-host NAME adds a name)"};
  }
  if (!request.presented_key.empty()) {
    if (keys_equal(request.presented_key, api_key)) return {};
    return {403, "wrong API key"};
  }
  if (is_public(request.method, request.path)) return {};
  if (is_read(request.method) && (is_loopback(request.remote_address) || request.valid_session)) return {};
  return {401, "the API key is needed (X-Api-Key header)"};
}

}  // namespace layerscan::daemon
