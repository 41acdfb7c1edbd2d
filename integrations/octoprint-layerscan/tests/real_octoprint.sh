#!/usr/bin/env bash
# The plugin inside a real OctoPrint (tests/real_octoprint.py says what is checked). OctoPrint is not part of this
# repository and CI cannot fetch it: without a source tree this says "skipped" and exits 77.
#
#   bash integrations/octoprint-layerscan/tests/real_octoprint.sh --octoprint TREE [--pylib DIR] \
#        [--layerscan build/daemon/layerscan] [--kill-mid-scan] [other real_octoprint.py options]
#
# TREE: OctoPrint's source tree, e.g. tag 1.10.3 exported from its git repository
#   (git -C OctoPrint.git archive 1.10.3 | tar -x -C TREE). It runs on Debian 12's python3 packages (installed
#   below) plus five small pure-Python modules Debian 12 lacks or has too old, exported from their repositories
#   into DIR: flask_assets.py (miracle2k/flask-assets 2.1.0, src/), pylru.py (jlhutch/pylru v1.2.1), sarge/
#   (vsajip/sarge 0.1.7.post1), class_doc.py (danields761/class-doc 0.2.6) and flask_babel/ (python-babel/
#   flask-babel v3.1.0: OctoPrint needs Babel(app, locale_selector=...), Debian's 2.0 lacks it). The bundled
#   plugins FileCheck, FirmwareCheck and PiSupport are not needed.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"

tree=""
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --octoprint) tree="${2:-}"; args+=("$1" "${2:-}"); shift 2 ;;
    *) args+=("$1"); shift ;;
  esac
done
if [ -z "$tree" ] || [ ! -f "$tree/src/octoprint/__init__.py" ]; then
  echo "skipped: no OctoPrint source tree (give --octoprint TREE)"
  exit 77
fi
if ! printf '%s\n' "${args[@]}" | grep -qx -- "--layerscan"; then
  args+=(--layerscan "$here/../../../build/daemon/layerscan")
fi

packages=(
  python3-pip python3-argon2 python3-babel python3-blinker python3-cachelib python3-click python3-colorlog
  python3-emoji python3-feedparser python3-filetype python3-flask python3-flask-limiter python3-flask-login
  python3-frozendict python3-future python3-jinja2 python3-markdown python3-markupsafe python3-more-itertools
  python3-netaddr python3-netifaces python3-passlib python3-pathvalidate python3-pkginfo python3-psutil
  python3-pydantic python3-regex python3-requests python3-semantic-version python3-sentry-sdk python3-serial
  python3-setuptools python3-tornado python3-tz python3-unidecode python3-watchdog python3-webassets
  python3-websocket python3-werkzeug python3-wheel python3-wrapt python3-yaml python3-zeroconf
  python3-zipstream-ng
)
missing=()
for package in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -ne 0 ] && sudo="sudo"
  echo "installing: ${missing[*]}" >&2
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
# Debian's python3: its packages are the ones installed above.
exec /usr/bin/python3 "$here/real_octoprint.py" "${args[@]}"
