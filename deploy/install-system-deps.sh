#!/usr/bin/env bash
# Install the Debian packages voxlight needs, only when missing.
#   deploy/install-system-deps.sh            Mesa EGL/llvmpipe + python venv
#   deploy/install-system-deps.sh --browser  also Chromium for the browser tests
set -euo pipefail
pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1)
python3 -c 'import ensurepip, venv' 2>/dev/null || pkgs+=(python3-venv)
if [[ "${1:-}" == "--browser" ]]; then
  pkgs+=(chromium fonts-dejavu-core)
fi
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[[ ${#missing[@]} -eq 0 ]] && exit 0
echo "installing Debian packages: ${missing[*]}"
SUDO=""
[[ $(id -u) -ne 0 ]] && SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
