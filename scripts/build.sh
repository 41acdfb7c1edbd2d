#!/usr/bin/env bash
# Configures and builds layerscan into build/ (warnings are errors). Usage: scripts/build.sh [targets...]
set -euo pipefail
cd "$(dirname "$0")/.."
# ccache, where installed, makes rebuilds in several checkouts of the tree cheap; it is not needed.
launcher=()
if command -v ccache >/dev/null; then launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache); fi
cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release -DLAYERSCAN_WERROR=ON "${launcher[@]}" >/dev/null
if [ $# -gt 0 ]; then
  cmake --build build -j "$(nproc)" --target "$@"
else
  cmake --build build -j "$(nproc)"
fi
