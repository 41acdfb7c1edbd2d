// The image codecs of image_codec.h: JPEG through image_file.h's libjpeg decoder and libjpeg's compressor, PNG
// through libpng, TIFF through libtiff (in memory), BMP by hand. Each decoder mirrors what OpenCV's imgcodecs
// gives for IMREAD_UNCHANGED, IMREAD_COLOR and IMREAD_GRAYSCALE.
#include "layerscan/common/image_codec.h"

// libjpeg's headers need size_t and FILE declared first.
#include <cstddef>
#include <cstdio>
// clang-format off
#include <jpeglib.h>
#include <jerror.h>
// clang-format on
#include <png.h>
#include <tiffio.h>

#include <algorithm>
#include <cctype>
#include <csetjmp>
#include <cstdarg>
#include <cstring>
#include <memory>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/image_file.h"

namespace layerscan {
namespace {

// OpenCV's grey from BGR(A) in imgcodecs (icvCvt_BGR2Gray_8u_C3C1R: 14-bit weights, rounded), which is not
// quite cv::cvtColor's.
cv::Mat bgr_to_grey(const cv::Mat& image) {
  constexpr int kShift = 14;
  constexpr int kRed = static_cast<int>(0.299 * (1 << kShift) + 0.5);
  constexpr int kGreen = static_cast<int>(0.587 * (1 << kShift) + 0.5);
  constexpr int kBlue = (1 << kShift) - kRed - kGreen;
  cv::Mat grey(image.size(), CV_8UC1);
  const int channels = image.channels();
  for (int row = 0; row < image.rows; ++row) {
    const unsigned char* in = image.ptr(row);
    unsigned char* out = grey.ptr(row);
    for (int x = 0; x < image.cols; ++x, in += channels) {
      out[x] =
          static_cast<unsigned char>((in[0] * kBlue + in[1] * kGreen + in[2] * kRed + (1 << (kShift - 1))) >> kShift);
    }
  }
  return grey;
}

// The channels and depth a decoder was asked for, from the file's own (`channels`, `depth`).
cv::Mat convert_for(cv::Mat image, ImageRead mode) {
  if (mode == ImageRead::kUnchanged) return image;
  if (image.depth() == CV_16U) {
    image.convertTo(image, CV_8U, 1.0 / 256);
  } else if (image.depth() != CV_8U) {
    image.convertTo(image, CV_8U);
  }
  const int wanted = mode == ImageRead::kGrey ? 1 : 3;
  if (image.channels() == wanted) return image;
  cv::Mat converted;
  if (wanted == 1) {
    converted = bgr_to_grey(image);
  } else if (image.channels() == 1) {
    cv::cvtColor(image, converted, cv::COLOR_GRAY2BGR);
  } else {
    cv::cvtColor(image, converted, cv::COLOR_BGRA2BGR);
  }
  return converted;
}

// ---------------------------------------------------------------------------------------------------------- JPEG

cv::Mat decode_jpeg_image(std::string_view bytes, const std::string& origin, ImageRead mode) {
  cv::Mat image;
  const int channels = mode == ImageRead::kGrey ? 1 : mode == ImageRead::kColour ? 3 : 0;
  decode_jpeg(
      bytes, origin,
      [&](int width, int height, int out_channels) {
        image.create(height, width, CV_8UC(out_channels));
        return image.data;
      },
      channels);
  return convert_for(image, mode);  // a CMYK JPEG asked for grey
}

struct JpegEncoder {
  jpeg_compress_struct info{};
  jpeg_error_mgr manager{};
  std::jmp_buf jump{};
  char message[JMSG_LENGTH_MAX] = {};
  unsigned char* output = nullptr;
  unsigned long output_size = 0;
};

void on_jpeg_encode_error(j_common_ptr info) {
  auto& encoder = *reinterpret_cast<JpegEncoder*>(reinterpret_cast<jpeg_compress_struct*>(info));
  (*info->err->format_message)(info, encoder.message);
  std::longjmp(encoder.jump, 1);
}

// ----------------------------------------------------------------------------------------------------------- PNG

struct PngReader {
  std::string_view bytes;
  std::size_t at = 0;
  std::string message;
};

void read_png_bytes(png_structp png, png_bytep out, png_size_t length) {
  auto& reader = *static_cast<PngReader*>(png_get_io_ptr(png));
  if (reader.bytes.size() - reader.at < length) png_error(png, "truncated PNG data");
  std::memcpy(out, reader.bytes.data() + reader.at, length);
  reader.at += length;
}

void on_png_error(png_structp png, png_const_charp message) {
  auto* reader = static_cast<std::string*>(png_get_error_ptr(png));
  *reader = message;
  png_longjmp(png, 1);
}

void on_png_warning(png_structp, png_const_charp) {}

// The decoding state, on the heap: nothing in decode_png's frame changes after setjmp.
struct PngDecode {
  PngReader reader;
  std::string error;
  png_structp png = nullptr;
  png_infop info = nullptr;
  cv::Mat image;
  std::vector<png_bytep> rows;
  ~PngDecode() { png_destroy_read_struct(&png, info ? &info : nullptr, nullptr); }
};

// As OpenCV's PngDecoder: the channels by colour type (palette and tRNS give alpha only when unchanged), 16 bits
// kept only when unchanged, BGR order, grey from colour by libpng's 0.299/0.587 weights.
int png_channels(int colour_type, bool transparency, ImageRead mode) {
  if (mode == ImageRead::kGrey) return 1;
  if (mode == ImageRead::kColour) return 3;
  if (colour_type == PNG_COLOR_TYPE_RGB_ALPHA || colour_type == PNG_COLOR_TYPE_GRAY_ALPHA) return 4;
  if (colour_type == PNG_COLOR_TYPE_PALETTE) return transparency ? 4 : 3;
  if (colour_type == PNG_COLOR_TYPE_RGB) return 3;
  return 1;
}

void set_png_transforms(png_structp png, int colour_type, int bit_depth, int channels, bool sixteen) {
  if (bit_depth == 16) sixteen ? png_set_swap(png) : png_set_strip_16(png);
  if (channels < 4) {
    png_set_strip_alpha(png);
  } else {
    png_set_tRNS_to_alpha(png);
  }
  if (colour_type == PNG_COLOR_TYPE_PALETTE) png_set_palette_to_rgb(png);
  const bool colour_file = (colour_type & PNG_COLOR_MASK_COLOR) != 0;
  if (!colour_file && bit_depth < 8) png_set_expand_gray_1_2_4_to_8(png);
  if (colour_file && channels >= 3) {
    png_set_bgr(png);
  } else if (channels >= 3) {
    png_set_gray_to_rgb(png);
  } else if (colour_file) {
    png_set_rgb_to_gray(png, 1, 0.299, 0.587);
  }
  png_set_interlace_handling(png);
}

cv::Mat decode_png(std::string_view bytes, const std::string& origin, ImageRead mode) {
  const auto state = std::make_unique<PngDecode>();
  state->reader.bytes = bytes;
  state->png = png_create_read_struct(PNG_LIBPNG_VER_STRING, &state->error, on_png_error, on_png_warning);
  if (!state->png) throw ImageError(origin + ": cannot decode PNG: out of memory");
  state->info = png_create_info_struct(state->png);
  if (!state->info) throw ImageError(origin + ": cannot decode PNG: out of memory");
  if (setjmp(png_jmpbuf(state->png)) != 0) {
    throw ImageError(origin + ": cannot decode PNG (" + state->error + "); damaged or truncated");
  }
  png_set_read_fn(state->png, &state->reader, read_png_bytes);
  png_read_info(state->png, state->info);
  const int colour_type = png_get_color_type(state->png, state->info);
  const int bit_depth = png_get_bit_depth(state->png, state->info);
  const bool transparency = png_get_valid(state->png, state->info, PNG_INFO_tRNS) != 0;
  const int channels = png_channels(colour_type, transparency, mode);
  const bool sixteen = bit_depth == 16 && mode == ImageRead::kUnchanged;
  set_png_transforms(state->png, colour_type, bit_depth, channels, sixteen);
  png_read_update_info(state->png, state->info);
  const int width = static_cast<int>(png_get_image_width(state->png, state->info));
  const int height = static_cast<int>(png_get_image_height(state->png, state->info));
  state->image.create(height, width, CV_MAKETYPE(sixteen ? CV_16U : CV_8U, channels));
  if (png_get_rowbytes(state->png, state->info) != state->image.cols * state->image.elemSize()) {
    png_error(state->png, "unexpected row size after conversion");
  }
  state->rows.resize(static_cast<std::size_t>(height));
  for (int row = 0; row < height; ++row) state->rows[row] = state->image.ptr(row);
  png_read_image(state->png, state->rows.data());
  png_read_end(state->png, nullptr);
  return state->image;
}

struct PngEncode {
  std::string out;
  std::string error;
  png_structp png = nullptr;
  png_infop info = nullptr;
  std::vector<png_bytep> rows;
  ~PngEncode() { png_destroy_write_struct(&png, info ? &info : nullptr); }
};

void write_png_bytes(png_structp png, png_bytep data, png_size_t length) {
  static_cast<std::string*>(png_get_io_ptr(png))->append(reinterpret_cast<const char*>(data), length);
}

void flush_png(png_structp) {}

// ----------------------------------------------------------------------------------------------------------- BMP

std::uint32_t le32(std::string_view bytes, std::size_t at) {
  std::uint32_t value = 0;
  for (int i = 3; i >= 0; --i) value = (value << 8) | static_cast<unsigned char>(bytes[at + i]);
  return value;
}
std::uint32_t le16(std::string_view bytes, std::size_t at) {
  return static_cast<unsigned char>(bytes[at]) |
         (static_cast<std::uint32_t>(static_cast<unsigned char>(bytes[at + 1])) << 8);
}

constexpr std::uint32_t kBmpRgb = 0;
constexpr std::uint32_t kBmpBitfields = 3;

struct BmpLayout {
  std::uint32_t data_offset = 0;
  std::int32_t width = 0;
  std::int32_t height = 0;  // negative: rows top-down
  std::uint32_t bits = 0;
  std::uint32_t compression = 0;
  std::uint32_t alpha_mask = 0;
  std::vector<cv::Vec3b> palette;  // BGR
};

BmpLayout read_bmp_layout(std::string_view bytes, const std::string& origin) {
  if (bytes.size() < 54) throw ImageError(origin + ": truncated BMP header");
  BmpLayout layout;
  layout.data_offset = le32(bytes, 10);
  const std::uint32_t info_size = le32(bytes, 14);
  if (info_size < 40) throw ImageError(origin + ": unsupported BMP (an OS/2 header; Windows BMPs are expected)");
  layout.width = static_cast<std::int32_t>(le32(bytes, 18));
  layout.height = static_cast<std::int32_t>(le32(bytes, 22));
  layout.bits = le16(bytes, 28);
  layout.compression = le32(bytes, 30);
  const bool supported =
      (layout.compression == kBmpRgb && (layout.bits == 8 || layout.bits == 24 || layout.bits == 32)) ||
      (layout.compression == kBmpBitfields && layout.bits == 32);
  if (!supported) {
    throw ImageError(origin + ": unsupported BMP (" + std::to_string(layout.bits) + "-bit, compression " +
                     std::to_string(layout.compression) + "; uncompressed 8, 24 or 32-bit BMPs are read)");
  }
  if (layout.compression == kBmpBitfields) {
    // The masks follow a 40-byte header, or are part of a V4/V5 one; only BGRA byte order is read.
    if (bytes.size() < 14 + 40 + 12) throw ImageError(origin + ": truncated BMP header");
    const bool bgra = le32(bytes, 54) == 0x00FF0000 && le32(bytes, 58) == 0x0000FF00 && le32(bytes, 62) == 0x000000FF;
    if (!bgra) throw ImageError(origin + ": unsupported BMP (32-bit with colour masks other than BGRA)");
    if (info_size >= 56 && bytes.size() >= 70) layout.alpha_mask = le32(bytes, 66);
  }
  if (layout.bits == 8) {
    std::uint32_t colours = le32(bytes, 46);
    if (colours == 0 || colours > 256) colours = 256;
    const std::size_t at = 14 + info_size;
    if (at + 4 * colours > bytes.size()) throw ImageError(origin + ": truncated BMP palette");
    for (std::uint32_t i = 0; i < colours; ++i) {
      layout.palette.emplace_back(static_cast<unsigned char>(bytes[at + 4 * i]),
                                  static_cast<unsigned char>(bytes[at + 4 * i + 1]),
                                  static_cast<unsigned char>(bytes[at + 4 * i + 2]));
    }
  }
  return layout;
}

cv::Mat decode_bmp(std::string_view bytes, const std::string& origin, ImageRead mode) {
  const BmpLayout layout = read_bmp_layout(bytes, origin);
  const int width = layout.width;
  const int height = layout.height < 0 ? -layout.height : layout.height;
  const std::size_t stride = (static_cast<std::size_t>(width) * layout.bits / 8 + 3) / 4 * 4;
  if (layout.data_offset > bytes.size() ||
      (bytes.size() - layout.data_offset) / stride < static_cast<std::size_t>(height)) {
    throw ImageError(origin + ": truncated BMP (the pixel data is shorter than " + std::to_string(width) + "x" +
                     std::to_string(height) + " pixels need)");
  }
  const bool grey_palette = std::all_of(layout.palette.begin(), layout.palette.end(),
                                        [](const cv::Vec3b& c) { return c[0] == c[1] && c[1] == c[2]; });
  const int channels = layout.bits == 8 ? (grey_palette ? 1 : 3) : layout.alpha_mask != 0 ? 4 : 3;
  cv::Mat image(height, width, CV_8UC(channels));
  for (int row = 0; row < height; ++row) {
    const int source_row = layout.height < 0 ? row : height - 1 - row;
    const auto* in = reinterpret_cast<const unsigned char*>(bytes.data()) + layout.data_offset + stride * source_row;
    unsigned char* out = image.ptr(row);
    for (int x = 0; x < width; ++x) {
      if (layout.bits == 8) {
        const cv::Vec3b colour = in[x] < layout.palette.size() ? layout.palette[in[x]] : cv::Vec3b();
        if (channels == 1) {
          out[x] = colour[0];
        } else {
          std::memcpy(out + 3 * x, colour.val, 3);
        }
      } else {
        const int step = static_cast<int>(layout.bits / 8);
        std::memcpy(out + channels * x, in + step * x, channels);
      }
    }
  }
  return convert_for(image, mode);
}

// ---------------------------------------------------------------------------------------------------------- TIFF

// A TIFF in memory for libtiff's client procedures: read from `bytes`, or written into `out`.
struct TiffMemory {
  std::string_view bytes;
  std::string out;
  std::size_t at = 0;
  bool writing = false;
  std::string error;
  std::size_t size() const { return writing ? out.size() : bytes.size(); }
};

tmsize_t tiff_read(thandle_t handle, void* data, tmsize_t length) {
  auto& memory = *static_cast<TiffMemory*>(handle);
  const std::size_t available = memory.at < memory.size() ? memory.size() - memory.at : 0;
  const std::size_t count = std::min<std::size_t>(available, static_cast<std::size_t>(length));
  std::memcpy(data, (memory.writing ? memory.out.data() : memory.bytes.data()) + memory.at, count);
  memory.at += count;
  return static_cast<tmsize_t>(count);
}

tmsize_t tiff_write(thandle_t handle, void* data, tmsize_t length) {
  auto& memory = *static_cast<TiffMemory*>(handle);
  if (!memory.writing) return 0;
  const auto count = static_cast<std::size_t>(length);
  if (memory.out.size() < memory.at + count) memory.out.resize(memory.at + count);
  std::memcpy(memory.out.data() + memory.at, data, count);
  memory.at += count;
  return length;
}

toff_t tiff_seek(thandle_t handle, toff_t offset, int whence) {
  auto& memory = *static_cast<TiffMemory*>(handle);
  const std::size_t base = whence == SEEK_CUR ? memory.at : whence == SEEK_END ? memory.size() : 0;
  memory.at = base + static_cast<std::size_t>(offset);
  return memory.at;
}

int tiff_close(thandle_t) { return 0; }
toff_t tiff_size(thandle_t handle) { return static_cast<TiffMemory*>(handle)->size(); }
int tiff_map(thandle_t, void**, toff_t*) { return 0; }
void tiff_unmap(thandle_t, void*, toff_t) {}

int on_tiff_error(TIFF*, void* user, const char*, const char* format, va_list arguments) {
  char message[512];
  std::vsnprintf(message, sizeof(message), format, arguments);
  auto& memory = *static_cast<TiffMemory*>(user);
  if (memory.error.empty()) memory.error = message;
  return 1;
}

int on_tiff_warning(TIFF*, void*, const char*, const char*, va_list) { return 1; }

using TiffHandle = std::unique_ptr<TIFF, void (*)(TIFF*)>;

TiffHandle open_tiff(TiffMemory& memory, const char* mode, const std::string& origin) {
  TIFFOpenOptions* options = TIFFOpenOptionsAlloc();
  TIFFOpenOptionsSetErrorHandlerExtR(options, on_tiff_error, &memory);
  TIFFOpenOptionsSetWarningHandlerExtR(options, on_tiff_warning, &memory);
  TIFF* tiff = TIFFClientOpenExt(origin.c_str(), mode, &memory, tiff_read, tiff_write, tiff_seek, tiff_close, tiff_size,
                                 tiff_map, tiff_unmap, options);
  TIFFOpenOptionsFree(options);
  return TiffHandle(tiff, TIFFClose);
}

std::string tiff_problem(const TiffMemory& memory) { return memory.error.empty() ? "damaged" : memory.error; }

// Strips of 8- or 16-bit grey, RGB or RGBA, or float32 grey, as they are stored; anything else through libtiff's
// RGBA reader (8-bit).
cv::Mat decode_tiff_strips(TIFF* tiff, TiffMemory& memory, const std::string& origin, int width, int height) {
  std::uint16_t bits = 1, samples = 1, format = SAMPLEFORMAT_UINT, planar = PLANARCONFIG_CONTIG, photometric = 0;
  TIFFGetFieldDefaulted(tiff, TIFFTAG_BITSPERSAMPLE, &bits);
  TIFFGetFieldDefaulted(tiff, TIFFTAG_SAMPLESPERPIXEL, &samples);
  TIFFGetFieldDefaulted(tiff, TIFFTAG_SAMPLEFORMAT, &format);
  TIFFGetFieldDefaulted(tiff, TIFFTAG_PLANARCONFIG, &planar);
  TIFFGetField(tiff, TIFFTAG_PHOTOMETRIC, &photometric);
  const bool grey = photometric == PHOTOMETRIC_MINISBLACK && samples == 1;
  const bool rgb = photometric == PHOTOMETRIC_RGB && (samples == 3 || samples == 4);
  const bool integer = format == SAMPLEFORMAT_UINT && (bits == 8 || bits == 16);
  const bool real = format == SAMPLEFORMAT_IEEEFP && bits == 32 && grey;
  cv::Mat image;
  if (!TIFFIsTiled(tiff) && planar == PLANARCONFIG_CONTIG && (grey || rgb) && (integer || real)) {
    const int depth = real ? CV_32F : bits == 16 ? CV_16U : CV_8U;
    image.create(height, width, CV_MAKETYPE(depth, samples));
    const std::size_t row_bytes = image.cols * image.elemSize();
    std::vector<unsigned char> strip(static_cast<std::size_t>(TIFFStripSize(tiff)));
    std::uint32_t rows_per_strip = static_cast<std::uint32_t>(height);
    TIFFGetFieldDefaulted(tiff, TIFFTAG_ROWSPERSTRIP, &rows_per_strip);
    rows_per_strip = std::max<std::uint32_t>(1, std::min<std::uint32_t>(rows_per_strip, height));
    for (int row = 0; row < height; row += static_cast<int>(rows_per_strip)) {
      const tstrip_t index = TIFFComputeStrip(tiff, static_cast<std::uint32_t>(row), 0);
      const int rows = std::min<int>(static_cast<int>(rows_per_strip), height - row);
      if (TIFFReadEncodedStrip(tiff, index, strip.data(), static_cast<tmsize_t>(row_bytes * rows)) < 0) {
        throw ImageError(origin + ": cannot decode TIFF (" + tiff_problem(memory) + "); damaged or truncated");
      }
      for (int r = 0; r < rows; ++r) std::memcpy(image.ptr(row + r), strip.data() + row_bytes * r, row_bytes);
    }
    if (samples >= 3) cv::cvtColor(image, image, samples == 3 ? cv::COLOR_RGB2BGR : cv::COLOR_RGBA2BGRA);
    return image;
  }
  if (!(bits <= 8 && format == SAMPLEFORMAT_UINT)) {
    throw ImageError(origin + ": unsupported TIFF (" + std::to_string(samples) + " samples of " + std::to_string(bits) +
                     " bits, format " + std::to_string(format) + ")");
  }
  cv::Mat rgba(height, width, CV_8UC4);
  if (!TIFFReadRGBAImageOriented(tiff, static_cast<std::uint32_t>(width), static_cast<std::uint32_t>(height),
                                 reinterpret_cast<std::uint32_t*>(rgba.data), ORIENTATION_TOPLEFT, 0)) {
    throw ImageError(origin + ": cannot decode TIFF (" + tiff_problem(memory) + "); damaged or truncated");
  }
  cv::cvtColor(rgba, image, samples == 4 ? cv::COLOR_RGBA2BGRA : cv::COLOR_RGBA2BGR);
  return image;
}

cv::Mat decode_tiff(std::string_view bytes, const std::string& origin, ImageRead mode) {
  TiffMemory memory;
  memory.bytes = bytes;
  const TiffHandle tiff = open_tiff(memory, "rm", origin);
  if (!tiff) throw ImageError(origin + ": cannot decode TIFF (" + tiff_problem(memory) + ")");
  std::uint32_t width = 0, height = 0;
  TIFFGetField(tiff.get(), TIFFTAG_IMAGEWIDTH, &width);
  TIFFGetField(tiff.get(), TIFFTAG_IMAGELENGTH, &height);
  check_image_size(ImageHeader{ImageFormat::kTiff, width, height}, origin);
  return convert_for(decode_tiff_strips(tiff.get(), memory, origin, static_cast<int>(width), static_cast<int>(height)),
                     mode);
}

std::string lower_extension(const std::filesystem::path& path) {
  std::string extension = path.extension().string();
  std::transform(extension.begin(), extension.end(), extension.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return extension;
}

void require(bool condition, const std::string& origin, const char* format, const cv::Mat& image) {
  if (!condition) {
    throw ImageError(origin + ": cannot store a " + std::to_string(image.cols) + "x" + std::to_string(image.rows) +
                     " image of " + std::to_string(image.channels()) + " channels, depth " +
                     std::to_string(image.depth()) + " as " + format);
  }
}

}  // namespace

cv::Mat decode_image(std::string_view bytes, const std::string& origin, ImageRead mode) {
  if (bytes.empty()) throw ImageError(origin + ": empty file");
  const auto header = read_image_header(bytes);
  if (!header) {
    throw ImageError(origin + ": not a readable image (no JPEG, PNG, BMP or TIFF header, or a damaged one)");
  }
  check_image_size(*header, origin);
  cv::Mat image;
  try {
    switch (header->format) {
      case ImageFormat::kJpeg:
        image = decode_jpeg_image(bytes, origin, mode);
        break;
      case ImageFormat::kPng:
        image = decode_png(bytes, origin, mode);
        break;
      case ImageFormat::kBmp:
        image = decode_bmp(bytes, origin, mode);
        break;
      case ImageFormat::kTiff:
        image = decode_tiff(bytes, origin, mode);
        break;
    }
  } catch (const cv::Exception& error) {
    throw ImageError(origin + ": cannot decode the image: " + error.what());
  }
  if (image.empty()) throw ImageError(origin + ": not a readable image");
  return image;
}

cv::Mat read_image_file(const std::filesystem::path& path, ImageRead mode) {
  std::string bytes;
  try {
    bytes = read_file(path);
  } catch (const FileError& error) {
    throw ImageError(error.what());
  }
  return decode_image(bytes, path.string(), mode);
}

std::string encode_jpeg(const cv::Mat& image, int quality, const std::string& origin) {
  require(!image.empty() && image.depth() == CV_8U &&
              (image.channels() == 1 || image.channels() == 3 || image.channels() == 4),
          origin, "JPEG", image);
  cv::Mat pixels = image;
  if (image.channels() == 4) cv::cvtColor(image, pixels, cv::COLOR_BGRA2BGR);
  if (!pixels.isContinuous()) pixels = pixels.clone();
  const auto encoder = std::make_unique<JpegEncoder>();
  jpeg_compress_struct& info = encoder->info;
  info.err = jpeg_std_error(&encoder->manager);
  encoder->manager.error_exit = on_jpeg_encode_error;
  if (setjmp(encoder->jump) != 0) {
    jpeg_destroy_compress(&info);
    std::free(encoder->output);
    throw ImageError(origin + ": cannot encode JPEG: " + encoder->message);
  }
  jpeg_create_compress(&info);
  jpeg_mem_dest(&info, &encoder->output, &encoder->output_size);
  info.image_width = static_cast<JDIMENSION>(pixels.cols);
  info.image_height = static_cast<JDIMENSION>(pixels.rows);
  info.input_components = pixels.channels();
  info.in_color_space = pixels.channels() == 1 ? JCS_GRAYSCALE : JCS_EXT_BGR;
  jpeg_set_defaults(&info);
  jpeg_set_quality(&info, std::clamp(quality, 1, 100), TRUE);  // baseline tables, as OpenCV's encoder
  jpeg_start_compress(&info, TRUE);
  while (info.next_scanline < info.image_height) {
    JSAMPROW row = pixels.ptr(static_cast<int>(info.next_scanline));
    jpeg_write_scanlines(&info, &row, 1);
  }
  jpeg_finish_compress(&info);
  std::string out(reinterpret_cast<const char*>(encoder->output), encoder->output_size);
  jpeg_destroy_compress(&info);
  std::free(encoder->output);
  return out;
}

std::string encode_png(const cv::Mat& image, int compression, const std::string& origin) {
  require(!image.empty() && (image.depth() == CV_8U || image.depth() == CV_16U) &&
              (image.channels() == 1 || image.channels() == 3 || image.channels() == 4),
          origin, "PNG", image);
  const auto state = std::make_unique<PngEncode>();
  state->png = png_create_write_struct(PNG_LIBPNG_VER_STRING, &state->error, on_png_error, on_png_warning);
  if (!state->png) throw ImageError(origin + ": cannot encode PNG: out of memory");
  state->info = png_create_info_struct(state->png);
  if (!state->info) throw ImageError(origin + ": cannot encode PNG: out of memory");
  state->rows.resize(static_cast<std::size_t>(image.rows));
  for (int row = 0; row < image.rows; ++row) state->rows[row] = const_cast<png_bytep>(image.ptr(row));
  if (setjmp(png_jmpbuf(state->png)) != 0) throw ImageError(origin + ": cannot encode PNG: " + state->error);
  png_set_write_fn(state->png, &state->out, write_png_bytes, flush_png);
  png_set_compression_level(state->png, std::clamp(compression, 0, 9));
  const int colour_type = image.channels() == 1   ? PNG_COLOR_TYPE_GRAY
                          : image.channels() == 3 ? PNG_COLOR_TYPE_RGB
                                                  : PNG_COLOR_TYPE_RGB_ALPHA;
  png_set_IHDR(state->png, state->info, static_cast<png_uint_32>(image.cols), static_cast<png_uint_32>(image.rows),
               image.depth() == CV_16U ? 16 : 8, colour_type, PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT,
               PNG_FILTER_TYPE_DEFAULT);
  png_write_info(state->png, state->info);
  if (image.channels() > 1) png_set_bgr(state->png);
  if (image.depth() == CV_16U) png_set_swap(state->png);  // little-endian memory, big-endian file
  png_write_image(state->png, state->rows.data());
  png_write_end(state->png, state->info);
  return std::move(state->out);
}

std::string encode_tiff(const cv::Mat& image, const std::string& origin) {
  const bool integer = (image.depth() == CV_8U || image.depth() == CV_16U) &&
                       (image.channels() == 1 || image.channels() == 3 || image.channels() == 4);
  const bool real = image.depth() == CV_32F && image.channels() == 1;
  require(!image.empty() && (integer || real), origin, "TIFF", image);
  cv::Mat pixels;  // RGB order in the file; never converted in place (`image` is the caller's)
  if (image.channels() >= 3) {
    cv::cvtColor(image, pixels, image.channels() == 3 ? cv::COLOR_BGR2RGB : cv::COLOR_BGRA2RGBA);
  } else {
    pixels = image;
  }
  TiffMemory memory;
  memory.writing = true;
  {
    const TiffHandle tiff = open_tiff(memory, "w", origin);
    if (!tiff) throw ImageError(origin + ": cannot encode TIFF (" + tiff_problem(memory) + ")");
    TIFF* t = tiff.get();
    const auto channels = static_cast<std::uint16_t>(pixels.channels());
    TIFFSetField(t, TIFFTAG_IMAGEWIDTH, static_cast<std::uint32_t>(pixels.cols));
    TIFFSetField(t, TIFFTAG_IMAGELENGTH, static_cast<std::uint32_t>(pixels.rows));
    TIFFSetField(t, TIFFTAG_BITSPERSAMPLE, static_cast<std::uint16_t>(pixels.elemSize1() * 8));
    TIFFSetField(t, TIFFTAG_SAMPLESPERPIXEL, channels);
    TIFFSetField(t, TIFFTAG_SAMPLEFORMAT, static_cast<std::uint16_t>(real ? SAMPLEFORMAT_IEEEFP : SAMPLEFORMAT_UINT));
    TIFFSetField(t, TIFFTAG_PHOTOMETRIC,
                 static_cast<std::uint16_t>(channels == 1 ? PHOTOMETRIC_MINISBLACK : PHOTOMETRIC_RGB));
    TIFFSetField(t, TIFFTAG_PLANARCONFIG, static_cast<std::uint16_t>(PLANARCONFIG_CONTIG));
    TIFFSetField(t, TIFFTAG_COMPRESSION, static_cast<std::uint16_t>(COMPRESSION_LZW));
    if (channels == 4) {
      const std::uint16_t extra = EXTRASAMPLE_ASSOCALPHA;  // as OpenCV writes: read back unchanged
      TIFFSetField(t, TIFFTAG_EXTRASAMPLES, static_cast<std::uint16_t>(1), &extra);
    }
    TIFFSetField(t, TIFFTAG_ROWSPERSTRIP, TIFFDefaultStripSize(t, 0));
    for (int row = 0; row < pixels.rows; ++row) {
      if (TIFFWriteScanline(t, pixels.ptr(row), static_cast<std::uint32_t>(row), 0) < 0) {
        throw ImageError(origin + ": cannot encode TIFF (" + tiff_problem(memory) + ")");
      }
    }
    if (!TIFFWriteDirectory(t)) throw ImageError(origin + ": cannot encode TIFF (" + tiff_problem(memory) + ")");
  }  // TIFFClose flushes
  return std::move(memory.out);
}

std::string encode_bmp(const cv::Mat& image, const std::string& origin) {
  require(!image.empty() && image.depth() == CV_8U &&
              (image.channels() == 1 || image.channels() == 3 || image.channels() == 4),
          origin, "BMP", image);
  cv::Mat pixels = image;
  if (image.channels() == 4) cv::cvtColor(image, pixels, cv::COLOR_BGRA2BGR);
  const int channels = pixels.channels();
  const std::size_t stride = (static_cast<std::size_t>(pixels.cols) * channels + 3) / 4 * 4;
  const std::size_t palette = channels == 1 ? 256 * 4 : 0;
  const std::size_t offset = 14 + 40 + palette;
  std::string out(offset + stride * pixels.rows, '\0');
  const auto put32 = [&](std::size_t at, std::uint32_t value) {
    for (int i = 0; i < 4; ++i) out[at + i] = static_cast<char>((value >> (8 * i)) & 0xFF);
  };
  out[0] = 'B';
  out[1] = 'M';
  put32(2, static_cast<std::uint32_t>(out.size()));
  put32(10, static_cast<std::uint32_t>(offset));
  put32(14, 40);
  put32(18, static_cast<std::uint32_t>(pixels.cols));
  put32(22, static_cast<std::uint32_t>(pixels.rows));               // bottom-up
  put32(26, 1 | (static_cast<std::uint32_t>(channels * 8) << 16));  // planes, bits per pixel
  put32(34, static_cast<std::uint32_t>(stride * pixels.rows));
  if (channels == 1) {
    put32(46, 256);
    for (std::uint32_t i = 0; i < 256; ++i) put32(54 + 4 * i, i | (i << 8) | (i << 16));
  }
  for (int row = 0; row < pixels.rows; ++row) {
    std::memcpy(out.data() + offset + stride * (pixels.rows - 1 - row), pixels.ptr(row), pixels.cols * channels);
  }
  return out;
}

void write_image_file(const std::filesystem::path& path, const cv::Mat& image, int jpeg_quality) {
  const std::string extension = lower_extension(path);
  const std::string origin = path.string();
  std::string bytes;
  if (extension == ".jpg" || extension == ".jpeg") {
    bytes = encode_jpeg(image, jpeg_quality, origin);
  } else if (extension == ".png") {
    bytes = encode_png(image, 1, origin);
  } else if (extension == ".tif" || extension == ".tiff") {
    bytes = encode_tiff(image, origin);
  } else if (extension == ".bmp") {
    bytes = encode_bmp(image, origin);
  } else {
    throw ImageError(origin + ": cannot write images as \"" + extension + "\" (use .png, .jpg, .tiff or .bmp)");
  }
  write_file_atomically(path, bytes);
}

}  // namespace layerscan
