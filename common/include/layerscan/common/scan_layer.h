// The layer a scan belongs to: the reference scan of the bare bed, taken before anything is printed, or a printed
// layer (0-based index into the print's layers). One type for the scan plan, the job and the reports, so that
// "reference" is never a magic layer number.
//
//   ScanLayer::reference().is_reference()   // true
//   ScanLayer::layer(7).index()             // 7
//   ScanLayer::layer(7).label()             // "layer 7" ("reference scan" for the reference)
//
// The edges keep their spellings: the `@layerscan` marker and the HTTP API write `reference` or the index
// (marker_value/parse), report.json writes `index: -1` for the reference (json_index/from_json_index).
#pragma once

#include <compare>
#include <iosfwd>
#include <optional>
#include <string>
#include <string_view>

#include "layerscan/common/check.h"

namespace layerscan {

class ScanLayer {
 public:
  static constexpr ScanLayer reference() { return ScanLayer(); }
  static ScanLayer layer(int index) {
    LAYERSCAN_CHECK(index >= 0, "ScanLayer::layer: a layer index is >= 0 (the reference has its own value)");
    return ScanLayer(index);
  }

  bool is_reference() const { return !index_.has_value(); }
  // The printed layer's 0-based index; not defined for the reference.
  int index() const {
    LAYERSCAN_CHECK(index_.has_value(), "ScanLayer::index: the reference scan has no layer index");
    return *index_;
  }

  std::string label() const { return index_ ? "layer " + std::to_string(*index_) : std::string("reference scan"); }
  // `reference` or the index, as the @layerscan marker and the HTTP API write it.
  std::string marker_value() const { return index_ ? std::to_string(*index_) : std::string("reference"); }
  // `reference`, or a non-negative decimal index; nullopt for anything else.
  static std::optional<ScanLayer> parse(std::string_view text);

  // report.json's `index`: -1 for the reference.
  int json_index() const { return index_.value_or(-1); }
  // -1 is the reference; other negative values are not a scan layer (nullopt).
  static std::optional<ScanLayer> from_json_index(int index);

  // The reference orders before every layer.
  friend bool operator==(const ScanLayer&, const ScanLayer&) = default;
  friend std::strong_ordering operator<=>(const ScanLayer& a, const ScanLayer& b) {
    return a.json_index() <=> b.json_index();
  }

 private:
  constexpr ScanLayer() = default;
  explicit constexpr ScanLayer(int index) : index_(index) {}

  std::optional<int> index_;
};

// Its label(), for logs and test output.
std::ostream& operator<<(std::ostream& out, const ScanLayer& layer);

}  // namespace layerscan
