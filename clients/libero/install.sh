#!/usr/bin/env bash
# Makes (or reuses) the Python environment of the robosuite / LIBERO client: robosuite 1.4.0,
# MuJoCo 3.8.1, numpy < 2, openpi-client 0.1.2 and this package; prints its python on the last line.
#
#   bash clients/libero/install.sh      # -> ${VDP_WORK:-$HOME/vdp_work}/venvs/libero-client/bin/python
#
# The client cannot share a process with vdp_jax (numpy 2, MuJoCo 4, JAX), so it lives in its own
# environment. Python 3.11 comes from pyenv where pyenv has one, else python3 is used. An
# environment that exists with the same pins (recorded in .vdp_pins once the install finished)
# is reused and the package reinstalled only when its sources changed (it is installed editable);
# any other is made again. LIBERO itself is not installed here (its assets are not on PyPI): see
# `python -m vdp_libero_client --suite=...`, which names what is missing.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${VDP_WORK:-$HOME/vdp_work}/venvs/libero-client"
PINS="robosuite==1.4.0 mujoco==3.8.1 numpy<2 termcolor h5py openpi-client==0.1.2 typing_extensions pillow imageio -e $HERE"
check() {
  "$VENV/bin/python" -c "import numpy, mujoco, robosuite, openpi_client.websocket_client_policy, vdp_libero_client
assert numpy.__version__ < '2', numpy.__version__
assert robosuite.__version__ == '1.4.0', robosuite.__version__" 2>/dev/null
}
if [ -f "$VENV/.vdp_pins" ] && [ "$(cat "$VENV/.vdp_pins")" = "$PINS" ] && [ -x "$VENV/bin/python" ] && check; then
  echo "$VENV/bin/python"
  exit 0
fi
PYTHON=python3
if command -v pyenv >/dev/null 2>&1; then
  found="$(ls -d "$(pyenv root)"/versions/3.11* 2>/dev/null | sort -V | tail -n 1 || true)"
  if [ -n "$found" ] && [ -x "$found/bin/python" ]; then
    PYTHON="$found/bin/python"
  fi
fi
echo "clients/libero/install.sh: making $VENV with $("$PYTHON" --version 2>&1) and $PINS" >&2
rm -rf "$VENV"
mkdir -p "$(dirname "$VENV")"
"$PYTHON" -m venv "$VENV"
# shellcheck disable=SC2086  # PINS is a list of requirement words
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check $PINS >&2
if ! check; then
  echo "clients/libero/install.sh: $VENV was made but its imports fail:" >&2
  "$VENV/bin/python" -c "import numpy, mujoco, robosuite, openpi_client.websocket_client_policy, vdp_libero_client" >&2 || true
  exit 1
fi
echo "$PINS" >"$VENV/.vdp_pins"  # written last: an interrupted install is made again next time
echo "$VENV/bin/python"
