# Stand-alone fuzzing build (not part of the default build): the G-code sources compiled with libFuzzer + ASan.
#   CXX=clang++-14 cmake -S tests/fuzz -B build-fuzz -G Ninja && ninja -C build-fuzz
#   build-fuzz/gcode_parser_fuzz -max_total_time=60 <corpus dir>      (or: tests/fuzz/run_gcode_fuzz.sh)
# gcode_parser_fuzz: whole files through parser, machine, analysis, injection and its neutrality check.
# gcode_line_fuzz: one line through the parser (fast: millions of runs a minute).
cmake_minimum_required(VERSION 3.25)
project(layerscan_fuzz LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
  message(FATAL_ERROR "libFuzzer needs clang: configure with CXX=clang++-14")
endif()
find_package(nlohmann_json 3 REQUIRED)
find_package(JPEG REQUIRED)  # common/src/image_file.cc
set(root ${CMAKE_CURRENT_SOURCE_DIR}/../..)
file(GLOB gcode_sources ${root}/gcode/src/*.cc)
file(GLOB common_sources ${root}/common/src/*.cc)
foreach(target gcode_parser_fuzz gcode_line_fuzz)
  add_executable(${target} ${target}.cc ${gcode_sources} ${common_sources})
  target_include_directories(${target} PRIVATE ${root}/gcode/include ${root}/common/include)
  target_link_libraries(${target} PRIVATE nlohmann_json::nlohmann_json JPEG::JPEG)
  target_compile_options(${target} PRIVATE -g -O1 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all
                         -Wall -Wextra)
  target_link_options(${target} PRIVATE -fsanitize=fuzzer,address,undefined)
endforeach()
