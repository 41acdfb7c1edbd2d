// Image files before and while they are decoded, without OpenCV (which has no header-only read and only warns on
// stderr about corrupt JPEG data): the size from the header, so an oversize frame is refused before gigabytes are
// allocated, and a JPEG decoder that turns libjpeg's corrupt-data warnings into errors naming the file.
//
//   const auto header = read_image_header(bytes);          // nullopt: not a JPEG, PNG, BMP or TIFF header
//   check_image_size(*header, origin);                      // ImageError naming `origin` for an absurd size
//   decode_jpeg(bytes, origin, [&](int w, int h, int channels) { return buffer_for(w, h, channels); });
// image_codec.h decodes and encodes whole images with these.
#pragma once

#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <string_view>

namespace layerscan {

enum class ImageFormat : std::uint8_t { kJpeg, kPng, kBmp, kTiff };

struct ImageHeader {
  ImageFormat format = ImageFormat::kJpeg;
  std::uint32_t width_px = 0;
  std::uint32_t height_px = 0;
};

// The format (by its magic bytes, not the file name) and the size its header declares: JPEG's SOF marker, PNG's
// IHDR, the BMP info header, TIFF's first IFD. nullopt when the bytes start with none of these or the header is
// cut short or malformed.
std::optional<ImageHeader> read_image_header(std::string_view bytes);

// 100 megapixels (300 MB as BGR): far beyond any camera a scanner uses, far below what a hostile header asks.
inline constexpr std::uint64_t kMaxImagePixels = 100'000'000;

// Throws ImageError naming `origin` when the header's size is 0 or beyond `max_pixels`, before anything is
// decoded ("huge.png: 20000x20000 pixels by its header, more than the 100000000 a frame may have; not decoded").
// Callers compare the header with the size they expect themselves.
void check_image_size(const ImageHeader& header, const std::string& origin, std::uint64_t max_pixels = kMaxImagePixels);

// Decodes a JPEG with libjpeg into memory from `allocate(width, height, channels)`, which is called once the
// header is read and returns where the rows go (width * channels bytes each, contiguous; it may throw to refuse
// the size). `channels` 0 keeps the file's: grey JPEGs give 1 channel, colour ones 3 in BGR order; 1 asks for grey
// and 3 for BGR (as cv::IMREAD_GRAYSCALE and IMREAD_COLOR). CMYK and YCCK JPEGs always give BGR, converted as
// OpenCV does. The pixels are those cv::imdecode gives. Throws ImageError naming `origin` for errors and for
// corrupt data (libjpeg's warnings: missing or extraneous data, bad codes; metadata-only warnings are tolerated).
void decode_jpeg(std::string_view bytes, const std::string& origin,
                 const std::function<unsigned char*(int width_px, int height_px, int channels)>& allocate,
                 int channels = 0);

}  // namespace layerscan
