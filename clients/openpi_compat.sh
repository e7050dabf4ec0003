#!/usr/bin/env bash
# Makes (or reuses) a Python environment with openpi-client 0.1.2 and numpy < 2, the client side of
# vdp_jax.serve's compatibility test; prints the environment's python on the last line.
#
#   bash clients/openpi_compat.sh        # -> ${VDP_WORK:-$HOME/vdp_work}/venvs/openpi-client/bin/python
#
# openpi-client pins numpy < 2, which vdp_jax (numpy 2) cannot share a process with. Python 3.11
# comes from pyenv where pyenv has one, else python3 is used. An environment that exists with the
# right pins (recorded in .vdp_pins once the install finished) is reused; any other is made again.
# OPENPI_CLIENT_WHEEL=/path/openpi_client-0.1.2-py3-none-any.whl installs that wheel instead of
# the PyPI release (same version).
set -euo pipefail
VENV="${VDP_WORK:-$HOME/vdp_work}/venvs/openpi-client"
# openpi-client 0.1.2 imports typing_extensions without declaring it.
PINS="openpi-client==0.1.2 numpy<2 typing_extensions"
if [ -f "$VENV/.vdp_pins" ] && [ "$(cat "$VENV/.vdp_pins")" = "$PINS" ] && [ -x "$VENV/bin/python" ] \
  && "$VENV/bin/python" -c "import numpy, openpi_client.websocket_client_policy; assert numpy.__version__ < '2'" 2>/dev/null; then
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
echo "clients/openpi_compat.sh: making $VENV with $("$PYTHON" --version 2>&1) and $PINS" >&2
rm -rf "$VENV"
mkdir -p "$(dirname "$VENV")"
"$PYTHON" -m venv "$VENV"
client="openpi-client==0.1.2"
if [ -n "${OPENPI_CLIENT_WHEEL:-}" ]; then
  client="$OPENPI_CLIENT_WHEEL"
fi
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "$client" "numpy<2" typing_extensions >&2
"$VENV/bin/python" -c "import numpy, openpi_client.websocket_client_policy; assert numpy.__version__ < '2'"
echo "$PINS" >"$VENV/.vdp_pins"  # written last: an interrupted install is made again next time
echo "$VENV/bin/python"
