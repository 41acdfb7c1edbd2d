#include "layerscan/sim/snapshot_server.h"

#include <httplib.h>

#include <chrono>
#include <thread>

#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"

namespace layerscan::sim {

SnapshotServer::SnapshotServer(printer::Camera& camera, const std::string& host, int port, int jpeg_quality)
    : camera_(camera), host_(host), jpeg_quality_(jpeg_quality), server_(std::make_unique<httplib::Server>()) {
  const auto serve_snapshot = [this](const httplib::Request& request, httplib::Response& response) {
    if (request.path == "/" && request.get_param_value("action") != "snapshot") {
      response.status = 404;
      response.set_content("only ?action=snapshot is served here\n", "text/plain");
      return;
    }
    std::string jpeg;
    try {
      std::lock_guard lock(mutex_);
      const printer::Snapshot snapshot = camera_.capture();
      jpeg = encode_jpeg(snapshot.image, jpeg_quality_, "snapshot server");
      ++served_;
    } catch (const std::exception& error) {
      response.status = 503;
      response.set_content(std::string("camera failed: ") + error.what() + "\n", "text/plain");
      return;
    }
    response.set_header("Cache-Control", "no-store");
    response.set_content(jpeg, "image/jpeg");
  };
  server_->Get("/", serve_snapshot);
  server_->Get("/snapshot.jpg", serve_snapshot);
  port_ = port == 0 ? server_->bind_to_any_port(host_) : (server_->bind_to_port(host_, port) ? port : -1);
  if (port_ <= 0) throw CameraError("snapshot server: cannot bind " + host_ + ":" + std::to_string(port));
  thread_ = std::thread([this] { server_->listen_after_bind(); });
  // httplib's stop() is a no-op before the listen loop runs: a server destroyed at once would never stop.
  for (int i = 0; i < 5000 && !server_->is_running(); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(1));
}

SnapshotServer::~SnapshotServer() {
  server_->stop();
  if (thread_.joinable()) thread_.join();
}

std::string SnapshotServer::snapshot_url() const {
  return "http://" + host_ + ":" + std::to_string(port_) + "/?action=snapshot";
}

std::uint64_t SnapshotServer::served() const {
  std::lock_guard lock(mutex_);
  return served_;
}

}  // namespace layerscan::sim
