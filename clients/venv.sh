#!/usr/bin/env bash
# Makes (or reuses) one client's Python environment under ${VDP_WORK:-$HOME/vdp_work}/venvs/NAME;
# prints its python on the last line. The install scripts of the clients call it:
#
#   bash clients/venv.sh NAME 'PYTHON CHECK' [--path DIR]... REQUIREMENT...
#
# REQUIREMENT... are pip install words (pins, wheel paths); CHECK is Python code that exits 0 when
# the environment works (imports, versions); each --path DIR is put on the environment's sys.path
# (a .pth file, rewritten on every call), so the client package is imported from this checkout
# wherever it lies, without a reinstall. Python 3.11 comes from pyenv where pyenv has one, else
# python3 is used. An environment that exists with the same requirement words (recorded in
# .vdp_pins once the install finished) and passes CHECK is reused; any other is made again, so
# an interrupted install is never taken for a finished one. pip reads its usual environment
# (PIP_EXTRA_INDEX_URL, PIP_FIND_LINKS, PIP_NO_CACHE_DIR) for where to find packages.
set -euo pipefail
if [ "$#" -lt 3 ]; then
  echo "usage: bash clients/venv.sh NAME 'PYTHON CHECK' [--path DIR]... REQUIREMENT..." >&2
  exit 2
fi
NAME="$1"
CHECK="$2"
shift 2
PATHS=()
while [ "$#" -gt 0 ] && [ "$1" = --path ]; do
  PATHS+=("$(cd "$2" && pwd)")
  shift 2
done
if [ "$#" -lt 1 ]; then
  echo "clients/venv.sh: no requirements given for $NAME" >&2
  exit 2
fi
VENV="${VDP_WORK:-$HOME/vdp_work}/venvs/$NAME"
PINS="$*"
link_paths() {
  local site
  site="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  printf '%s\n' "${PATHS[@]}" >"$site/vdp_client_paths.pth"
}
check() {
  "$VENV/bin/python" -c "$CHECK" 2>/dev/null
}
if [ -f "$VENV/.vdp_pins" ] && [ "$(cat "$VENV/.vdp_pins")" = "$PINS" ] && [ -x "$VENV/bin/python" ] \
  && link_paths && check; then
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
echo "clients/venv.sh: making $VENV with $("$PYTHON" --version 2>&1) and $PINS" >&2
rm -rf "$VENV"
mkdir -p "$(dirname "$VENV")"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "$@" >&2
link_paths
if ! check; then
  echo "clients/venv.sh: $VENV was made but its check fails:" >&2
  "$VENV/bin/python" -c "$CHECK" >&2 || true
  exit 1
fi
echo "$PINS" >"$VENV/.vdp_pins"  # written last: an interrupted install is made again next time
echo "$VENV/bin/python"
