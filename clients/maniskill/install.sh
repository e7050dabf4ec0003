#!/usr/bin/env bash
# Makes (or reuses) the Python environment of the ManiSkill3 client: mani-skill 3.0.1, SAPIEN 3.0.3,
# PyTorch 2.13.0, mplib 0.1.1 (its motion planner; it pins numpy < 2), openpi-client 0.1.2 and this
# package; checks that SAPIEN finds a Vulkan renderer; prints the environment's python on the last
# line.
#
#   bash clients/maniskill/install.sh   # -> ${VDP_WORK:-$HOME/vdp_work}/venvs/maniskill-client/bin/python
#
# SAPIEN renders through Vulkan. With an NVIDIA GPU (nvidia-smi works) its driver is used. Without
# one, Mesa's software rasteriser lavapipe must be 24.3 or newer: on Debian bookworm (Mesa 22.3.6)
# this script, run as root, installs mesa-vulkan-drivers and libvulkan1 from bookworm-backports
# (VDP_NO_APT=1 skips that), and libgl1 where libGL.so.1 is missing; elsewhere it fails, naming
# what to install. Then
# `python -m vdp_maniskill_client.renderer` reports the device SAPIEN picked and fails unless it is a
# GPU or lavapipe >= 24.3.
#
# PyTorch: `torch==2.13.0` is taken from pip's usual sources; from PyPI it is the CUDA build
# (gigabytes). On a machine without a GPU, PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
# (or PIP_FIND_LINKS with a local CPU wheel) gets the CPU build. The environment is kept under
# ${VDP_WORK:-$HOME/vdp_work}/venvs and reused while its pins match (clients/venv.sh); this package
# is imported from this checkout (a .pth file), so a clone elsewhere reuses the same environment.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
MIN_MESA=24.3
say() { echo "clients/maniskill/install.sh: $*" >&2; }

has_gpu() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }

lavapipe_version() {
  # The Mesa version compiled into lavapipe's ICD library ("Mesa 25.0.7-2~bpo12+1" -> 25.0.7).
  local icd lib path
  for icd in /usr/share/vulkan/icd.d/lvp_icd*.json /etc/vulkan/icd.d/lvp_icd*.json; do
    [ -f "$icd" ] || continue
    lib="$(sed -n 's/.*"library_path": *"\([^"]*\)".*/\1/p' "$icd")"
    for path in "$lib" "/usr/lib/x86_64-linux-gnu/$lib" "/usr/lib/$lib" "/usr/lib64/$lib"; do
      if [ -f "$path" ]; then
        grep -a -o -m 1 -E 'Mesa [0-9]+\.[0-9]+(\.[0-9]+)?' "$path" | head -n 1 | cut -d' ' -f2
        return 0
      fi
    done
  done
  return 0
}

version_at_least() { [ "$(printf '%s\n%s\n' "$2" "$1" | sort -V | head -n 1)" = "$2" ]; }

# System libraries: Vulkan's lavapipe (without a GPU) and libGL.so.1, which opencv-python (a
# mani-skill dependency) loads on import.
apt_packages=()
apt_target=()
if ! has_gpu; then
  found="$(lavapipe_version)"
  if [ -z "$found" ] || ! version_at_least "$found" "$MIN_MESA"; then
    apt_packages+=(mesa-vulkan-drivers libvulkan1)
    apt_target=(-t bookworm-backports)
  fi
fi
if ! ldconfig -p 2>/dev/null | grep 'libGL\.so\.1 ' >/dev/null; then
  apt_packages+=(libgl1)
fi
if [ "${#apt_packages[@]}" -gt 0 ]; then
  codename="$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-}")"
  if [ "${VDP_NO_APT:-0}" != 1 ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
    && [ "$codename" = bookworm ]; then
    say "installing ${apt_packages[*]} (lavapipe ${found:-none}; mesa-vulkan-drivers from bookworm-backports)"
    echo "deb http://deb.debian.org/debian bookworm-backports main" >/etc/apt/sources.list.d/bookworm-backports.list
    apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${apt_target[@]}" "${apt_packages[@]}" >/dev/null
    found="$(lavapipe_version)"
  fi
fi
if ! has_gpu && { [ -z "$found" ] || ! version_at_least "$found" "$MIN_MESA"; }; then
  say "no GPU, and SAPIEN's CPU renderer needs Mesa's lavapipe >= $MIN_MESA (found: ${found:-none});" \
    "install mesa-vulkan-drivers >= $MIN_MESA (Debian bookworm: apt-get install -t bookworm-backports" \
    "mesa-vulkan-drivers libvulkan1, with bookworm-backports in the apt sources)"
  exit 1
fi
if ! ldconfig -p 2>/dev/null | grep 'libGL\.so\.1 ' >/dev/null; then
  say "libGL.so.1 is missing (opencv-python, which mani-skill imports, needs it); install libgl1"
  exit 1
fi

CHECK="import numpy, torch, sapien, mplib, mani_skill, openpi_client.websocket_client_policy, vdp_maniskill_client
assert numpy.__version__ < '2', numpy.__version__
assert mani_skill.__version__ == '3.0.1', mani_skill.__version__"
python="$(bash "$HERE/../venv.sh" maniskill-client "$CHECK" --path "$HERE" \
  mani-skill==3.0.1 sapien==3.0.3 torch==2.13.0 mplib==0.1.1 "numpy<2" openpi-client==0.1.2 \
  typing_extensions h5py pillow imageio | tail -n 1)"
if ! "$python" -m vdp_maniskill_client.renderer >&2; then
  exit 1
fi
echo "$python"
