#!/usr/bin/env bash
# Makes (or reuses) a Python environment with openpi-client 0.1.2 and numpy < 2, the client side of
# vdp_jax.serve's compatibility test; prints the environment's python on the last line.
#
#   bash clients/openpi_compat.sh        # -> ${VDP_WORK:-$HOME/vdp_work}/venvs/openpi-client/bin/python
#
# openpi-client pins numpy < 2, which vdp_jax (numpy 2) cannot share a process with; the
# environment is made and reused by clients/venv.sh. OPENPI_CLIENT_WHEEL=/path/openpi_client-0.1.2-py3-none-any.whl
# installs that wheel instead of the PyPI release (same version).
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# openpi-client 0.1.2 imports typing_extensions without declaring it.
exec bash "$HERE/venv.sh" openpi-client \
  "import numpy, openpi_client.websocket_client_policy; assert numpy.__version__ < '2'" \
  "${OPENPI_CLIENT_WHEEL:-openpi-client==0.1.2}" "numpy<2" typing_extensions
