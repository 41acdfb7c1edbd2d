// Image files to and from cv::Mat without OpenCV's imgcodecs (which links GDAL, poppler, HDF5, ... and makes every
// start of the program slow): JPEG (libjpeg), PNG (libpng), BMP (uncompressed, by hand) and TIFF (libtiff).
// Pixels are those cv::imdecode / cv::imread give, and files written here read back identically with cv::imread.
//
//   const cv::Mat frame = decode_image(bytes, "scan/step_001.png", ImageRead::kColour);  // ImageError naming it
//   write_image_file("out/measured.tiff", height_map_mm);  // atomically; the format from the extension
//   const std::string jpeg = encode_jpeg(frame, 90);
#pragma once

#include <filesystem>
#include <opencv2/core.hpp>
#include <string>
#include <string_view>

namespace layerscan {

// What decode_image returns, as cv::IMREAD_UNCHANGED, cv::IMREAD_COLOR and cv::IMREAD_GRAYSCALE.
enum class ImageRead {
  kUnchanged,  // the file's own channels (1, 3 BGR or 4 BGRA) and depth (8-bit, 16-bit, float32 for TIFF)
  kColour,     // 8-bit BGR
  kGrey,       // 8-bit grey
};

// Decodes a JPEG, PNG, BMP or TIFF (told apart by their magic bytes). The size is checked from the header first
// (check_image_size), and corrupt or truncated data is an error: throws ImageError naming `origin`, never
// returns an empty Mat.
cv::Mat decode_image(std::string_view bytes, const std::string& origin, ImageRead mode = ImageRead::kUnchanged);

// Reads and decodes a file (ImageError naming it when it cannot be read or decoded).
cv::Mat read_image_file(const std::filesystem::path& path, ImageRead mode = ImageRead::kUnchanged);

// Encoders; throw ImageError (naming `origin`) for a Mat they cannot store.
// JPEG: 8-bit grey or BGR, quality 1-100 (baseline, 4:2:0, as cv::imencode with IMWRITE_JPEG_QUALITY).
std::string encode_jpeg(const cv::Mat& image, int quality = 95, const std::string& origin = "JPEG");
// PNG: 8- or 16-bit grey, BGR or BGRA; zlib level 0-9.
std::string encode_png(const cv::Mat& image, int compression = 1, const std::string& origin = "PNG");
// TIFF: 8- or 16-bit grey, BGR or BGRA, or float32 grey (height maps); LZW-compressed.
std::string encode_tiff(const cv::Mat& image, const std::string& origin = "TIFF");
// BMP: 8-bit grey (with a grey palette) or BGR, uncompressed.
std::string encode_bmp(const cv::Mat& image, const std::string& origin = "BMP");

// Encodes by the extension of `path` (.jpg/.jpeg, .png, .tif/.tiff, .bmp) and writes the file atomically
// (write_file_atomically). Throws ImageError for another extension, FileError when it cannot be written.
void write_image_file(const std::filesystem::path& path, const cv::Mat& image, int jpeg_quality = 95);

}  // namespace layerscan
