#!/usr/bin/env bash
# Install the Debian packages voxlight needs, only when missing.  The container
# images run this same script (deploy/Dockerfile), so `make run` and the images
# install the same things.
#   deploy/install-system-deps.sh              Mesa EGL/llvmpipe + python venv
#   deploy/install-system-deps.sh --browser    also Chromium for the browser tests
#   deploy/install-system-deps.sh --cluster    also nginx, the router of `make cluster`
#   deploy/install-system-deps.sh --pacs       also Orthanc + its DICOMweb plugin (the DICOMweb tests)
#   deploy/install-system-deps.sh --containers also podman and mmdebstrap (make image)
# (flags combine)
set -euo pipefail
pkgs=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1)
python3 -c 'import ensurepip, venv' 2>/dev/null || pkgs+=(python3-venv)
for flag in "$@"; do
  case "$flag" in
    --browser) pkgs+=(chromium fonts-dejavu-core) ;;
    --cluster) pkgs+=(nginx) ;;
    --pacs) pkgs+=(orthanc orthanc-dicomweb) ;;
    --containers) pkgs+=(podman mmdebstrap) ;;
    *) echo "install-system-deps.sh: unknown option $flag (--browser, --cluster, --pacs, --containers)" >&2; exit 2 ;;
  esac
done
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[[ ${#missing[@]} -eq 0 ]] && exit 0
echo "installing Debian packages: ${missing[*]}"
SUDO=""
[[ $(id -u) -ne 0 ]] && SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
# Packages whose system service must not start: `make cluster` runs its own nginx with its
# own configuration (Debian's would take port 80), and the tests run their own Orthanc on a
# free loopback port with its own storage.
own_services=()
for svc in nginx orthanc; do
  [[ " ${missing[*]} " == *" $svc "* ]] && own_services+=("$svc")
done
if [[ ${#own_services[@]} -gt 0 && ! -e /usr/sbin/policy-rc.d ]]; then
  # invoke-rc.d asks this script whether a package may start its service
  printf '#!/bin/sh\nexit 101\n' | $SUDO tee /usr/sbin/policy-rc.d >/dev/null
  $SUDO chmod 755 /usr/sbin/policy-rc.d
  trap '$SUDO rm -f /usr/sbin/policy-rc.d' EXIT
fi
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
if [[ ${#own_services[@]} -gt 0 && -d /run/systemd/system ]]; then
  for svc in "${own_services[@]}"; do
    $SUDO systemctl disable --quiet "$svc.service" || true  # nor at the next boot
  done
fi
