#!/usr/bin/env bash
# Checks that every C++ source file in the repository matches .clang-format (CI runs this). To fix:
#   git ls-files '*.cc' '*.h' | xargs clang-format -i
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
git ls-files '*.cc' '*.h' | xargs clang-format --dry-run --Werror
echo "clang-format: $(git ls-files '*.cc' '*.h' | wc -l) files clean"
