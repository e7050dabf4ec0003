#!/usr/bin/env bash
# Install vdp_jax with every extra into ./.venv and run the test suite on CPU.
# This is the README's test command and exactly what .ci/run calls.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/install.sh "text,data,sim,dev"
export JAX_PLATFORMS=cpu
set +e
.venv/bin/python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "launch/test.sh: pytest collected no tests; that is a failure, not a pass" >&2
  exit 1
fi
exit "$rc"
