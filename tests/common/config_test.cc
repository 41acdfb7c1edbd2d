#include <catch2/catch.hpp>

#include "layerscan/common/config.h"
#include "layerscan/common/error.h"
#include "temp_folder.h"

#include <fstream>

using layerscan::ConfigError;
using layerscan::parse_config;

TEST_CASE("config reads typed fields and defaults", "[config]") {
  const auto root = parse_config(R"({"scanner": {"baseline_mm": 37.3, "steps": 65, "axis": "x", "on": true,
                                     "pair": [1, 2]}})",
                                 "profile.json");
  CHECK(root["scanner"].number("baseline_mm") == Approx(37.3));
  CHECK(root["scanner"].integer("steps") == 65);
  CHECK(root["scanner"].string("axis") == "x");
  CHECK(root["scanner"].boolean_or("on", false));
  CHECK(root["scanner"].numbers("pair") == std::vector<double>{1, 2});
  CHECK(root["scanner"].number_or("missing_mm", 4.5) == 4.5);
  CHECK(root["absent"].number_or("x", 2.0) == 2.0);
}

TEST_CASE("config errors name the file and the field", "[config]") {
  const auto root = parse_config(R"({"scanner": {"baseline_mm": "wide", "angle": 120, "axis": "q"}})", "p.json");
  CHECK_THROWS_WITH(root["scanner"].number("baseline_mm"),
                    Catch::Contains("p.json: scanner.baseline_mm: expected a number"));
  CHECK_THROWS_WITH(root["scanner"].number("camera_to_bed_mm"),
                    Catch::Contains("p.json: scanner.camera_to_bed_mm: missing"));
  CHECK_THROWS_WITH(root["scanner"].number_in("angle", 1, 89), Catch::Contains("scanner.angle: value 120"));
  CHECK_THROWS_WITH(root["scanner"].choice_or("axis", {"x", "y"}, "x"), Catch::Contains("not one of: x, y"));
  CHECK_THROWS_AS(root["scanner"]["baseline_mm"], ConfigError);  // not an object
}

TEST_CASE("config rejects files that are not JSON objects", "[config]") {
  CHECK_THROWS_WITH(parse_config("{\"a\": ", "broken.json"), Catch::Contains("broken.json: not valid JSON"));
  CHECK_THROWS_WITH(parse_config("[1, 2]", "list.json"), Catch::Contains("list.json: expected a JSON object"));
  CHECK_THROWS_WITH(layerscan::load_config("/nonexistent/profile.json"), Catch::Contains("/nonexistent/profile.json"));
}

TEST_CASE("every shipped profile parses", "[config]") {
  for (const auto& entry :
       std::filesystem::directory_iterator(std::filesystem::path(LAYERSCAN_SOURCE_DIR) / "configs")) {
    if (entry.path().extension() != ".json") continue;
    INFO(entry.path());
    CHECK_NOTHROW(layerscan::load_config(entry.path()));
  }
}

TEST_CASE("config integers are range-checked before any narrowing", "[config]") {
  const auto root = parse_config(R"({"s": {"small": 7, "huge": 18446744073709551615, "wraps": 4294967936,
                                     "negative": -3, "fraction": 2.5}})",
                                 "p.json");
  const auto s = root["s"];
  CHECK(s.integer_in("small", 1, 10) == 7);
  CHECK(s.integer_in_or("absent", 1, 10, 4) == 4);
  CHECK_THROWS_WITH(s.integer_in("huge", 1, 100000),
                    Catch::Contains("p.json: s.huge: value 18446744073709551615 is outside [1, 100000]"));
  // 4294967936 would be 640 after a cast to int: it must be refused, not read as a plausible width.
  CHECK_THROWS_WITH(s.integer_in("wraps", 8, 20000), Catch::Contains("s.wraps: value 4294967936 is outside"));
  CHECK_THROWS_WITH(s.integer_in("negative", 0, 10), Catch::Contains("s.negative: value -3 is outside [0, 10]"));
  CHECK_THROWS_WITH(s.integer_in("fraction", 0, 10), Catch::Contains("s.fraction: expected an integer, got 2.5"));
}

// Issue 15, case 11: nlohmann reports 1e999 as out_of_range, which escaped as "internal error" without the file.
TEST_CASE("config: a number too large for a double names the file, the line and the field", "[config][badarg]") {
  const std::string text = "{\n  \"scanner\": {\n    \"baseline_mm\": 1e999\n  }\n}\n";
  CHECK_THROWS_AS(parse_config(text, "p.json"), ConfigError);
  CHECK_THROWS_WITH(parse_config(text, "p.json"),
                    Catch::StartsWith("p.json: line 3: scanner.baseline_mm: ") && Catch::Contains("1e999"));
  CHECK_THROWS_WITH(parse_config(R"({"levels": [1, 2, -1e400]})", "q.json"),
                    Catch::StartsWith("q.json: line 1: levels[2]: "));
}

// Issue 15, case 12: a second "scanner" section silently replaced the first.
TEST_CASE("config: a duplicate key is an error naming the key, both lines and the file", "[config][badarg]") {
  const std::string text =
      "{\n  \"scanner\": {\"baseline_mm\": 37.3},\n  \"camera\": {\"width_px\": 640},\n"
      "  \"scanner\": {\"baseline_mm\": 40}\n}\n";
  CHECK_THROWS_AS(parse_config(text, "dup.json"), ConfigError);
  CHECK_THROWS_WITH(parse_config(text, "dup.json"),
                    Catch::StartsWith("dup.json: line 4: scanner: duplicate key") && Catch::Contains("line 2"));
  // Nested, and inside an array of objects.
  CHECK_THROWS_WITH(parse_config(R"({"a": {"b": 1, "c": 2, "b": 3}})", "n.json"),
                    Catch::StartsWith("n.json: line 1: a.b: duplicate key"));
  CHECK_THROWS_WITH(parse_config(R"({"list": [{"x": 1}, {"x": 2, "x": 3}]})", "l.json"),
                    Catch::StartsWith("l.json: line 1: list[1].x: duplicate key"));
  // The same key in different objects is fine, and values come through unchanged.
  const auto root =
      parse_config(R"({"a": {"x": 1}, "b": {"x": 2.5, "s": "t", "l": [1, {"y": null}], "f": false}})", "ok.json");
  CHECK(root["a"].integer("x") == 1);
  CHECK(root["b"].number("x") == 2.5);
  CHECK(root["b"].string("s") == "t");
  CHECK_FALSE(root["b"].boolean_or("f", true));
  CHECK(root.json()->dump() == R"({"a":{"x":1},"b":{"f":false,"l":[1,{"y":null}],"s":"t","x":2.5}})");
}

TEST_CASE("config: syntax errors name the line as well as the byte", "[config][badarg]") {
  CHECK_THROWS_WITH(parse_config("{\n  \"a\": 1,\n  \"b\": ]\n}", "s.json"),
                    Catch::StartsWith("s.json: not valid JSON (line 3"));
}

TEST_CASE("config: keys no reader asked for are named once, with the keys that were read", "[config][badarg]") {
  const auto root = parse_config(R"({"scanner": {"baseline_mm": 37.3, "baseline": 40, "sub": {"a": 1, "b": 2}},
                                     "other": {"x": 1}, "typo_section": {"y": 2}})",
                                 "p.json");
  root["scanner"].number("baseline_mm");
  root["scanner"]["sub"].integer("a");
  root["other"].mark_read("x");
  const std::vector<std::string> unread = root.take_unread_keys();
  REQUIRE(unread.size() == 3);
  CHECK(unread[0] == "p.json: scanner.baseline: unknown key, ignored (known: baseline_mm, sub)");
  CHECK(unread[1] == "p.json: scanner.sub.b: unknown key, ignored (known: a)");
  CHECK(unread[2] == "p.json: typo_section: unknown key, ignored (known: other, scanner)");
  // Named once per document: a second reader's check does not repeat them.
  CHECK(root.take_unread_keys().empty());
  CHECK(root["scanner"].take_unread_keys().empty());
}

TEST_CASE("config: a section's unread keys can be taken on their own", "[config]") {
  const auto root = parse_config(R"({"camera": {"width_px": 640, "widht_px": 1}, "machine": {"z": 1}})", "p.json");
  root["camera"].integer("width_px");
  const std::vector<std::string> camera = root["camera"].take_unread_keys();
  REQUIRE(camera.size() == 1);
  CHECK_THAT(camera[0], Catch::StartsWith("p.json: camera.widht_px: unknown key"));
  const std::vector<std::string> rest = root.take_unread_keys();
  REQUIRE(rest.size() == 1);  // the machine section nobody read is one message
  CHECK_THAT(rest[0], Catch::StartsWith("p.json: machine: unknown key"));
}
