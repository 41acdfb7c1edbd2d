#!/bin/sh
# Builds the G-code fuzz target with clang and runs it for SECONDS (default 60) on a seed corpus made of the
# first lines of each shared slicer file (written to a scratch directory, never into the repository).
set -eu
root=$(cd "$(dirname "$0")/../.." && pwd)
build=${BUILD_DIR:-$root/build-fuzz}
seconds=${1:-60}
CXX=${CXX:-clang++-14} cmake -S "$root/tests/fuzz" -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo >/dev/null
ninja -C "$build" -j2 gcode_parser_fuzz gcode_line_fuzz
corpus=$(mktemp -d)
trap 'rm -rf "$corpus"' EXIT
for file in "$root"/../shared/data/gcode/*.gcode; do
  [ -f "$file" ] || continue
  head -c 6000 "$file" > "$corpus/$(basename "$file").head"
  tail -c 4000 "$file" > "$corpus/$(basename "$file").tail"
done
printf 'G28\nG1X10Y-2.5E.3F1800\nN3 G1 X1*90\nM117 hi\n;LAYER:0\nG2 X1 Y1 I1 J0\n' > "$corpus/words"
"$build/gcode_parser_fuzz" -max_total_time="$seconds" -max_len=8192 -rss_limit_mb=1024 "$corpus"
lines=$(mktemp -d)
trap 'rm -rf "$corpus" "$lines"' EXIT
printf 'G1X10Y-2.5E.3F1800 ; c' > "$lines/a"
printf 'N12 M117 hello*7' > "$lines/b"
printf 'SET_PRINT_STATS_INFO CURRENT_LAYER=3' > "$lines/c"
"$build/gcode_line_fuzz" -max_total_time="$seconds" -max_len=512 "$lines"
