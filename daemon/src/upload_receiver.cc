#include "upload_receiver.h"

#include <cstdlib>
#include <fstream>
#include <random>

#include "layerscan/common/error.h"
#include "layerscan/daemon/service.h"

namespace layerscan::daemon {

namespace fs = std::filesystem;

namespace {

std::string random_suffix() {
  std::random_device device;
  return std::to_string(device()) + std::to_string(device());
}

std::string megabytes(std::size_t bytes) { return std::to_string(bytes >> 20) + " MB"; }

}  // namespace

UploadReceiver::UploadReceiver(fs::path folder, Limits limits) : folder_(std::move(folder)), limits_(limits) {}

UploadReceiver::~UploadReceiver() {
  std::error_code ignored;
  if (!temp_.empty()) fs::remove(temp_, ignored);
}

std::string UploadReceiver::field(const std::string& name) const {
  const auto it = fields_.find(name);
  return it == fields_.end() ? std::string() : it->second;
}

void UploadReceiver::receive(const httplib::Request& request, const httplib::ContentReader& reader) {
  // Clients that send no "Expect: 100-continue" (Cura, most scripts) get the same answer as those that do: httplib
  // refuses to read a body over the payload limit, which would otherwise look like a truncated upload.
  if (request.has_header("Content-Length") &&
      std::strtoull(request.get_header_value("Content-Length").c_str(), nullptr, 10) > limits_.max_request_bytes) {
    throw HttpError(413, "the request is larger than the upload limit (" + megabytes(limits_.max_file_bytes) + ")");
  }
  if (!request.is_multipart_form_data()) {
    reader([](const char*, std::size_t) { return true; });
    throw HttpError(400, "expected a multipart/form-data upload with a \"file\" field");
  }
  std::string part_name;
  bool in_file = false;
  bool have_file = false;
  std::string name_problem;
  std::ofstream out;
  bool too_large = false;
  const bool read = reader(
      [&](const httplib::MultipartFormData& part) {
        part_name = part.name;
        in_file = part.name == "file" && !have_file;
        if (in_file) {
          have_file = true;
          name_ = part.filename;
          name_problem = file_name_problem(name_);
          if (name_problem.empty()) {  // a bad name is refused below; its bytes are not kept
            temp_ = folder_ / (".upload-" + random_suffix());
            out.open(temp_, std::ios::binary | std::ios::trunc);
          }
        }
        return true;
      },
      [&](const char* data, std::size_t size) {
        if (in_file) {
          written_ += size;
          if (written_ > limits_.max_file_bytes) {
            too_large = true;
            return false;
          }
          if (out.is_open()) out.write(data, static_cast<std::streamsize>(size));
        } else if (fields_[part_name].size() + size <= limits_.max_field_bytes) {
          fields_[part_name].append(data, size);
        }
        return true;
      });
  const bool written_ok = !out.is_open() || static_cast<bool>(out.flush());
  out.close();
  if (too_large) {
    throw HttpError(413, "the file is larger than the upload limit (" + megabytes(limits_.max_file_bytes) + ")");
  }
  if (!read) throw HttpError(400, "the upload could not be read (truncated multipart body?)");
  if (!have_file) throw HttpError(400, "no \"file\" field in the upload");
  if (!name_problem.empty()) throw HttpError(400, "file name \"" + name_ + "\": " + name_problem);
  if (!written_ok) throw FileError(temp_.string() + ": cannot write the upload");
}

void UploadReceiver::store() {
  std::error_code error;
  fs::rename(temp_, folder_ / name_, error);
  if (error) throw FileError((folder_ / name_).string() + ": cannot store the upload: " + error.message());
  temp_.clear();
}

}  // namespace layerscan::daemon
