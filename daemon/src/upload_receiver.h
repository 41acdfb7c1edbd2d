// An OctoPrint-style upload (multipart/form-data: a "file" part and small fields such as "select" and "print"),
// streamed straight into a temporary file of the uploads folder, so memory stays small whatever the file's size.
//
//   UploadReceiver upload(uploads_folder, limits);
//   upload.receive(request, reader);      // HttpError 400 / 413 for what cannot be accepted
//   ... check upload.file_name(), upload.field("print") ...
//   upload.store();                       // renamed into place; otherwise the temporary file goes
#pragma once

#include <cstddef>
#include <filesystem>
#include <map>
#include <string>

// After Eigen, like every includer of httplib in the daemon (service_impl.h says why).
#include <httplib.h>

namespace layerscan::daemon {

class UploadReceiver {
 public:
  struct Limits {
    std::size_t max_file_bytes = 0;      // larger files: 413
    std::size_t max_request_bytes = 0;   // Content-Length beyond this: 413 before anything is read
    std::size_t max_field_bytes = 4096;  // form fields beyond this are cut (they are flags and a path)
  };

  UploadReceiver(std::filesystem::path folder, Limits limits);
  ~UploadReceiver();  // removes the temporary file unless store() took it
  UploadReceiver(const UploadReceiver&) = delete;
  UploadReceiver& operator=(const UploadReceiver&) = delete;

  // Reads the whole body. Throws HttpError: 413 over the limits (with or without "Expect: 100-continue"), 400 for
  // a body that is not multipart, cannot be read, or has no "file" part; 400 for a bad file name.
  void receive(const httplib::Request& request, const httplib::ContentReader& reader);

  const std::string& file_name() const { return name_; }
  std::size_t file_bytes() const { return written_; }
  // A form field's text ("" when absent).
  std::string field(const std::string& name) const;

  // Moves the file to folder/file_name() (a rename: readers see the old file or the new one, never a part).
  void store();

 private:
  std::filesystem::path folder_;
  Limits limits_;
  std::map<std::string, std::string> fields_;
  std::string name_;
  std::filesystem::path temp_;  // empty once stored or never opened
  std::size_t written_ = 0;
};

}  // namespace layerscan::daemon
