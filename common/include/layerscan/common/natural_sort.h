// Natural ordering of file names ("img2" < "img10"), the order in which a stepped scan's frames pair up.
#pragma once

#include <filesystem>
#include <string_view>
#include <vector>

namespace layerscan {

// True when `a` sorts before `b` with digit runs compared as numbers (leading zeros ignored, then length).
bool natural_less(std::string_view a, std::string_view b);

// Regular files in `directory` whose extension (case-insensitive) is one of `extensions` (e.g. {".jpg", ".png"}),
// in natural order of their file names. Throws FileError when the directory is missing or unreadable, or when
// such a file is a symbolic link to nothing (naming it).
std::vector<std::filesystem::path> list_files_naturally(const std::filesystem::path& directory,
                                                        const std::vector<std::string>& extensions);

}  // namespace layerscan
