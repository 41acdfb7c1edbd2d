// G-code parser throughput on the shared slicer corpus (../shared/data/gcode): lines per second on one core for
// the parser alone (text in memory), the stream reader + parser, parser + machine model, and the full analysis
// (layers, segments). Prints a table, or JSON with --json. Target (issue 3): >= 2 million lines/s parsing.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <sstream>
#include <string>
#include <vector>

#include "layerscan/common/atomic_file.h"
#include "layerscan/gcode/machine_state.h"
#include "layerscan/gcode/parser.h"
#include "layerscan/gcode/toolpath.h"

namespace {

using Clock = std::chrono::steady_clock;
using namespace layerscan::gcode;

struct Corpus {
  std::vector<std::pair<std::string, std::string>> files;  // name, text
  std::size_t lines = 0;
  std::size_t bytes = 0;
};

// Runs `pass` (one pass over the corpus, returning a checksum to defeat the optimiser) until `seconds` elapse.
template <typename Pass>
double lines_per_second(const Corpus& corpus, double seconds, Pass&& pass, std::size_t& sink) {
  std::size_t passes = 0;
  const auto start = Clock::now();
  double elapsed = 0;
  do {
    sink += pass();
    ++passes;
    elapsed = std::chrono::duration<double>(Clock::now() - start).count();
  } while (elapsed < seconds);
  return static_cast<double>(corpus.lines * passes) / elapsed;
}

}  // namespace

int main(int argc, char** argv) {
  bool json = false;
  double seconds = 2.0;
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--json") == 0) json = true;
    if (std::strcmp(argv[i], "--seconds") == 0 && i + 1 < argc) seconds = std::atof(argv[++i]);
  }
  const std::filesystem::path directory = std::filesystem::path(LAYERSCAN_SHARED_DATA_DIR) / "gcode";
  Corpus corpus;
  std::error_code error;
  if (!std::filesystem::is_directory(directory, error)) {
    std::fprintf(stderr, "bench_gcode_parser: corpus not found at %s\n", directory.c_str());
    return 1;
  }
  std::vector<std::filesystem::path> paths;
  for (const auto& entry : std::filesystem::directory_iterator(directory)) {
    if (entry.path().extension() == ".gcode") paths.push_back(entry.path());
  }
  std::sort(paths.begin(), paths.end());
  for (const auto& path : paths) {
    corpus.files.emplace_back(path.filename().string(), layerscan::read_file(path));
    const std::string& text = corpus.files.back().second;
    corpus.bytes += text.size();
    LineSplitter splitter(text);
    std::string_view line;
    std::size_t number = 0;
    while (splitter.next(line, number)) {
    }
    corpus.lines += number;
  }

  std::size_t sink = 0;
  const double parse = lines_per_second(
      corpus, seconds,
      [&] {
        std::size_t words = 0;
        Line line;
        for (const auto& [name, text] : corpus.files) {
          LineSplitter splitter(text);
          std::string_view view;
          std::size_t number = 0;
          while (splitter.next(view, number)) {
            parse_line(view, line);
            words += line.word_count;
          }
        }
        return words;
      },
      sink);
  const double stream = lines_per_second(
      corpus, seconds,
      [&] {
        std::size_t words = 0;
        Line line;
        for (const auto& [name, text] : corpus.files) {
          std::istringstream input(text);
          LineReader reader(input);
          std::string_view view;
          std::size_t number = 0;
          bool truncated = false;
          while (reader.next(view, number, truncated)) {
            parse_line(view, line);
            words += line.word_count;
          }
        }
        return words;
      },
      sink);
  const double machine = lines_per_second(
      corpus, seconds,
      [&] {
        std::size_t moves = 0;
        Line line;
        for (const auto& [name, text] : corpus.files) {
          Machine model{MachineProfile{}};
          LineSplitter splitter(text);
          std::string_view view;
          std::size_t number = 0;
          while (splitter.next(view, number)) {
            parse_line(view, line);
            moves += model.execute(line, number).kind != Move::Kind::kNone;
          }
        }
        return moves;
      },
      sink);
  const double analysis = lines_per_second(
      corpus, seconds,
      [&] {
        std::size_t layers = 0;
        for (const auto& [name, text] : corpus.files) layers += analyze_print(text, MachineProfile{}).layers.size();
        return layers;
      },
      sink);

  const double megabytes_per_line = static_cast<double>(corpus.bytes) / corpus.lines / 1e6;
  if (json) {
    std::printf(
        "{\"files\": %zu, \"lines\": %zu, \"bytes\": %zu, \"parse_lines_per_s\": %.0f, \"stream_parse_lines_per_s\": "
        "%.0f, \"parse_machine_lines_per_s\": %.0f, \"analysis_lines_per_s\": %.0f, \"sink\": %zu}\n",
        corpus.files.size(), corpus.lines, corpus.bytes, parse, stream, machine, analysis, sink % 10);
    return 0;
  }
  std::printf("G-code corpus: %zu files, %zu lines, %.1f MB (%s)\n", corpus.files.size(), corpus.lines,
              corpus.bytes / 1e6, directory.c_str());
  std::printf("%-34s %14s %10s\n", "stage (one core)", "lines/s", "MB/s");
  std::printf("%-34s %14.0f %10.1f\n", "parse (text in memory)", parse, parse * megabytes_per_line);
  std::printf("%-34s %14.0f %10.1f\n", "stream reader + parse", stream, stream * megabytes_per_line);
  std::printf("%-34s %14.0f %10.1f\n", "parse + machine model", machine, machine * megabytes_per_line);
  std::printf("%-34s %14.0f %10.1f\n", "full analysis (layers, segments)", analysis, analysis * megabytes_per_line);
  std::printf("target: >= 2000000 lines/s parsing: %s\n", parse >= 2e6 ? "met" : "NOT met");
  return sink == 42 ? 1 : 0;
}
