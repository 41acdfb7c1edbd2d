#!/usr/bin/env bash
# The main job on the embedded default: render a sample stepped scan (bare-bed reference + a three-level
# staircase, with drift) and replay it, writing the height map, point cloud and summary into out/replay/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh layerscan
./build/daemon/layerscan sample --out out/sample
./build/daemon/layerscan replay --config configs/seed-report.json \
  --reference out/sample/reference --scan out/sample/scan --out out/replay
echo "rendered truth: levels 4.69 / 9.63 / 14.55 mm, bare bed 0 mm (out/sample/truth.json); results in out/replay/"
