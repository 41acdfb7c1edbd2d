// Reading JSON profiles (configs/*.json) and calibration files with errors that name the file and the field.
//
//   ConfigNode root = load_config("configs/seed-report.json");
//   double d = root["scanner"].number("baseline_mm");              // required
//   int w = root["camera"].integer_or("width_px", 640);            // optional with default
//
// A missing required field throws ConfigError("configs/seed-report.json: scanner.baseline_mm: missing").
#pragma once

#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

namespace layerscan {

class ConfigNode {
 public:
  // Which fields of one document its readers asked for, so that keys nobody reads can be reported.
  struct ReadLog;

  ConfigNode(std::shared_ptr<const nlohmann::json> root, const nlohmann::json* node, std::string file,
             std::string field_path, std::shared_ptr<ReadLog> read_log = nullptr);

  // Child object; a missing child yields an empty node whose reads report the full field path.
  ConfigNode operator[](const std::string& key) const;
  bool has(const std::string& key) const;
  bool is_object() const;

  double number(const std::string& key) const;
  double number_or(const std::string& key, double fallback) const;
  // A number that must lie within [min, max]; the error names the field and the range.
  double number_in(const std::string& key, double min, double max) const;
  double number_in_or(const std::string& key, double min, double max, double fallback) const;
  long long integer(const std::string& key) const;
  long long integer_or(const std::string& key, long long fallback) const;
  // An integer that must lie within [min, max]; the error names the field and the range.
  long long integer_in(const std::string& key, long long min, long long max) const;
  long long integer_in_or(const std::string& key, long long min, long long max, long long fallback) const;
  bool boolean_or(const std::string& key, bool fallback) const;
  std::string string(const std::string& key) const;
  std::string string_or(const std::string& key, const std::string& fallback) const;
  // A string that must be one of `allowed`.
  std::string choice_or(const std::string& key, const std::vector<std::string>& allowed,
                        const std::string& fallback) const;
  std::vector<double> numbers(const std::string& key) const;
  std::optional<std::vector<double>> numbers_if(const std::string& key) const;

  // After the readers ran: one message per key, anywhere below this node, that no reader asked for ("p.json:
  // scanner.baseline: unknown key, ignored (known: baseline_mm, ...)"): a misspelt key would otherwise keep its
  // default silently. An object no reader entered is one message. Each key is named once per document, so
  // several readers of one profile can each report what is left. Empty for nodes not from load/parse_config.
  std::vector<std::string> take_unread_keys() const;
  // Counts `key` as read, for a key another reader owns (so take_unread_keys() does not name it).
  void mark_read(const std::string& key) const { (void)child(key); }

  const std::string& file() const { return file_; }
  // "file: a.b.key" for messages about a field of this node.
  std::string where(const std::string& key) const;
  [[noreturn]] void fail(const std::string& key, const std::string& problem) const;
  const nlohmann::json* json() const { return node_; }

 private:
  const nlohmann::json* child(const std::string& key) const;

  std::shared_ptr<const nlohmann::json> root_;  // keeps the document alive
  const nlohmann::json* node_;                  // null when the object does not exist in the file
  std::string file_;
  std::string field_path_;
  std::shared_ptr<ReadLog> read_log_;  // shared by every node of the document; null: not tracked
};

// Parses a JSON file; syntax errors are reported with the file name and the byte position.
ConfigNode load_config(const std::filesystem::path& path);
// Parses JSON text (for tests and embedded defaults); `origin` names it in messages.
ConfigNode parse_config(const std::string& text, const std::string& origin);

}  // namespace layerscan
