#!/usr/bin/env bash
# Installs the Debian packages mapreview needs, once; a no-op when all are present.
#   open3d: libusb-1.0-0 and the GL/X libraries it links (absent on slim images)
#   browser tests: chromium (driven by the PyPI playwright package, never `playwright install`)
set -euo pipefail
packages=(python3-venv libusb-1.0-0 libegl1 libgl1 libx11-6 libudev1 libidn2-0 chromium)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing Debian packages: ${missing[*]}"
sudo=""
[ "$(id -u)" -ne 0 ] && sudo="sudo"
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
$sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
