#include "layerscan/inspect/frames.h"

#include <algorithm>
#include <opencv2/imgproc.hpp>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_codec.h"
#include "layerscan/common/image_file.h"
#include "layerscan/common/natural_sort.h"

namespace layerscan::inspect {

std::vector<std::filesystem::path> list_scan_frames(const std::filesystem::path& folder) {
  auto files = list_files_naturally(folder, {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff"});
  if (files.empty()) throw FileError(folder.string() + ": no image files (.jpg, .png, .bmp, .tif) in this folder");
  return files;
}

FramePairing pair_frames(const std::filesystem::path& reference_folder, std::size_t reference_total,
                         const std::filesystem::path& scan_folder, std::size_t scan_total, bool allow_mismatch) {
  FramePairing pairing;
  pairing.reference_total = reference_total;
  pairing.scan_total = scan_total;
  pairing.count = std::min(reference_total, scan_total);
  if (reference_total != scan_total) {
    pairing.mismatch = "reference " + reference_folder.string() + " has " + std::to_string(reference_total) +
                       " frames, scan " + scan_folder.string() + " has " + std::to_string(scan_total);
    if (!allow_mismatch) {
      throw DataError(pairing.mismatch +
                      ": frames pair by step, so the counts must agree (use --allow-count-mismatch to use the "
                      "first " +
                      std::to_string(pairing.count) + ")");
    }
    pairing.mismatch += "; used the first " + std::to_string(pairing.count) + " of each";
  }
  return pairing;
}

namespace {

bool ends_with_jpeg_end_marker(const std::string& bytes) {
  // Some encoders pad after EOI; accept the marker within the last few bytes.
  const std::size_t tail = std::min<std::size_t>(bytes.size(), 32);
  for (std::size_t i = bytes.size() - tail; i + 1 < bytes.size(); ++i) {
    if (static_cast<unsigned char>(bytes[i]) == 0xFF && static_cast<unsigned char>(bytes[i + 1]) == 0xD9) return true;
  }
  return false;
}

}  // namespace

cv::Mat load_frame(const std::filesystem::path& file, cv::Size expected_size) {
  std::string bytes;
  try {
    bytes = read_file(file);
  } catch (const FileError& error) {
    throw ImageError(error.what());
  }
  if (bytes.empty()) throw ImageError(file.string() + ": empty file");
  // The size from the header first: a 20000 x 20000 frame is refused without decoding 1.2 GB.
  const auto header = read_image_header(bytes);
  if (!header) {
    throw ImageError(file.string() + ": not a readable image (no JPEG, PNG, BMP or TIFF header, or a damaged one)");
  }
  check_image_size(*header, file.string());
  const cv::Size header_size(static_cast<int>(header->width_px), static_cast<int>(header->height_px));
  if (!expected_size.empty() && header_size != expected_size) {
    throw ImageError(file.string() + ": frame is " + std::to_string(header_size.width) + "x" +
                     std::to_string(header_size.height) + ", expected " + std::to_string(expected_size.width) + "x" +
                     std::to_string(expected_size.height) + " like the other frames");
  }
  const bool is_jpeg = header->format == ImageFormat::kJpeg;
  if (is_jpeg && !ends_with_jpeg_end_marker(bytes)) {
    throw ImageError(file.string() + ": truncated JPEG (no end-of-image marker)");
  }
  if (header->format == ImageFormat::kPng && bytes.find("IEND") == std::string::npos) {
    throw ImageError(file.string() + ": truncated PNG (no IEND)");
  }

  // Corrupt data is an error naming the file (OpenCV's imgcodecs only warned on stderr).
  cv::Mat frame = decode_image(bytes, file.string(), ImageRead::kUnchanged);
  if (frame.depth() != CV_8U) {
    throw ImageError(file.string() + ": unsupported pixel depth (8-bit grey or colour images are expected)");
  }
  if (frame.channels() == 4) {
    cv::Mat bgr;
    cv::cvtColor(frame, bgr, cv::COLOR_BGRA2BGR);
    frame = bgr;
  } else if (frame.channels() != 1 && frame.channels() != 3) {
    throw ImageError(file.string() + ": unsupported channel count " + std::to_string(frame.channels()));
  }
  if (!expected_size.empty() && frame.size() != expected_size) {
    throw ImageError(file.string() + ": frame is " + std::to_string(frame.cols) + "x" + std::to_string(frame.rows) +
                     ", expected " + std::to_string(expected_size.width) + "x" + std::to_string(expected_size.height) +
                     " like the other frames");
  }
  return frame;
}

}  // namespace layerscan::inspect
