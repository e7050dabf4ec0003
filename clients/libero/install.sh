#!/usr/bin/env bash
# Makes (or reuses) the Python environment of the robosuite / LIBERO client: robosuite 1.4.0,
# MuJoCo 3.8.1, numpy < 2, openpi-client 0.1.2 and this package; prints its python on the last line.
#
#   bash clients/libero/install.sh      # -> ${VDP_WORK:-$HOME/vdp_work}/venvs/libero-client/bin/python
#
# The client cannot share a process with vdp_jax (numpy 2, MuJoCo 4, JAX), so it lives in its own
# environment, made and reused by clients/venv.sh (same pins: reused; this package is imported
# from this checkout through a .pth file, so source changes need no reinstall). LIBERO itself is
# not installed here (its assets are not on PyPI): see `python -m vdp_libero_client --suite=...`,
# which names what is missing.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
CHECK="import numpy, mujoco, robosuite, openpi_client.websocket_client_policy, vdp_libero_client
assert numpy.__version__ < '2', numpy.__version__
assert robosuite.__version__ == '1.4.0', robosuite.__version__"
exec bash "$HERE/../venv.sh" libero-client "$CHECK" --path "$HERE" \
  robosuite==1.4.0 mujoco==3.8.1 "numpy<2" termcolor h5py openpi-client==0.1.2 typing_extensions \
  pillow imageio
