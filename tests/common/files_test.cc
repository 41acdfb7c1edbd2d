#include <catch2/catch.hpp>

#include <fstream>

#include "layerscan/common/atomic_file.h"
#include "layerscan/common/error.h"
#include "layerscan/common/natural_sort.h"
#include "temp_folder.h"

using layerscan::natural_less;

TEST_CASE("natural order compares digit runs as numbers", "[files]") {
  CHECK(natural_less("StillSnapshot2.jpg", "StillSnapshot10.jpg"));
  CHECK_FALSE(natural_less("StillSnapshot10.jpg", "StillSnapshot2.jpg"));
  CHECK(natural_less("StillSnapshot000065.jpg", "StillSnapshot000129.jpg"));
  CHECK(natural_less("a", "a1"));
  CHECK(natural_less("frame9", "frame09"));  // equal values: fewer leading zeros first, so the order is total
  CHECK_FALSE(natural_less("x", "x"));
}

TEST_CASE("listing a folder sorts naturally and filters by extension", "[files]") {
  layerscan::testing::TempFolder folder;
  for (const char* name : {"s10.jpg", "s2.JPG", "s1.png", "notes.txt", "s3.jpeg"}) std::ofstream(folder / name) << "x";
  const auto files = layerscan::list_files_naturally(folder.path(), {".jpg", ".jpeg", ".png"});
  REQUIRE(files.size() == 4);
  CHECK(files[0].filename() == "s1.png");
  CHECK(files[1].filename() == "s2.JPG");
  CHECK(files[2].filename() == "s3.jpeg");
  CHECK(files[3].filename() == "s10.jpg");
  CHECK_THROWS_WITH(layerscan::list_files_naturally(folder / "missing", {".jpg"}), Catch::Contains("missing"));
}

TEST_CASE("atomic writes replace whole files and leave no temp files", "[files]") {
  layerscan::testing::TempFolder folder;
  const auto path = folder / "out.txt";
  layerscan::write_file_atomically(path, "first");
  layerscan::write_file_atomically(path, "second version");
  CHECK(layerscan::read_file(path) == "second version");

  // A writer that fails leaves the previous content and no temp file.
  CHECK_THROWS_AS(layerscan::write_file_atomically_via(path,
                                                       [](const std::filesystem::path& temp) {
                                                         std::ofstream(temp) << "partial";
                                                         return false;
                                                       }),
                  layerscan::FileError);
  CHECK(layerscan::read_file(path) == "second version");
  int entries = 0;
  for ([[maybe_unused]] const auto& entry : std::filesystem::directory_iterator(folder.path())) ++entries;
  CHECK(entries == 1);

  CHECK_THROWS_WITH(layerscan::write_file_atomically(folder / "no-such-dir" / "x.txt", "x"),
                    Catch::Contains("no-such-dir"));
}

// Issue 15, case 12: a dangling frame symlink was skipped silently, and replay then only saw a count mismatch.
TEST_CASE("listing a folder names a dangling symlink among its files", "[files][badarg]") {
  layerscan::testing::TempFolder folder;
  std::ofstream(folder / "frame1.jpg") << "x";
  std::filesystem::create_symlink(folder / "frame1.jpg", folder / "frame2.jpg");  // a good link is a frame
  std::filesystem::create_symlink(folder / "gone.jpg", folder / "frame3.jpg");
  std::filesystem::create_symlink(folder / "gone.txt", folder / "notes.txt");  // not an image: not our business
  CHECK_THROWS_AS(layerscan::list_files_naturally(folder.path(), {".jpg"}), layerscan::FileError);
  CHECK_THROWS_WITH(layerscan::list_files_naturally(folder.path(), {".jpg"}),
                    Catch::Contains("frame3.jpg: a symbolic link to") && Catch::Contains("gone.jpg") &&
                        Catch::Contains("does not exist"));
  std::filesystem::remove(folder / "frame3.jpg");
  CHECK(layerscan::list_files_naturally(folder.path(), {".jpg"}).size() == 2);
}
