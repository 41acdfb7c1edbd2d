#!/usr/bin/env bash
# Configures and builds layerscan into build/ (warnings are errors). Usage: scripts/build.sh [targets...]
set -euo pipefail
cd "$(dirname "$0")/.."
cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release -DLAYERSCAN_WERROR=ON >/dev/null
if [ $# -gt 0 ]; then
  cmake --build build -j "$(nproc)" --target "$@"
else
  cmake --build build -j "$(nproc)"
fi
