#include "layerscan/common/config.h"

#include <algorithm>
#include <cmath>
#include <iterator>
#include <map>
#include <mutex>
#include <set>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"

namespace layerscan {

struct ConfigNode::ReadLog {
  std::mutex mutex;                // a profile is read by the threads of the jobs it configures
  std::set<std::string> read;      // field paths a reader asked for, present or not
  std::set<std::string> reported;  // unread field paths take_unread_keys() already named

  void add_read(const std::string& path) {
    const std::lock_guard<std::mutex> lock(mutex);
    read.insert(path);
  }
};

namespace {

std::string join_path(const std::string& parent, const std::string& key) {
  return parent.empty() ? key : parent + "." + key;
}

}  // namespace

ConfigNode::ConfigNode(std::shared_ptr<const nlohmann::json> root, const nlohmann::json* node, std::string file,
                       std::string field_path, std::shared_ptr<ReadLog> read_log)
    : root_(std::move(root)),
      node_(node),
      file_(std::move(file)),
      field_path_(std::move(field_path)),
      read_log_(std::move(read_log)) {}

std::string ConfigNode::where(const std::string& key) const {
  std::string field = field_path_.empty() ? key : (key.empty() ? field_path_ : field_path_ + "." + key);
  return file_ + ": " + (field.empty() ? std::string("(top level)") : field);
}

void ConfigNode::fail(const std::string& key, const std::string& problem) const {
  throw ConfigError(where(key) + ": " + problem);
}

const nlohmann::json* ConfigNode::child(const std::string& key) const {
  if (read_log_) read_log_->add_read(join_path(field_path_, key));
  if (node_ == nullptr || !node_->is_object()) return nullptr;
  const auto it = node_->find(key);
  if (it == node_->end() || it->is_null()) return nullptr;
  return &*it;
}

ConfigNode ConfigNode::operator[](const std::string& key) const {
  const nlohmann::json* found = child(key);
  if (found != nullptr && !found->is_object()) fail(key, "expected an object");
  return ConfigNode(root_, found, file_, join_path(field_path_, key), read_log_);
}

bool ConfigNode::has(const std::string& key) const { return child(key) != nullptr; }
bool ConfigNode::is_object() const { return node_ != nullptr && node_->is_object(); }

double ConfigNode::number(const std::string& key) const {
  const nlohmann::json* value = child(key);
  if (value == nullptr) fail(key, "missing (a number is required)");
  if (!value->is_number()) fail(key, "expected a number, got " + value->dump());
  const double result = value->get<double>();
  if (!std::isfinite(result)) fail(key, "not a finite number");
  return result;
}

double ConfigNode::number_or(const std::string& key, double fallback) const {
  return has(key) ? number(key) : fallback;
}

double ConfigNode::number_in(const std::string& key, double min, double max) const {
  const double value = number(key);
  if (value < min || value > max) {
    fail(key, "value " + nlohmann::json(value).dump() + " is outside [" + nlohmann::json(min).dump() + ", " +
                  nlohmann::json(max).dump() + "]");
  }
  return value;
}

double ConfigNode::number_in_or(const std::string& key, double min, double max, double fallback) const {
  return has(key) ? number_in(key, min, max) : fallback;
}

long long ConfigNode::integer(const std::string& key) const {
  const nlohmann::json* value = child(key);
  if (value == nullptr) fail(key, "missing (an integer is required)");
  if (!value->is_number_integer()) fail(key, "expected an integer, got " + value->dump());
  return value->get<long long>();
}

long long ConfigNode::integer_or(const std::string& key, long long fallback) const {
  return has(key) ? integer(key) : fallback;
}

long long ConfigNode::integer_in(const std::string& key, long long min, long long max) const {
  const nlohmann::json* value = child(key);
  if (value == nullptr) fail(key, "missing (an integer is required)");
  // Unsigned values above LLONG_MAX would wrap in get<long long>(): compare before converting.
  const bool too_large = value->is_number_unsigned() &&
                         (max < 0 || value->get<unsigned long long>() > static_cast<unsigned long long>(max));
  const long long result = value->is_number_integer() && !too_large ? value->get<long long>() : 0;
  if (!value->is_number_integer()) fail(key, "expected an integer, got " + value->dump());
  if (too_large || result < min || result > max) {
    fail(key, "value " + value->dump() + " is outside [" + std::to_string(min) + ", " + std::to_string(max) + "]");
  }
  return result;
}

long long ConfigNode::integer_in_or(const std::string& key, long long min, long long max, long long fallback) const {
  return has(key) ? integer_in(key, min, max) : fallback;
}

bool ConfigNode::boolean_or(const std::string& key, bool fallback) const {
  const nlohmann::json* value = child(key);
  if (value == nullptr) return fallback;
  if (!value->is_boolean()) fail(key, "expected true or false, got " + value->dump());
  return value->get<bool>();
}

std::string ConfigNode::string(const std::string& key) const {
  const nlohmann::json* value = child(key);
  if (value == nullptr) fail(key, "missing (a string is required)");
  if (!value->is_string()) fail(key, "expected a string, got " + value->dump());
  return value->get<std::string>();
}

std::string ConfigNode::string_or(const std::string& key, const std::string& fallback) const {
  return has(key) ? string(key) : fallback;
}

std::string ConfigNode::choice_or(const std::string& key, const std::vector<std::string>& allowed,
                                  const std::string& fallback) const {
  const std::string value = string_or(key, fallback);
  for (const auto& option : allowed) {
    if (option == value) return value;
  }
  std::string list;
  for (const auto& option : allowed) list += (list.empty() ? "" : ", ") + option;
  fail(key, "\"" + value + "\" is not one of: " + list);
}

std::vector<double> ConfigNode::numbers(const std::string& key) const {
  const nlohmann::json* value = child(key);
  if (value == nullptr) fail(key, "missing (an array of numbers is required)");
  if (!value->is_array()) fail(key, "expected an array of numbers, got " + value->dump());
  std::vector<double> result;
  for (std::size_t i = 0; i < value->size(); ++i) {
    const auto& element = (*value)[i];
    if (!element.is_number()) fail(key + "[" + std::to_string(i) + "]", "expected a number, got " + element.dump());
    result.push_back(element.get<double>());
  }
  return result;
}

std::optional<std::vector<double>> ConfigNode::numbers_if(const std::string& key) const {
  if (!has(key)) return std::nullopt;
  return numbers(key);
}

std::vector<std::string> ConfigNode::take_unread_keys() const {
  std::vector<std::string> messages;
  if (!read_log_ || node_ == nullptr || !node_->is_object()) return messages;
  const std::lock_guard<std::mutex> lock(read_log_->mutex);
  // The keys readers asked for in the object at `path`, for the message's hint.
  auto known_in = [&](const std::string& path) {
    const std::string prefix = path.empty() ? "" : path + ".";
    std::string list;
    for (const std::string& field : read_log_->read) {
      if (field.compare(0, prefix.size(), prefix) != 0) continue;
      const std::string key = field.substr(prefix.size());
      if (key.find('.') == std::string::npos) list += (list.empty() ? "" : ", ") + key;
    }
    return list;
  };
  auto walk = [&](auto&& self, const nlohmann::json& object, const std::string& path) -> void {
    for (const auto& [key, value] : object.items()) {
      const std::string field = join_path(path, key);
      if (read_log_->reported.count(field) != 0) continue;
      if (read_log_->read.count(field) == 0) {
        const std::string known = known_in(path);
        messages.push_back(file_ + ": " + field + ": unknown key, ignored" +
                           (known.empty() ? std::string() : " (known: " + known + ")"));
        read_log_->reported.insert(field);
      } else if (value.is_object()) {
        self(self, value, field);
      }
    }
  };
  walk(walk, *node_, field_path_);
  return messages;
}

namespace {

// Input for nlohmann's SAX parser that publishes how far the lexer has read, so a key can be given its line.
class TrackingIterator {
 public:
  using iterator_category = std::input_iterator_tag;
  using value_type = char;
  using difference_type = std::ptrdiff_t;
  using pointer = const char*;
  using reference = const char&;

  TrackingIterator(const char* at, const char** cursor) : at_(at), cursor_(cursor) {}
  reference operator*() const { return *at_; }
  TrackingIterator& operator++() {
    *cursor_ = ++at_;
    return *this;
  }
  bool operator==(const TrackingIterator& other) const { return at_ == other.at_; }
  bool operator!=(const TrackingIterator& other) const { return at_ != other.at_; }

 private:
  const char* at_;
  const char** cursor_;
};

// Builds the document like nlohmann's own DOM parser, but refuses duplicate keys (nlohmann keeps the last one,
// so a second "scanner" section silently replaced the first) and names the field of every error.
class ConfigBuilder final : public nlohmann::json_sax<nlohmann::json> {
 public:
  ConfigBuilder(const std::string& text, const std::string& origin, const char* const* cursor)
      : text_(text), origin_(origin), cursor_(cursor) {}

  nlohmann::json& document() { return document_; }

  bool null() override { return add(nullptr); }
  bool boolean(bool value) override { return add(value); }
  bool number_integer(number_integer_t value) override { return add(value); }
  bool number_unsigned(number_unsigned_t value) override { return add(value); }
  bool number_float(number_float_t value, const string_t&) override { return add(value); }
  bool string(string_t& value) override { return add(std::move(value)); }
  bool binary(binary_t& value) override { return add(nlohmann::json::binary(std::move(value))); }
  bool start_object(std::size_t) override { return open(nlohmann::json::object()); }
  bool start_array(std::size_t) override { return open(nlohmann::json::array()); }
  bool end_object() override { return close(); }
  bool end_array() override { return close(); }

  bool key(string_t& key) override {
    Frame& frame = frames_.back();
    const std::size_t line = line_at(static_cast<std::size_t>(*cursor_ - text_.data()));
    frame.key = key;
    const auto [first, inserted] = frame.key_lines.emplace(key, line);
    if (!inserted) {
      throw ConfigError(origin_ + ": line " + std::to_string(line) + ": " + path() + ": duplicate key (first on line " +
                        std::to_string(first->second) +
                        "); a JSON reader keeps only one of them, so remove or rename one");
    }
    return true;
  }

  bool parse_error(std::size_t position, const std::string&, const nlohmann::detail::exception& error) override {
    std::string what = error.what();
    if (const std::size_t prefix = what.find("] ");
        what.rfind("[json.exception.", 0) == 0 && prefix != std::string::npos) {
      what.erase(0, prefix + 2);
    }
    const std::string where = origin_ + ": line " + std::to_string(line_at(position)) + ": ";
    if (error.id == 406) {  // out_of_range: a number beyond a double (1e999)
      throw ConfigError(where + path() + ": " + what + " (not a finite number)");
    }
    throw ConfigError(origin_ + ": not valid JSON (line " + std::to_string(line_at(position)) + ", byte " +
                      std::to_string(position) + "): " + what);
  }

 private:
  struct Frame {
    nlohmann::json* value = nullptr;
    std::string key;                               // objects: the key being read
    std::map<std::string, std::size_t> key_lines;  // objects: keys seen, with their lines
  };

  // 1-based line of a byte offset; counts on from the last answer, as the parser only moves forward.
  std::size_t line_at(std::size_t byte) {
    byte = std::min(byte, text_.size());
    if (byte < counted_bytes_) counted_bytes_ = counted_newlines_ = 0;
    counted_newlines_ +=
        static_cast<std::size_t>(std::count(text_.begin() + static_cast<std::ptrdiff_t>(counted_bytes_),
                                            text_.begin() + static_cast<std::ptrdiff_t>(byte), '\n'));
    counted_bytes_ = byte;
    return counted_newlines_ + 1;
  }

  // "scanner.baseline_mm", "list[1].x": where the parser is.
  std::string path() const {
    std::string result;
    for (std::size_t i = 0; i < frames_.size(); ++i) {
      const Frame& frame = frames_[i];
      if (frame.value->is_object()) {
        if (!result.empty()) result += '.';
        result += frame.key;
      } else {
        const std::size_t size = frame.value->size();
        result += "[" + std::to_string(i + 1 < frames_.size() && size > 0 ? size - 1 : size) + "]";
      }
    }
    return result.empty() ? std::string("(top level)") : result;
  }

  template <typename Value>
  nlohmann::json* insert(Value&& value) {
    if (frames_.empty()) {
      document_ = nlohmann::json(std::forward<Value>(value));
      return &document_;
    }
    nlohmann::json& parent = *frames_.back().value;
    if (parent.is_array()) {
      parent.emplace_back(std::forward<Value>(value));
      return &parent.back();
    }
    nlohmann::json& slot = parent[frames_.back().key];
    slot = nlohmann::json(std::forward<Value>(value));
    return &slot;
  }

  template <typename Value>
  bool add(Value&& value) {
    insert(std::forward<Value>(value));
    return true;
  }

  bool open(nlohmann::json container) {
    nlohmann::json* inserted = insert(std::move(container));
    frames_.push_back(Frame{inserted, {}, {}});
    return true;
  }

  bool close() {
    frames_.pop_back();
    return true;
  }

  const std::string& text_;
  const std::string& origin_;
  const char* const* cursor_;
  nlohmann::json document_;
  std::vector<Frame> frames_;
  std::size_t counted_bytes_ = 0;
  std::size_t counted_newlines_ = 0;
};

}  // namespace

ConfigNode parse_config(const std::string& text, const std::string& origin) {
  const char* cursor = text.data();
  ConfigBuilder builder(text, origin, &cursor);
  const TrackingIterator first(text.data(), &cursor);
  const TrackingIterator last(text.data() + text.size(), &cursor);
  nlohmann::json::sax_parse(first, last, &builder);  // every error throws ConfigError from the builder
  auto document = std::make_shared<nlohmann::json>(std::move(builder.document()));
  if (!document->is_object()) throw ConfigError(origin + ": expected a JSON object at the top level");
  return ConfigNode(document, document.get(), origin, "", std::make_shared<ConfigNode::ReadLog>());
}

ConfigNode load_config(const std::filesystem::path& path) {
  std::string text;
  try {
    text = read_file(path);
  } catch (const FileError& error) {
    throw ConfigError(std::string("cannot read config: ") + error.what());
  }
  return parse_config(text, path.string());
}

}  // namespace layerscan
