cmake_minimum_required(VERSION 3.25)
project(layerscan VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()

option(LAYERSCAN_WERROR "Treat warnings as errors" OFF)
option(LAYERSCAN_BUILD_TESTS "Build the test suite" ON)
option(LAYERSCAN_BUILD_BENCH "Build the benchmark programs" ON)

add_compile_options(-Wall -Wextra)
if(LAYERSCAN_WERROR)
  add_compile_options(-Werror)
endif()

# Debian 12 packages only (see README.md for the apt-get line).
# OpenCV: the product links core, imgproc and calib3d only (LAYERSCAN_OPENCV_LIBS). Debian's imgcodecs and videoio
# pull in some 220 libraries (GDAL, poppler, HDF5, GStreamer, FFmpeg) and made every start of `layerscan` take
# 0.2 s of CPU (issue 17): images go through common/image_codec.h, cameras through V4L2 directly. Tests and
# benchmarks link imgcodecs themselves, to check against OpenCV's codecs.
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc calib3d)
set(LAYERSCAN_OPENCV_LIBS opencv_core opencv_imgproc opencv_calib3d)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(CGAL REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(CLI11 REQUIRED)
find_package(spdlog REQUIRED)
find_package(JPEG REQUIRED)  # libjpeg-turbo, which OpenCV decodes with: for its corrupt-data warnings
find_package(PNG REQUIRED)   # libpng and libtiff: common/image_codec.h, instead of OpenCV's imgcodecs
find_package(TIFF REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(SERIALPORT REQUIRED IMPORTED_TARGET libserialport)
pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
find_package(Threads REQUIRED)

# The shared location of the study's data; tests skip (and say so) when it is absent.
set(LAYERSCAN_SHARED_DATA_DIR "${CMAKE_SOURCE_DIR}/../shared/data" CACHE PATH "Shared real data (scans, G-code, models)")

# One library per top-level folder; dependencies point one way: daemon -> sim, inspect, printer, gcode -> common,
# with sim (the virtual printer and scanner) -> printer, gcode. Only daemon uses sim.
add_subdirectory(common)
add_subdirectory(gcode)
add_subdirectory(printer)
add_subdirectory(inspect)
add_subdirectory(sim)
add_subdirectory(daemon)

# Test helpers (synthetic stripe renderer, temp dirs, data location), shared by tests and benchmarks.
add_subdirectory(tests/support)

if(LAYERSCAN_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(LAYERSCAN_BUILD_BENCH)
  add_subdirectory(bench)
endif()
