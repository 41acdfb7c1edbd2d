// Serves a camera's frames over HTTP like mjpg-streamer / ustreamer: GET /?action=snapshot (and /snapshot.jpg)
// returns a JPEG of a fresh capture. The virtual printer uses it so the HTTP camera path is exercised for real.
#pragma once

#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "layerscan/printer/camera.h"

namespace httplib {
class Server;
}

namespace layerscan::sim {

class SnapshotServer {
 public:
  // Binds to `host`:`port` (port 0 picks a free one) and serves in a background thread. Throws CameraError when
  // it cannot bind.
  SnapshotServer(printer::Camera& camera, const std::string& host = "127.0.0.1", int port = 0, int jpeg_quality = 90);
  ~SnapshotServer();
  SnapshotServer(const SnapshotServer&) = delete;
  SnapshotServer& operator=(const SnapshotServer&) = delete;

  int port() const { return port_; }
  std::string snapshot_url() const;  // http://host:port/?action=snapshot
  std::uint64_t served() const;

 private:
  printer::Camera& camera_;
  std::string host_;
  int port_ = 0;
  int jpeg_quality_;
  std::unique_ptr<httplib::Server> server_;
  std::thread thread_;
  mutable std::mutex mutex_;  // one capture at a time; guards served_
  std::uint64_t served_ = 0;
};

}  // namespace layerscan::sim
