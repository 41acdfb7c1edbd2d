#!/usr/bin/env bash
# Installs layerscan's build and test dependencies from Debian 12's packages (only what is missing).
set -euo pipefail

packages=(
  build-essential cmake ninja-build pkg-config git
  libopencv-dev libeigen3-dev libcgal-dev libserialport-dev nlohmann-json3-dev
  libjpeg-dev  # libjpeg-turbo directly: corrupt-data warnings name the frame (common/image_file.h)
  # PNG and TIFF images without OpenCV's imgcodecs, which links ~220 libraries and slows every start (issue 17;
  # common/image_codec.h); V4L2 cameras use the kernel's videodev2.h (linux-libc-dev, part of build-essential)
  libpng-dev libtiff-dev
  libturbojpeg0-dev  # bench_frame_path: TurboJPEG decoding straight to the grey the line extractor reads
  catch2 libcli11-dev libspdlog-dev libcpp-httplib-dev
  # test peers: a real printer host (Printrun) and pty tools
  python3 printrun socat
  # `layerscan serve` tests: curl as the slicers' uploaders, a real browser for the web page
  curl chromium chromium-driver
  # house rules: every source file is clang-format clean (scripts/check-format.sh, run by CI)
  clang-format
)

missing=()
for package in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$package")
  fi
done
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi

sudo=""
if [ "$(id -u)" -ne 0 ]; then
  sudo="sudo"
fi
echo "installing: ${missing[*]}" >&2
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
