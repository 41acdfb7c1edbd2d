#!/usr/bin/env bash
# The main job on the embedded default: `layerscan demo` prints the bundled part (daemon/demo/) on the virtual
# printer with a defect injected part-way, scans every layer, compares with the STL and writes the report into
# out/demo/ (report.html, report.json, layers/NNNN/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh layerscan
rm -rf out/demo
./build/daemon/layerscan demo --out out/demo
