#include "layerscan/common/config.h"

#include <cmath>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"

namespace layerscan {

ConfigNode::ConfigNode(std::shared_ptr<const nlohmann::json> root, const nlohmann::json* node, std::string file,
                       std::string field_path)
    : root_(std::move(root)), node_(node), file_(std::move(file)), field_path_(std::move(field_path)) {}

std::string ConfigNode::where(const std::string& key) const {
  std::string field = field_path_.empty() ? key : (key.empty() ? field_path_ : field_path_ + "." + key);
  return file_ + ": " + (field.empty() ? std::string("(top level)") : field);
}

void ConfigNode::fail(const std::string& key, const std::string& problem) const {
  throw ConfigError(where(key) + ": " + problem);
}

const nlohmann::json* ConfigNode::child(const std::string& key) const {
  if (node_ == nullptr || !node_->is_object()) return nullptr;
  const auto it = node_->find(key);
  if (it == node_->end() || it->is_null()) return nullptr;
  return &*it;
}

ConfigNode ConfigNode::operator[](const std::string& key) const {
  const nlohmann::json* found = child(key);
  if (found != nullptr && !found->is_object()) fail(key, "expected an object");
  return ConfigNode(root_, found, file_, field_path_.empty() ? key : field_path_ + "." + key);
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
  const bool too_large =
      value->is_number_unsigned() && value->get<unsigned long long>() > static_cast<unsigned long long>(max);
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

ConfigNode parse_config(const std::string& text, const std::string& origin) {
  std::shared_ptr<nlohmann::json> document;
  try {
    document = std::make_shared<nlohmann::json>(nlohmann::json::parse(text));
  } catch (const nlohmann::json::parse_error& error) {
    throw ConfigError(origin + ": not valid JSON (byte " + std::to_string(error.byte) + "): " + error.what());
  }
  if (!document->is_object()) throw ConfigError(origin + ": expected a JSON object at the top level");
  return ConfigNode(document, document.get(), origin, "");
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
