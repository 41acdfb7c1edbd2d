#include "layerscan/common/image_file.h"

// libjpeg's headers need size_t and FILE declared first.
#include <cstddef>
#include <cstdio>
// clang-format off
#include <jpeglib.h>
#include <jerror.h>
// clang-format on

#include <csetjmp>
#include <memory>
#include <vector>

#include "layerscan/common/error.h"

namespace layerscan {
namespace {

std::uint32_t big_endian_16(std::string_view bytes, std::size_t at) {
  return (static_cast<std::uint32_t>(static_cast<unsigned char>(bytes[at])) << 8) |
         static_cast<unsigned char>(bytes[at + 1]);
}
std::uint32_t big_endian_32(std::string_view bytes, std::size_t at) {
  return (big_endian_16(bytes, at) << 16) | big_endian_16(bytes, at + 2);
}
std::uint32_t little_endian_16(std::string_view bytes, std::size_t at) {
  return (static_cast<std::uint32_t>(static_cast<unsigned char>(bytes[at + 1])) << 8) |
         static_cast<unsigned char>(bytes[at]);
}
std::uint32_t little_endian_32(std::string_view bytes, std::size_t at) {
  return (little_endian_16(bytes, at + 2) << 16) | little_endian_16(bytes, at);
}

// The first start-of-frame marker (baseline, progressive, lossless, arithmetic: C0-CF but DHT C4, JPG C8, DAC CC).
std::optional<ImageHeader> jpeg_header(std::string_view bytes) {
  std::size_t at = 2;
  while (at + 4 <= bytes.size()) {
    if (static_cast<unsigned char>(bytes[at]) != 0xFF) return std::nullopt;
    const unsigned marker = static_cast<unsigned char>(bytes[at + 1]);
    if (marker == 0xFF) {  // fill byte
      ++at;
      continue;
    }
    if (marker == 0x01 || (marker >= 0xD0 && marker <= 0xD7)) {  // markers without a length
      at += 2;
      continue;
    }
    if (marker == 0xD9 || marker == 0xDA) return std::nullopt;  // end of image, or scan data, before any frame
    const std::size_t length = big_endian_16(bytes, at + 2);
    if (length < 2) return std::nullopt;
    if (marker >= 0xC0 && marker <= 0xCF && marker != 0xC4 && marker != 0xC8 && marker != 0xCC) {
      if (at + 9 > bytes.size() || length < 7) return std::nullopt;
      return ImageHeader{ImageFormat::kJpeg, big_endian_16(bytes, at + 7), big_endian_16(bytes, at + 5)};
    }
    at += 2 + length;
  }
  return std::nullopt;
}

std::optional<ImageHeader> png_header(std::string_view bytes) {
  if (bytes.size() < 24 || bytes.substr(12, 4) != "IHDR") return std::nullopt;
  return ImageHeader{ImageFormat::kPng, big_endian_32(bytes, 16), big_endian_32(bytes, 20)};
}

std::optional<ImageHeader> bmp_header(std::string_view bytes) {
  if (bytes.size() < 26) return std::nullopt;
  const std::uint32_t info_size = little_endian_32(bytes, 14);
  if (info_size == 12) {  // BITMAPCOREHEADER: 16-bit sizes
    return ImageHeader{ImageFormat::kBmp, little_endian_16(bytes, 18), little_endian_16(bytes, 20)};
  }
  if (info_size < 40) return std::nullopt;
  const auto width = static_cast<std::int32_t>(little_endian_32(bytes, 18));
  const auto height = static_cast<std::int32_t>(little_endian_32(bytes, 22));  // negative: rows top-down
  if (width < 0 || height == INT32_MIN) return std::nullopt;
  return ImageHeader{ImageFormat::kBmp, static_cast<std::uint32_t>(width),
                     static_cast<std::uint32_t>(height < 0 ? -height : height)};
}

// ImageWidth (256) and ImageLength (257) of the first IFD; classic TIFF only (BigTIFF is refused).
std::optional<ImageHeader> tiff_header(std::string_view bytes) {
  if (bytes.size() < 8) return std::nullopt;
  const bool little = bytes[0] == 'I';
  const auto u16 = [&](std::size_t at) { return little ? little_endian_16(bytes, at) : big_endian_16(bytes, at); };
  const auto u32 = [&](std::size_t at) { return little ? little_endian_32(bytes, at) : big_endian_32(bytes, at); };
  const std::size_t ifd = u32(4);
  if (ifd + 2 > bytes.size()) return std::nullopt;
  const std::size_t entries = u16(ifd);
  std::optional<std::uint32_t> width, height;
  for (std::size_t i = 0; i < entries; ++i) {
    const std::size_t entry = ifd + 2 + 12 * i;
    if (entry + 12 > bytes.size()) return std::nullopt;
    const std::uint32_t tag = u16(entry);
    const std::uint32_t type = u16(entry + 2);
    if (tag != 256 && tag != 257) continue;
    std::uint32_t value = 0;
    if (type == 3) {
      value = u16(entry + 8);  // SHORT
    } else if (type == 4) {
      value = u32(entry + 8);  // LONG
    } else {
      return std::nullopt;
    }
    (tag == 256 ? width : height) = value;
  }
  if (!width || !height) return std::nullopt;
  return ImageHeader{ImageFormat::kTiff, *width, *height};
}

// libjpeg reports through these: errors and data warnings end the decoding (longjmp back to decode_jpeg).
struct JpegState {
  jpeg_decompress_struct info{};
  jpeg_error_mgr manager{};
  std::jmp_buf jump{};
  char message[JMSG_LENGTH_MAX] = {};
  bool corrupt = false;  // a warning about the data, not an error
  std::vector<unsigned char> cmyk_row;
};

// OpenCV's CMYK to BGR (icvCvt_CMYK2BGR_8u_C4C3R), so that CMYK JPEGs give the pixels cv::imdecode gives.
void cmyk_to_bgr(const unsigned char* cmyk, unsigned char* bgr, std::size_t width_px) {
  for (std::size_t i = 0; i < width_px; ++i, cmyk += 4, bgr += 3) {
    const int k = cmyk[3];
    bgr[2] = static_cast<unsigned char>(k - (((255 - cmyk[0]) * k) >> 8));
    bgr[1] = static_cast<unsigned char>(k - (((255 - cmyk[1]) * k) >> 8));
    bgr[0] = static_cast<unsigned char>(k - (((255 - cmyk[2]) * k) >> 8));
  }
}

JpegState& state_of(j_common_ptr info) {
  // `manager` is not the first member: find the state through the decompress struct, which is.
  return *reinterpret_cast<JpegState*>(reinterpret_cast<jpeg_decompress_struct*>(info));
}

void on_jpeg_error(j_common_ptr info) {
  JpegState& state = state_of(info);
  (*info->err->format_message)(info, state.message);
  std::longjmp(state.jump, 1);
}

void on_jpeg_message(j_common_ptr info, int level) {
  if (level >= 0) return;  // trace messages
  const int code = info->err->msg_code;
  // Warnings about metadata leave the pixels intact; every other one means damaged or missing image data.
  if (code == JWRN_ADOBE_XFORM || code == JWRN_JFIF_MAJOR || code == JWRN_BOGUS_ICC) return;
  JpegState& state = state_of(info);
  (*info->err->format_message)(info, state.message);
  state.corrupt = true;
  std::longjmp(state.jump, 1);
}

}  // namespace

std::optional<ImageHeader> read_image_header(std::string_view bytes) {
  const auto starts = [&](std::string_view magic) { return bytes.substr(0, magic.size()) == magic; };
  if (starts("\xFF\xD8\xFF")) return jpeg_header(bytes);
  if (starts(std::string_view("\x89PNG\r\n\x1a\n", 8))) return png_header(bytes);
  if (starts("BM")) return bmp_header(bytes);
  if (starts(std::string_view("II*\0", 4)) || starts(std::string_view("MM\0*", 4))) return tiff_header(bytes);
  return std::nullopt;
}

void check_image_size(const ImageHeader& header, const std::string& origin, std::uint64_t max_pixels) {
  const std::string size = std::to_string(header.width_px) + "x" + std::to_string(header.height_px);
  if (header.width_px == 0 || header.height_px == 0) {
    throw ImageError(origin + ": the image header declares " + size + " pixels; not decoded");
  }
  if (static_cast<std::uint64_t>(header.width_px) * header.height_px > max_pixels) {
    throw ImageError(origin + ": " + size + " pixels by its header, more than the " + std::to_string(max_pixels) +
                     " a frame may have; not decoded");
  }
}

void decode_jpeg(std::string_view bytes, const std::string& origin,
                 const std::function<unsigned char*(int width_px, int height_px, int channels)>& allocate,
                 int channels) {
  // On the heap, and not changed by this frame after setjmp: nothing here is left indeterminate by a longjmp.
  const auto state = std::make_unique<JpegState>();
  jpeg_decompress_struct& info = state->info;
  info.err = jpeg_std_error(&state->manager);
  state->manager.error_exit = on_jpeg_error;
  state->manager.emit_message = on_jpeg_message;
  if (setjmp(state->jump) != 0) {
    jpeg_destroy_decompress(&info);
    if (state->corrupt) {
      std::string what = state->message;
      if (what.rfind("Corrupt JPEG data: ", 0) == 0) what.erase(0, 19);
      throw ImageError(origin + ": corrupt JPEG data (" + what + "); frame refused");
    }
    throw ImageError(origin + ": cannot decode JPEG: " + state->message);
  }
  jpeg_create_decompress(&info);
  jpeg_mem_src(&info, reinterpret_cast<const unsigned char*>(bytes.data()), static_cast<unsigned long>(bytes.size()));
  jpeg_read_header(&info, TRUE);
  const bool cmyk = info.jpeg_color_space == JCS_CMYK || info.jpeg_color_space == JCS_YCCK;
  const bool grey = !cmyk && (channels == 1 || (channels == 0 && info.num_components == 1));
  info.out_color_space = cmyk ? JCS_CMYK : grey ? JCS_GRAYSCALE : JCS_EXT_BGR;  // as OpenCV asks
  jpeg_start_decompress(&info);
  const int out_channels = cmyk ? 3 : info.output_components;
  unsigned char* pixels = nullptr;
  try {
    pixels = allocate(static_cast<int>(info.output_width), static_cast<int>(info.output_height), out_channels);
    if (cmyk) state->cmyk_row.resize(static_cast<std::size_t>(info.output_width) * 4);
  } catch (...) {
    jpeg_destroy_decompress(&info);
    throw;
  }
  const std::size_t row_bytes = static_cast<std::size_t>(info.output_width) * out_channels;
  while (info.output_scanline < info.output_height) {
    unsigned char* out = pixels + row_bytes * info.output_scanline;
    JSAMPROW row = cmyk ? state->cmyk_row.data() : out;
    jpeg_read_scanlines(&info, &row, 1);
    if (cmyk) cmyk_to_bgr(row, out, info.output_width);
  }
  jpeg_finish_decompress(&info);  // reads on to the end marker: junk before it is reported here
  jpeg_destroy_decompress(&info);
}

}  // namespace layerscan
