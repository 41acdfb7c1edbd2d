// Snapshot folders: listing the frames of a stepped scan, pairing them with the reference scan, and loading
// them with checks that name the file (missing, empty, unreadable, truncated, wrong size).
#pragma once

#include <filesystem>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

namespace layerscan::inspect {

// Image files (.jpg .jpeg .png .bmp .tif .tiff) of a folder in natural order of their names: the order in which
// a scan's frames pair with its reference (frame i of both was taken at step i). Throws FileError when the
// folder is missing or holds no images.
std::vector<std::filesystem::path> list_scan_frames(const std::filesystem::path& folder);

struct FramePairing {
  std::size_t count = 0;  // frames used from each folder
  std::size_t reference_total = 0;
  std::size_t scan_total = 0;
  std::string mismatch;  // empty when the counts agree; otherwise what was cut
};

// Pairs frames by step. A count mismatch throws DataError naming both folders and counts, unless
// `allow_mismatch`, in which case the common prefix is used and the mismatch is reported in `mismatch`.
FramePairing pair_frames(const std::filesystem::path& reference_folder, std::size_t reference_total,
                         const std::filesystem::path& scan_folder, std::size_t scan_total, bool allow_mismatch);

// Loads a frame as 8-bit BGR or grey. Throws ImageError naming the file when it is missing, empty, not a JPEG, PNG,
// BMP or TIFF image, truncated (JPEG without its end marker, PNG without IEND), a JPEG with corrupt data, larger
// than kMaxImagePixels or, when expected_size is not empty, of a different size; the size is read from the header,
// before decoding.
cv::Mat load_frame(const std::filesystem::path& file, cv::Size expected_size = {});

}  // namespace layerscan::inspect
