// Who may do what over `layerscan serve`'s HTTP: one rule for every route (daemon/web/API.md, "Access").
//
//  - The Host header must name this service: an IP literal, `localhost`, or a configured name (a page on another
//    site that rebinds its DNS name to 127.0.0.1 sends its own name, and is refused: 403).
//  - Public, from anywhere, without a key: the page itself (`/`, `/app.js`, `/style.css`, `/API.md`).
//  - Reads (GET, HEAD) from a loopback client need nothing more.
//  - Every other request needs the API key in a header (`X-Api-Key`, or `Authorization: Bearer`), never in the URL;
//    a read may instead carry the page's session cookie (got with the key, `POST /api/layerscan/session`).
//  - A wrong key is refused everywhere (403), so a slicer's connection test tells its user.
#pragma once

#include <string>
#include <string_view>
#include <vector>

namespace layerscan::daemon {

struct HttpAccessRequest {
  std::string_view method;          // "GET", "POST", ...
  std::string_view path;            // without the query
  std::string_view remote_address;  // as accepted: "127.0.0.1", "::1", "192.168.1.7", ...
  std::string_view host_header;     // empty: none sent
  std::string_view presented_key;   // from X-Api-Key or Authorization: Bearer; empty: none
  bool valid_session = false;       // a live session cookie came with it
};

struct HttpAccessDecision {
  int status = 0;  // 0: allowed; else 401 (no key), 403 (wrong key, foreign Host)
  std::string reason;
  bool allowed() const { return status == 0; }
};

struct HttpAccessPolicy {
  std::string api_key;
  std::vector<std::string> allowed_hosts;  // Host names besides IP literals and localhost (--allow-host)

  HttpAccessDecision decide(const HttpAccessRequest& request) const;
  bool host_allowed(std::string_view host_header) const;

  static bool is_public(std::string_view method, std::string_view path);
  static bool is_loopback(std::string_view address);
  static bool is_read(std::string_view method) { return method == "GET" || method == "HEAD"; }
};

// Constant time in the key's content.
bool keys_equal(std::string_view presented, std::string_view expected);

}  // namespace layerscan::daemon
