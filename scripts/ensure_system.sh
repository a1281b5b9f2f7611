#!/usr/bin/env bash
# Make sure the system libraries actaim2 needs are present:
#   * a Vulkan device for SAPIEN (on a CPU machine: Mesa lavapipe >= 24.3),
#   * libusb-1.0 (``import open3d`` fails without it).
# Installs them with apt when the machine has apt and we are root; otherwise
# prints exactly what to install and exits non-zero.
set -euo pipefail

need_mesa=0
need_usb=0

mesa_version() {
  dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true
}

have_gpu_vulkan() {
  # A vendor GPU driver (NVIDIA ships its own ICD) makes lavapipe unnecessary.
  ls /usr/share/vulkan/icd.d/ /etc/vulkan/icd.d/ 2>/dev/null | grep -q -i nvidia
}

version_ge() {  # version_ge A B : A >= B (dpkg ordering)
  dpkg --compare-versions "$1" ge "$2"
}

if ! have_gpu_vulkan; then
  v=$(mesa_version)
  if [ -z "$v" ] || ! version_ge "${v#*:}" "24.3"; then
    need_mesa=1
  fi
fi
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  need_usb=1
fi

if [ "$need_mesa" = 0 ] && [ "$need_usb" = 0 ]; then
  exit 0
fi

debian_major=""
if [ -r /etc/debian_version ]; then
  debian_major=$(cut -d. -f1 /etc/debian_version)
fi

explain() {
  echo "actaim2 set-up: missing system packages." >&2
  [ "$need_mesa" = 1 ] && echo "  - a Vulkan device: install Mesa lavapipe >= 24.3 (Debian 12: 'apt-get install -t bookworm-backports mesa-vulkan-drivers'; Debian 13 / Ubuntu 24.10+: 'apt-get install mesa-vulkan-drivers'), or a GPU Vulkan driver." >&2
  [ "$need_usb" = 1 ] && echo "  - libusb-1.0 (needed by open3d): 'apt-get install libusb-1.0-0'." >&2
  exit 1
}

if ! command -v apt-get >/dev/null 2>&1 || [ "$(id -u)" != 0 ]; then
  explain
fi

export DEBIAN_FRONTEND=noninteractive
pkgs=()
[ "$need_usb" = 1 ] && pkgs+=(libusb-1.0-0)
if [ "$need_mesa" = 1 ] && [ "$debian_major" = 12 ]; then
  src=/etc/apt/sources.list.d/actaim2-bookworm-backports.sources
  if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
    cat > "$src" <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  apt-get update -qq
  apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null 2>&1
elif [ "$need_mesa" = 1 ]; then
  apt-get update -qq
  pkgs+=(mesa-vulkan-drivers libvulkan1)
else
  apt-get update -qq
fi
if [ "${#pkgs[@]}" -gt 0 ]; then
  apt-get install -y -qq "${pkgs[@]}" >/dev/null 2>&1
fi

v=$(mesa_version)
if ! have_gpu_vulkan && { [ -z "$v" ] || ! version_ge "${v#*:}" "24.3"; }; then
  echo "actaim2 set-up: installed mesa-vulkan-drivers $v, but SAPIEN needs lavapipe >= 24.3." >&2
  explain
fi
echo "actaim2 set-up: system packages ready (mesa-vulkan-drivers ${v:-n/a})."
