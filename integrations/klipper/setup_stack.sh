#!/usr/bin/env bash
# Sets up a real Klipper (AVR firmware running under simulavr) and a real Moonraker on this machine, from
# source trees fetched outside this repository, and checks the stack (issue 19). See README.md beside this file.
#
#   setup_stack.sh [options]            build what is missing, start simulavr + klippy + moonraker, wait for "ready"
#   setup_stack.sh --check [options]    ... then upload a G-code through [octoprint_compat] with print=true, wait for
#                                       print_stats.state == "complete", check the logs, and stop the stack
#   setup_stack.sh --stop RUN_DIR       stop a stack that an earlier call left running
#
# Options:
#   --klipper DIR --moonraker DIR --simulavr DIR --streaming-form-data DIR --inotify-simple DIR
#                       the source trees (or env LS_KLIPPER_SRC, LS_MOONRAKER_SRC, LS_SIMULAVR_SRC, LS_SFD_SRC,
#                       LS_INOTIFY_SRC; by default the folders of those names under $LS_KLIPPER_TREES, which
#                       defaults to /work/klipper-run)
#   --cache DIR         where builds are kept and reused (env LS_KLIPPER_CACHE; default $LS_KLIPPER_TREES/cache)
#   --run-dir DIR       where the running stack keeps its data, logs and sockets (default: a new /tmp/lsk.XXXXXX)
#   --keep              with --check: leave the stack running afterwards (else it is stopped, and its folder removed
#                       when the check passed)
#   --install-deps      apt-get install the Debian packages that are missing first
#   --include FILE      copy FILE (e.g. layerscan.cfg) beside printer.cfg and [include] it; repeatable
# Env: LS_KLIPPER_VERSION, LS_MOONRAKER_VERSION (the versions the hosts report, when the trees are not git
#      checkouts and carry no .version file); PYTHON (default /usr/bin/python3: Debian's, which sees the python3-*
#      packages); LS_SIMULAVR_RATE (avrsim.py's real-time pacing rate, default 0 = as fast as it can);
#      LS_READY_TIMEOUT (s, default 180); LS_PRINT_TIMEOUT (s, default 900).
# Exit codes: 0 ok, 1 a check failed, 2 usage or missing packages, 77 skipped (source trees absent).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PYTHON="${PYTHON:-/usr/bin/python3}"
trees="${LS_KLIPPER_TREES:-/work/klipper-run}"
klipper_src="${LS_KLIPPER_SRC:-$trees/klipper}"
moonraker_src="${LS_MOONRAKER_SRC:-$trees/moonraker}"
simulavr_src="${LS_SIMULAVR_SRC:-$trees/simulavr}"
sfd_src="${LS_SFD_SRC:-$trees/streaming-form-data}"
inotify_src="${LS_INOTIFY_SRC:-$trees/inotify_simple}"
cache="${LS_KLIPPER_CACHE:-}"
run_dir=""
mode=start
keep=0
install_deps=0
includes=()

usage() { sed -n '2,24p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }
while [ $# -gt 0 ]; do
  case "$1" in
    --check) mode=check ;;
    --stop) mode=stop; run_dir="${2:?--stop needs the run folder}"; shift ;;
    --keep) keep=1 ;;
    --install-deps) install_deps=1 ;;
    --include) includes+=("$(realpath "${2:?--include needs a file}")"); shift ;;
    --klipper) klipper_src="$2"; shift ;;
    --moonraker) moonraker_src="$2"; shift ;;
    --simulavr) simulavr_src="$2"; shift ;;
    --streaming-form-data) sfd_src="$2"; shift ;;
    --inotify-simple) inotify_src="$2"; shift ;;
    --cache) cache="$2"; shift ;;
    --run-dir) run_dir="$2"; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "unknown argument: $1" >&2; usage >&2; exit 2 ;;
  esac
  shift
done
cache="${cache:-$trees/cache}"

log() { printf '[setup_stack %s] %s\n' "$(date +%H:%M:%S)" "$*" >&2; }
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# ---------------------------------------------------------------------------------------------------------------
# Stopping: only the processes this script started, by the ids it wrote, and only while they are still ours.
stop_stack() {
  local dir="$1" name pid
  for name in moonraker klippy simulavr; do
    [ -f "$dir/run/$name.pid" ] || continue
    pid="$(cat "$dir/run/$name.pid")"
    if [ -r "/proc/$pid/cmdline" ] && tr '\0' ' ' <"/proc/$pid/cmdline" | grep -q -- "$dir"; then
      kill "$pid" 2>/dev/null || true
      for _ in $(seq 50); do [ -d "/proc/$pid" ] || break; sleep 0.1; done
      [ -d "/proc/$pid" ] && kill -9 "$pid" 2>/dev/null || true
      log "stopped $name ($pid)"
    fi
    rm -f "$dir/run/$name.pid"
  done
}
if [ "$mode" = stop ]; then
  stop_stack "$run_dir"
  exit 0
fi

# ---------------------------------------------------------------------------------------------------------------
# The source trees: absent means skipped (CI without them), never failed.
missing_trees=()
[ -f "$klipper_src/klippy/klippy.py" ] && [ -f "$klipper_src/scripts/avrsim.py" ] || missing_trees+=("klipper ($klipper_src)")
[ -f "$moonraker_src/moonraker/moonraker.py" ] || missing_trees+=("moonraker ($moonraker_src)")
[ -f "$simulavr_src/CMakeLists.txt" ] && [ -d "$simulavr_src/pysimulavr" ] || missing_trees+=("simulavr ($simulavr_src)")
[ -f "$sfd_src/src/streaming_form_data/_parser.c" ] || missing_trees+=("streaming-form-data ($sfd_src)")
[ -f "$inotify_src/inotify_simple.py" ] || missing_trees+=("inotify_simple ($inotify_src)")
if [ ${#missing_trees[@]} -gt 0 ]; then
  echo "skipped: source trees absent: ${missing_trees[*]} (see integrations/klipper/README.md)"
  exit 77
fi

# ---------------------------------------------------------------------------------------------------------------
# Debian packages (Debian 12). Klippy: scripts/klippy-requirements.txt; Moonraker: scripts/moonraker-requirements.txt.
apt_packages=(
  gcc-avr avr-libc binutils-avr make gcc g++ cmake swig python3-dev python3-setuptools  # firmware, simulavr
  python3-cffi python3-greenlet python3-jinja2 python3-serial                            # klippy
  python3-tornado python3-pil python3-distro python3-libnacl python3-lmdb python3-dbus-fast
  python3-importlib-metadata python3-smart-open                                          # moonraker
  curl
)
if [ "$install_deps" = 1 ]; then
  want=()
  for p in "${apt_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || want+=("$p")
  done
  if [ ${#want[@]} -gt 0 ]; then
    sudo=""; [ "$(id -u)" -ne 0 ] && sudo=sudo
    log "installing: ${want[*]}"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${want[@]}" >/dev/null
  fi
fi
missing_tools=()
for t in avr-gcc make gcc g++ cmake swig "$PYTHON" curl; do command -v "$t" >/dev/null || missing_tools+=("$t"); done
missing_mods="$("$PYTHON" - <<'EOF' 2>/dev/null || echo "$PYTHON"
import importlib
mods = {"cffi": "python3-cffi", "greenlet": "python3-greenlet", "jinja2": "python3-jinja2",
        "serial": "python3-serial", "tornado": "python3-tornado", "PIL": "python3-pil",
        "distro": "python3-distro", "libnacl": "python3-libnacl", "lmdb": "python3-lmdb",
        "dbus_fast": "python3-dbus-fast", "importlib_metadata": "python3-importlib-metadata",
        "smart_open": "python3-smart-open", "setuptools": "python3-setuptools"}
out = []
for m, p in mods.items():
    try:
        importlib.import_module(m)
    except Exception:
        out.append(p)
print(" ".join(out))
EOF
)"
[ -f "/usr/include/python3.11/Python.h" ] || [ -n "$("$PYTHON"-config --includes 2>/dev/null)" ] || missing_mods+=" python3-dev"
if [ ${#missing_tools[@]} -gt 0 ] || [ -n "${missing_mods// /}" ]; then
  echo "missing: ${missing_tools[*]} ${missing_mods} -- install with: apt-get install ${apt_packages[*]}" \
    "(or run with --install-deps)" >&2
  exit 2
fi

# ---------------------------------------------------------------------------------------------------------------
# Builds, kept in $cache and reused while their sources have not changed (a fingerprint of names, sizes, mtimes).
mkdir -p "$cache"
cache="$(cd "$cache" && pwd)"
fingerprint() { # DIR [SUBPATHS...]
  local dir="$1"; shift
  (cd "$dir" && find "${@:-.}" -path ./build -prune -o -type f -printf '%p %s %T@\n' 2>/dev/null | LC_ALL=C sort |
    sha1sum | cut -c1-16)
}
tree_version() { # DIR FALLBACK_FILE [OVERRIDE]: OVERRIDE, else git describe of a checkout, else a .version file
  if [ -n "${3:-}" ]; then echo "$3"; return; fi
  if [ -e "$1/.git" ]; then git -C "$1" describe --tags --always --dirty 2>/dev/null && return; fi
  if [ -s "$2" ]; then head -1 "$2"; return; fi
  echo "?"
}
timings=()

# simulavr with its Python module (Klipper docs/Debugging.md "Testing with simulavr": "make python; make build").
# Built in a copy: its setup.py finds the headers at ../../include, so the build folder must be <tree>/build, and
# cmake/get_git_version.sh needs "git describe" to give a version, which an exported tree cannot: a stand-in git
# on PATH answers for it.
build_simulavr() {
  local fp out="$cache/simulavr" t0
  fp="$(fingerprint "$simulavr_src")"
  if [ -f "$out/stamp" ] && [ "$(cat "$out/stamp")" = "$fp" ] && ls "$out"/src/build/pysimulavr/_pysimulavr*.so \
    >/dev/null 2>&1; then
    log "simulavr: reusing $out"
    return
  fi
  t0="$(now)"
  log "simulavr: building in $out (cmake + swig, a few minutes)"
  rm -rf "$out"; mkdir -p "$out/fakegit"
  cp -a "$simulavr_src" "$out/src"
  rm -rf "$out/src/build"
  cat >"$out/fakegit/git" <<'EOF'
#!/bin/sh
# stand-in for cmake/get_git_version.sh of an exported simulavr tree
case "$1" in log) echo exported ;; describe) echo release-1.1.0 ;; rev-parse) echo master ;; *) exit 0 ;; esac
EOF
  chmod +x "$out/fakegit/git"
  local pyinc pylib
  pyinc="$("$PYTHON" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
  pylib="$("$PYTHON" -c 'import sysconfig, os; print(os.path.join(sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("MULTIARCH") or "", sysconfig.get_config_var("LDLIBRARY")))')"
  [ -f "$pylib" ] || pylib="$("$PYTHON" -c 'import sysconfig, os; print(os.path.join(sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("LDLIBRARY")))')"
  (
    cd "$out/src"
    PATH="$out/fakegit:$PATH" nice -n 10 cmake -S . -B build -DBUILD_PYTHON=ON -DPYTHON_EXECUTABLE="$PYTHON" \
      -DPYTHON_INCLUDE_DIR="$pyinc" -DPYTHON_LIBRARY="$pylib" >"$out/cmake.log" 2>&1
    # the pysimulavr target names libsim_static.a as a file, not as a target: build the library first
    nice -n 10 make -C build -j"$(nproc)" sim_static >"$out/make.log" 2>&1
    nice -n 10 make -C build pysimulavr >>"$out/make.log" 2>&1
  ) || { log "simulavr build failed: see $out/cmake.log and $out/make.log"; tail -20 "$out/make.log" >&2; exit 1; }
  echo "$fp" >"$out/stamp"
  timings+=("simulavr build: $(elapsed "$t0") s")
}

# Klipper's AVR firmware for simulavr: atmega644p at 20 MHz with "Compile for simulavr software emulation"
# (CONFIG_SIMULAVR, src/avr/Kconfig; the same choices as config/generic-simulavr.cfg's header asks for), built out of
# tree with OUT= and KCONFIG_CONFIG= (klipper's Makefile), so the source tree stays untouched.
build_firmware() {
  local fp out="$cache/firmware" t0
  fp="$(fingerprint "$klipper_src" ./src ./Makefile ./scripts)"
  if [ -f "$out/stamp" ] && [ "$(cat "$out/stamp")" = "$fp" ] && [ -f "$out/klipper.elf" ]; then
    log "firmware: reusing $out/klipper.elf"
    return
  fi
  t0="$(now)"
  log "firmware: building $out/klipper.elf"
  rm -rf "$out"; mkdir -p "$out"
  cat >"$out/.config" <<'EOF'
CONFIG_LOW_LEVEL_OPTIONS=y
CONFIG_MACH_AVR=y
CONFIG_MACH_atmega644p=y
CONFIG_AVR_FREQ_20000000=y
CONFIG_CLOCK_FREQ=20000000
CONFIG_SERIAL=y
CONFIG_AVR_SERIAL_UART0=y
CONFIG_SERIAL_BAUD=250000
CONFIG_SIMULAVR=y
EOF
  (
    cd "$klipper_src"
    nice -n 10 make OUT="$out/" KCONFIG_CONFIG="$out/.config" PYTHON="$PYTHON" olddefconfig >"$out/build.log" 2>&1
    nice -n 10 make -j"$(nproc)" OUT="$out/" KCONFIG_CONFIG="$out/.config" PYTHON="$PYTHON" >>"$out/build.log" 2>&1
  ) || { log "firmware build failed: see $out/build.log"; tail -20 "$out/build.log" >&2; exit 1; }
  grep -q '^CONFIG_SIMULAVR=y' "$out/.config" || { log "firmware: CONFIG_SIMULAVR did not stick"; exit 1; }
  echo "$fp" >"$out/stamp"
  timings+=("firmware build: $(elapsed "$t0") s")
}

# Klippy and Moonraker run from copies, so that their compiled helpers (klippy/chelper/c_helper.so), byte code and
# .version files land in the cache and not in the fetched trees.
prepare_hosts() {
  local fp out="$cache/hosts" t0
  fp="$(fingerprint "$klipper_src" ./klippy ./scripts/avrsim.py)-$(fingerprint "$moonraker_src")"
  fp="$fp-$(fingerprint "$sfd_src" ./src)-$(fingerprint "$inotify_src" ./inotify_simple.py)"
  if [ -f "$out/stamp" ] && [ "$(cat "$out/stamp")" = "$fp" ] && ls "$out"/klipper/klippy/chelper/c_helper.so \
    "$out"/pylib/streaming_form_data/_parser*.so >/dev/null 2>&1; then
    log "klippy, moonraker: reusing $out"
    return
  fi
  t0="$(now)"
  log "klippy, moonraker: preparing $out"
  rm -rf "$out"; mkdir -p "$out/klipper/scripts" "$out/pylib"
  cp -a "$klipper_src/klippy" "$out/klipper/"
  cp -a "$klipper_src/scripts/avrsim.py" "$out/klipper/scripts/"
  # Moonraker registers these two as its "config_examples" and "docs" roots, and warns when they are missing
  cp -a "$klipper_src/config" "$klipper_src/docs" "$out/klipper/" 2>/dev/null || mkdir -p "$out/klipper/config" "$out/klipper/docs"
  tree_version "$klipper_src" "$klipper_src/klippy/.version" "${LS_KLIPPER_VERSION:-}" >"$out/klipper/klippy/.version.new"
  mv "$out/klipper/klippy/.version.new" "$out/klipper/klippy/.version"
  cp -a "$moonraker_src" "$out/moonraker"
  tree_version "$moonraker_src" "$moonraker_src/moonraker/.version" "${LS_MOONRAKER_VERSION:-}" >"$out/moonraker/moonraker/.version.new"
  mv "$out/moonraker/moonraker/.version.new" "$out/moonraker/moonraker/.version"
  # Not packaged in Debian 12: inotify_simple (pure Python, one file) and streaming-form-data (a C extension whose
  # generated _parser.c ships in its tree); Moonraker's file_manager and application import them at start.
  cp -a "$inotify_src/inotify_simple.py" "$out/pylib/"
  cp -a "$sfd_src/src/streaming_form_data" "$out/pylib/"
  (
    cd "$out/pylib/streaming_form_data"
    # shellcheck disable=SC2046
    nice -n 10 gcc -O2 -shared -fPIC $("$PYTHON" -c 'import sysconfig; print("-I" + sysconfig.get_paths()["include"])') \
      _parser.c -o "_parser$("$PYTHON" -c 'import sysconfig; print(sysconfig.get_config_var("EXT_SUFFIX"))')"
  ) || { log "streaming_form_data: compiling _parser.c failed"; exit 1; }
  # klippy compiles its C helper on first start; do it now so that start-up times are the stack's own
  (cd "$out/klipper/klippy" && nice -n 10 "$PYTHON" chelper/__init__.py) >"$out/chelper.log" 2>&1 ||
    { log "klippy chelper build failed: see $out/chelper.log"; exit 1; }
  echo "$fp" >"$out/stamp"
  timings+=("klippy/moonraker preparation: $(elapsed "$t0") s")
}

build_simulavr
build_firmware
prepare_hosts
hosts="$cache/hosts"

# ---------------------------------------------------------------------------------------------------------------
# The running stack: a folder laid out as Moonraker's data path ("printer_data": config, gcodes, logs, comms,
# database), sockets in it, a free loopback port for Moonraker's HTTP server.
if [ -z "$run_dir" ]; then
  run_dir="$(mktemp -d /tmp/lsk.XXXXXX)"  # short: Unix socket paths are limited to 107 bytes
fi
mkdir -p "$run_dir"
run_dir="$(cd "$run_dir" && pwd)"
data="$run_dir/printer_data"
mkdir -p "$run_dir/run" "$data"/{config,gcodes,logs,comms,database,misc}
: >"$data/misc/usb.ids"  # Moonraker downloads usb.ids when asked for USB peripherals unless the file exists
for name in simulavr klippy moonraker; do
  if [ -f "$run_dir/run/$name.pid" ] && [ -d "/proc/$(cat "$run_dir/run/$name.pid")" ]; then
    echo "a stack is already running in $run_dir: stop it first with $0 --stop $run_dir" >&2
    exit 2
  fi
done
port="$("$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
serial="$run_dir/run/pseudoserial"
klippy_sock="$run_dir/run/klippy.sock"
moonraker_sock="$data/comms/moonraker.sock"

# printer.cfg: pins and kinematics from klipper's config/generic-simulavr.cfg, microsteps and speeds lowered (below).
# Under simulavr the endstop pins (pulled up, nothing drives them) always read "triggered", so homing ends at once;
# homing_retract_dist: 0 skips the "still triggered after retract" check (as pedrolamas/docker-klipper-simulavr's
# kinematics-cartesian.cfg does). The thermistor ADCs read 0 (0 degC) for the first seconds and then a constant
# mid-scale value (about 103 degC with these sensors) whatever the heater does: SET_HEATER_TEMPERATURE with a target
# below that is reached at once, and a higher one never is (TEMPERATURE_WAIT would wait for ever, verify_heater would
# shut down). So the M104/M109/M140/M190 of a slicer's file are answered, not obeyed (gcode_macro rename_existing:
# klipper docs/Config_Reference.md), and extrusion is allowed cold (min_extrude_temp: 0). [virtual_sdcard],
# [pause_resume], [display_status] are what Moonraker needs of Klipper (moonraker docs/installation.md).
cat >"$data/config/printer.cfg" <<EOF
# Written by layerscan's integrations/klipper/setup_stack.sh for a simulavr MCU.
[mcu]
serial: $serial

# The simulated MCU runs about 10 times slower than a real 20 MHz AVR, and so does its step rate: at 200 mm/s with
# 16 microsteps (16000 steps/s) it shut down with "Timer too close". Hence 4 microsteps on X, Y, Z (20, 20, 100
# steps/mm) and speed limits that keep every axis at or under 2000 steps/s (Klipper caps a G-code's F to these).
[printer]
kinematics: cartesian
max_velocity: 100
max_accel: 3000
max_z_velocity: 20
max_z_accel: 100

[stepper_x]
step_pin: PA5
dir_pin: PA4
enable_pin: PA1
microsteps: 4
rotation_distance: 40
endstop_pin: ^PB0
position_min: -0.25
position_endstop: 0
position_max: 200
homing_retract_dist: 0

[stepper_y]
step_pin: PA3
dir_pin: PA2
enable_pin: PA1
microsteps: 4
rotation_distance: 40
endstop_pin: ^PB1
position_min: -0.25
position_endstop: 0
position_max: 200
homing_retract_dist: 0

[stepper_z]
step_pin: PC7
dir_pin: PC6
enable_pin: PA1
microsteps: 4
rotation_distance: 8
endstop_pin: ^PB2
position_min: 0.1
position_endstop: 0.5
position_max: 200
homing_retract_dist: 0

[extruder]
step_pin: PC3
dir_pin: PC2
enable_pin: PA1
microsteps: 16
rotation_distance: 33.500
nozzle_diameter: 0.500
filament_diameter: 1.750
heater_pin: PB4
sensor_type: EPCOS 100K B57560G104F
sensor_pin: PA7
control: pid
pid_Kp: 22.2
pid_Ki: 1.08
pid_Kd: 114
min_temp: 0
min_extrude_temp: 0
max_temp: 210

[heater_bed]
heater_pin: PB3
sensor_type: EPCOS 100K B57560G104F
sensor_pin: PA0
control: watermark
min_temp: 0
max_temp: 110

[fan]
pin: PD6

[virtual_sdcard]
path: $data/gcodes

[pause_resume]

[display_status]

[respond]

[gcode_macro M104]
rename_existing: M104.1
gcode:
  RESPOND PREFIX=sim MSG="heaters cannot heat under simulavr: M104 {rawparams} ignored"

[gcode_macro M109]
rename_existing: M109.1
gcode:
  RESPOND PREFIX=sim MSG="heaters cannot heat under simulavr: M109 {rawparams} ignored"

[gcode_macro M140]
rename_existing: M140.1
gcode:
  RESPOND PREFIX=sim MSG="heaters cannot heat under simulavr: M140 {rawparams} ignored"

[gcode_macro M190]
rename_existing: M190.1
gcode:
  RESPOND PREFIX=sim MSG="heaters cannot heat under simulavr: M190 {rawparams} ignored"

# Calls the remote method that --check's agent registers (moonraker docs/external_api/extensions.md, "Remote Method
# Example"); a layer-change line of the check's G-code runs it.
[gcode_macro STACK_CHECK_LAYER]
gcode:
  {action_call_remote_method("layerscan_stack_check_layer", layer=params.LAYER|default(0)|int)}
EOF

for included in "${includes[@]}"; do
  cp "$included" "$data/config/"
  printf '\n[include %s]\n' "$(basename "$included")" >>"$data/config/printer.cfg"
done

# moonraker.conf: options from moonraker docs/configuration.md. provider: none (no systemd here), trusted loopback
# clients (the octoprint_compat upload is plain HTTP), no announcements feed (it would go to the internet).
cat >"$data/config/moonraker.conf" <<EOF
# Written by layerscan's integrations/klipper/setup_stack.sh.
[server]
host: 127.0.0.1
port: $port
klippy_uds_address: $klippy_sock

[machine]
provider: none
validate_service: False

[authorization]
trusted_clients:
  127.0.0.0/8
  ::1/128

[file_manager]
enable_object_processing: False

[announcements]
enable_moonlight: False

[octoprint_compat]

[history]
EOF

cat >"$run_dir/stack.env" <<EOF
LS_STACK_DIR=$run_dir
LS_MOONRAKER_URL=http://127.0.0.1:$port
LS_MOONRAKER_SOCK=$moonraker_sock
LS_KLIPPY_SOCK=$klippy_sock
LS_KLIPPY_LOG=$data/logs/klippy.log
LS_MOONRAKER_LOG=$data/logs/moonraker.log
LS_GCODES=$data/gcodes
EOF
cat >"$run_dir/stop.sh" <<EOF
#!/usr/bin/env bash
exec "$here/setup_stack.sh" --stop "$run_dir"
EOF
chmod +x "$run_dir/stop.sh"

# The helper that talks to Moonraker (JSON-RPC on its Unix socket, each message ending with 0x03: moonraker
# docs/external_api/introduction.md) and, for the upload, HTTP.
cat >"$run_dir/stackctl.py" <<'PYEOF'
"""setup_stack.sh's client for Moonraker: wait-ready, position, check."""
import asyncio, json, os, re, sys, time, urllib.request, uuid

ENV = dict(line.strip().split("=", 1) for line in open(os.path.join(os.path.dirname(__file__), "stack.env")) if "=" in line)


class Moonraker:
    def __init__(self):
        self.reader = self.writer = None
        self.next_id = 1
        self.pending = {}
        self.gcode_responses = []
        self.remote_calls = []
        self.status = {}
        self.task = None

    async def connect(self, path, timeout):
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.reader, self.writer = await asyncio.open_unix_connection(path, limit=20 * 1024 * 1024)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.2)
        self.task = asyncio.ensure_future(self._read())

    async def _read(self):
        while True:
            try:
                data = await self.reader.readuntil(b"\x03")
            except (asyncio.IncompleteReadError, ConnectionError):
                for fut in self.pending.values():
                    if not fut.done():
                        fut.set_exception(ConnectionError("moonraker closed the socket"))
                return
            msg = json.loads(data[:-1])
            if "id" in msg and msg["id"] in self.pending:
                self.pending.pop(msg["id"]).set_result(msg)
            elif msg.get("method") == "notify_gcode_response":
                self.gcode_responses.extend(msg.get("params", []))
            elif msg.get("method") == "notify_status_update":
                for obj, fields in msg["params"][0].items():
                    self.status.setdefault(obj, {}).update(fields)
            elif msg.get("method") == "layerscan_stack_check_layer":
                self.remote_calls.append((time.monotonic(), msg.get("params", {})))

    async def call(self, method, params=None, timeout=120.0):
        rid = self.next_id
        self.next_id += 1
        fut = asyncio.get_event_loop().create_future()
        self.pending[rid] = fut
        req = {"jsonrpc": "2.0", "method": method, "id": rid}
        if params is not None:
            req["params"] = params
        self.writer.write(json.dumps(req).encode() + b"\x03")
        await self.writer.drain()
        msg = await asyncio.wait_for(fut, timeout)
        if "error" in msg:
            raise RuntimeError("%s: %s" % (method, msg["error"].get("message", msg["error"])))
        return msg["result"]


def http_json(path, data=None, headers=None):
    req = urllib.request.Request(ENV["LS_MOONRAKER_URL"] + path, data=data, headers=headers or {})
    with urllib.request.urlopen(req, timeout=60) as resp:
        return json.loads(resp.read())


async def wait_ready(timeout):
    t0 = time.monotonic()
    mr = Moonraker()
    await mr.connect(ENV["LS_MOONRAKER_SOCK"], timeout)
    while True:
        info = await mr.call("server.info")
        if info.get("klippy_state") == "ready":
            break
        if time.monotonic() - t0 > timeout:
            raise SystemExit("klippy not ready after %ds: %s" % (timeout, info.get("klippy_state")))
        await asyncio.sleep(0.5)
    # and the same through HTTP, as a slicer or a browser sees it
    server = http_json("/server/info")["result"]
    printer = http_json("/printer/info")["result"]
    print("ready after %.1f s: moonraker %s (api %s), klipper %s, klippy_state=%s, printer state=%s" % (
        time.monotonic() - t0, server.get("moonraker_version"), server.get("api_version_string"),
        printer.get("software_version"), server.get("klippy_state"), printer.get("state")))
    if server.get("failed_components") or server.get("warnings"):
        print("moonraker failed_components=%s warnings=%s" % (server.get("failed_components"), server.get("warnings")))


def parse_position(lines):
    """The 'toolhead:' line of GET_POSITION's answer (klippy/toolhead.py / gcode_move)."""
    for text in lines:
        m = re.search(r"toolhead: X:(\S+) Y:(\S+) Z:(\S+) E:(\S+)", text)
        if m:
            return [float(v) for v in m.groups()]
    return None


async def position(mr, script):
    """printer.gcode.script with M400 + GET_POSITION: returns (GET_POSITION's toolhead, toolhead.position, s)."""
    mr.gcode_responses.clear()
    t0 = time.monotonic()
    await mr.call("printer.gcode.script", {"script": script + "\nM400\nGET_POSITION"}, timeout=600)
    spent = time.monotonic() - t0
    for _ in range(50):  # the answer's notification may trail the request's result by a moment
        if parse_position(mr.gcode_responses):
            break
        await asyncio.sleep(0.1)
    reported = parse_position(mr.gcode_responses)
    queried = (await mr.call("printer.objects.query", {"objects": {"toolhead": ["position"]}}))["status"]["toolhead"]["position"]
    return reported, queried, spent


CHECK_GCODE = """; layerscan integrations/klipper/setup_stack.sh --check: a 3-layer square
SET_PRINT_STATS_INFO TOTAL_LAYER=3
; a slicer's heating lines: answered by printer.cfg's sim macros, not obeyed
M140 S60
M104 S200
M190 S60
M109 S200
; Klipper's own heater commands, with targets the simulated thermistors already read as reached
SET_HEATER_TEMPERATURE HEATER=heater_bed TARGET=60
SET_HEATER_TEMPERATURE HEATER=extruder TARGET=90
TEMPERATURE_WAIT SENSOR=extruder MINIMUM=85
G28
G90
M83
G92 E0
{layers}
G1 Z10 F600
G1 X0 Y0 F6000
TURN_OFF_HEATERS
M84
"""
LAYER = """;LAYER_CHANGE
;Z:{z:.2f}
SET_PRINT_STATS_INFO CURRENT_LAYER={n}
STACK_CHECK_LAYER LAYER={n}
G1 Z{z:.2f} F600
G1 X20 Y20 F6000
G1 X40 Y20 E0.8 F1800
G1 X40 Y40 E0.8
G1 X20 Y40 E0.8
G1 X20 Y20 E0.8
G1 E-0.5 F1800
G1 E0.5 F1800"""


def multipart(fields, filename, content):
    boundary = uuid.uuid4().hex
    body = b""
    for name, value in fields.items():
        body += ("--%s\r\nContent-Disposition: form-data; name=\"%s\"\r\n\r\n%s\r\n" % (boundary, name, value)).encode()
    body += ("--%s\r\nContent-Disposition: form-data; name=\"file\"; filename=\"%s\"\r\n"
             "Content-Type: application/octet-stream\r\n\r\n" % (boundary, filename)).encode()
    body += content + ("\r\n--%s--\r\n" % boundary).encode()
    return body, "multipart/form-data; boundary=" + boundary


def scan_logs():
    """Lines in klippy.log and moonraker.log that tell of an error. Known benign lines are reported apart."""
    bad, known = [], []
    benign = [r"configured for \d+Mhz but running at \d+Mhz",  # the simulated MCU is slower than real time
              r"Module libcamera unavailable"]  # no cameras through libcamera here (moonraker's webcam support)
    pats = {
        ENV["LS_KLIPPY_LOG"]: r"Traceback|Internal error|Transition to shutdown|MCU '.*' shutdown|^!! |Error (on|in|loading)|Timer too close|Lost communication",
        ENV["LS_MOONRAKER_LOG"]: r"Traceback|\bError\b|\berror\b|Exception|Failed|failed",
    }
    for path, pat in pats.items():
        with open(path, errors="replace") as f:
            for line in f:
                if re.search(pat, line):
                    (known if any(re.search(b, line) for b in benign) else bad).append("%s: %s" % (os.path.basename(path), line.rstrip()))
                elif any(re.search(b, line) for b in benign):
                    known.append("%s: %s" % (os.path.basename(path), line.rstrip()))
    return bad, known


def mcu_speed():
    """The MCU clock klippy measured (last 'freq=' of its Stats lines) against the firmware's 20 MHz."""
    freq = None
    with open(ENV["LS_KLIPPY_LOG"], errors="replace") as f:
        for line in f:
            m = re.search(r"^Stats .* freq=(\d+)", line)
            if m:
                freq = int(m.group(1))
    return freq


async def check(print_timeout):
    failures = []
    mr = Moonraker()
    await mr.connect(ENV["LS_MOONRAKER_SOCK"], 30)
    # identify as an agent and register a remote method: what layerscan's daemon does (issue 19)
    ident = await mr.call("server.connection.identify", {
        "client_name": "layerscan-stack-check", "version": "0", "type": "agent", "url": "http://127.0.0.1/"})
    await mr.call("connection.register_remote_method", {"method_name": "layerscan_stack_check_layer"})
    agents = (await mr.call("server.extensions.list"))["agents"]
    print("identified as agent (connection %s); agents: %s" % (ident.get("connection_id"), [a["name"] for a in agents]))
    await mr.call("printer.objects.subscribe", {"objects": {"print_stats": None, "toolhead": ["position"]}})

    # printer.gcode.script with M400 + GET_POSITION returns once the move is done; the position it prints
    # (gcode response) and toolhead.position agree with the commanded one
    reported, queried, spent = await position(mr, "G28")
    print("G28 + M400 + GET_POSITION: %.1f s, toolhead %s, toolhead.position %s" % (spent, reported, queried))
    target = [23.0, 31.5, 4.2]
    reported, queried, spent = await position(mr, "G90\nG1 X%.1f Y%.1f Z%.1f F6000" % tuple(target))
    print("G1 X23 Y31.5 Z4.2 F6000 + M400 + GET_POSITION: %.1f s, "
          "GET_POSITION toolhead %s, toolhead.position %s" % (spent, reported, queried))
    if reported is None or any(abs(a - b) > 1e-6 for a, b in zip(reported[:3], target)):
        failures.append("GET_POSITION toolhead %s != %s" % (reported, target))
    if any(abs(a - b) > 1e-6 for a, b in zip(queried[:3], target)):
        failures.append("toolhead.position %s != %s" % (queried, target))

    # upload through [octoprint_compat] with print=true, as PrusaSlicer/Cura/OrcaSlicer do
    gcode = CHECK_GCODE.format(layers="\n".join(LAYER.format(n=n, z=0.3 * n) for n in (1, 2, 3))).encode()
    body, ctype = multipart({"print": "true"}, "layerscan_stack_check.gcode", gcode)
    t0 = time.monotonic()
    up = http_json("/api/files/local", data=body, headers={"Content-Type": ctype})
    print("uploaded via /api/files/local: %s" % json.dumps(up)[:300])
    states = []
    targets = set()
    state = None
    while time.monotonic() - t0 < print_timeout:
        q = (await mr.call("printer.objects.query", {"objects": {"print_stats": None, "extruder": ["target", "temperature"]}}))["status"]
        st = q["print_stats"]
        if state == "printing":
            targets.add(q["extruder"]["target"])
        if st["state"] != state:
            state = st["state"]
            states.append((round(time.monotonic() - t0, 1), state))
            print("  %6.1f s print_stats.state=%s filename=%s" % (time.monotonic() - t0, state, st.get("filename")))
        if state in ("complete", "error", "cancelled"):
            break
        await asyncio.sleep(0.5)
    wall = time.monotonic() - t0
    print("print: %.1f s wall, print_duration %.1f s, total_duration %.1f s, layer %s/%s" % (
        wall, st.get("print_duration", 0), st.get("total_duration", 0),
        st.get("info", {}).get("current_layer"), st.get("info", {}).get("total_layer")))
    if state != "complete":
        failures.append("print ended in state %s (message %r) after %.0f s" % (state, st.get("message"), wall))
    if st.get("info", {}).get("current_layer") != 3:
        failures.append("print_stats.info.current_layer = %s, not 3" % st.get("info", {}).get("current_layer"))
    if "paused" in [s for _, s in states]:
        failures.append("the print paused")
    print("extruder targets seen while printing: %s" % sorted(targets))
    if 90.0 not in targets:
        failures.append("SET_HEATER_TEMPERATURE TARGET=90 not seen (targets %s)" % sorted(targets))
    layers = [c[1].get("layer") for c in mr.remote_calls]
    print("remote method layerscan_stack_check_layer called by Klipper for layers %s" % layers)
    if layers != [1, 2, 3]:
        failures.append("remote method calls %s, not [1, 2, 3]" % layers)
    hist = (await mr.call("server.history.list", {"limit": 1}))["jobs"]
    if hist:
        print("history: %s %s" % (hist[0].get("filename"), hist[0].get("status")))
        if hist[0].get("status") != "completed":
            failures.append("history says %s" % hist[0].get("status"))
    store = (await mr.call("server.gcode_store", {"count": 1000}))["gcode_store"]
    errs = [g["message"] for g in store if g["type"] == "response" and g["message"].startswith("!!")]
    if errs:
        failures.append("G-code errors: %s" % errs)
    reported, queried, _ = await position(mr, "")
    print("after the print: GET_POSITION toolhead %s, toolhead.position %s" % (reported, queried))
    if reported is None or any(abs(a - b) > 1e-6 for a, b in zip(reported[:3], [0.0, 0.0, 10.0])):
        failures.append("final position %s, not X0 Y0 Z10" % reported)

    freq = mcu_speed()
    if freq:
        print("simulated MCU: klippy measures %.2f MHz for a 20 MHz firmware: %.1f x slower than real time"
              % (freq / 1e6, 20e6 / freq))
    bad, known = scan_logs()
    for line in known[:3]:
        print("known, not an error: " + line)
    for line in bad:
        print("LOG: " + line)
    if bad:
        failures.append("%d error lines in klippy.log/moonraker.log" % len(bad))
    for f in failures:
        print("FAIL: " + f)
    print("check: %d passed, %d failed" % (1 if not failures else 0, 1 if failures else 0))
    return 1 if failures else 0


def main():
    cmd = sys.argv[1]
    if cmd == "wait-ready":
        asyncio.run(wait_ready(float(sys.argv[2])))
    elif cmd == "position":
        async def run():
            mr = Moonraker()
            await mr.connect(ENV["LS_MOONRAKER_SOCK"], 10)
            print(await position(mr, sys.argv[2] if len(sys.argv) > 2 else ""))
        asyncio.run(run())
    elif cmd == "check":
        sys.exit(asyncio.run(check(float(sys.argv[2]))))


if __name__ == "__main__":
    main()
PYEOF

# ---------------------------------------------------------------------------------------------------------------
# Start: simulavr (scripts/avrsim.py, PYTHONPATH to the built pysimulavr; -s must match CONFIG_CLOCK_FREQ),
# klippy (-a: its API socket for Moonraker), Moonraker (-d: data path). Not niced: their speed is the stack's speed.
started_ok=0
cleanup_on_error() { if [ "$started_ok" = 0 ]; then log "start failed; logs in $data/logs and $run_dir/logs"; stop_stack "$run_dir"; fi; }
trap cleanup_on_error EXIT
mkdir -p "$run_dir/logs"
t_start="$(now)"
(
  cd "$run_dir"
  PYTHONPATH="$(echo "$cache"/simulavr/src/build/pysimulavr)" exec setsid "$PYTHON" \
    "$hosts/klipper/scripts/avrsim.py" -m atmega644 -s 20000000 -b 250000 -r "${LS_SIMULAVR_RATE:-0}" -p "$serial" \
    "$cache/firmware/klipper.elf" >"$run_dir/logs/simulavr.log" 2>&1 </dev/null
) &
echo $! >"$run_dir/run/simulavr.pid"
for _ in $(seq 100); do [ -L "$serial" ] && break; sleep 0.1; done
[ -L "$serial" ] || { log "simulavr did not create $serial"; cat "$run_dir/logs/simulavr.log" >&2; exit 1; }
(
  cd "$run_dir"
  exec setsid "$PYTHON" "$hosts/klipper/klippy/klippy.py" "$data/config/printer.cfg" -l "$data/logs/klippy.log" \
    -a "$klippy_sock" >"$run_dir/logs/klippy.out" 2>&1 </dev/null
) &
echo $! >"$run_dir/run/klippy.pid"
(
  cd "$run_dir"
  PYTHONPATH="$hosts/pylib" PYTHONPYCACHEPREFIX="$cache/pycache" exec setsid "$PYTHON" \
    "$hosts/moonraker/moonraker/moonraker.py" -d "$data" -c "$data/config/moonraker.conf" \
    -l "$data/logs/moonraker.log" >"$run_dir/logs/moonraker.out" 2>&1 </dev/null
) &
echo $! >"$run_dir/run/moonraker.pid"
"$PYTHON" "$run_dir/stackctl.py" wait-ready "${LS_READY_TIMEOUT:-180}"
timings+=("start-up to klippy ready: $(elapsed "$t_start") s")
started_ok=1
trap - EXIT

for t in "${timings[@]}"; do log "$t"; done
cat <<EOF
stack running in $run_dir
  Moonraker HTTP:   http://127.0.0.1:$port   (e.g. curl http://127.0.0.1:$port/printer/info)
  Moonraker socket: $moonraker_sock   (JSON-RPC, messages end with 0x03)
  klippy socket:    $klippy_sock
  logs:             $data/logs/klippy.log  $data/logs/moonraker.log  $run_dir/logs/
  settings:         $run_dir/stack.env
  stop:             $run_dir/stop.sh   (or: $0 --stop $run_dir)
EOF

if [ "$mode" = check ]; then
  rc=0
  "$PYTHON" "$run_dir/stackctl.py" check "${LS_PRINT_TIMEOUT:-900}" || rc=$?
  if [ "$keep" = 1 ]; then
    log "stack left running (--keep): $run_dir/stop.sh"
  else
    stop_stack "$run_dir"
    if [ "$rc" = 0 ]; then rm -rf "$run_dir"; else log "logs kept in $run_dir"; fi
  fi
  exit "$rc"
fi
