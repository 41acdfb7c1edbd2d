#!/usr/bin/env bash
# Installs what is needed, builds everything and runs the test suite. Tests that use the study's real data
# read ../shared/data in place and say that they skipped when it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh
cd build
ctest --output-on-failure -j "$(nproc)" --timeout 600
