#!/usr/bin/env bash
# Install vdp_jax with every extra into ./.venv and run the test suite on CPU.
# This is the README's test command and exactly what .ci/run calls.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/install.sh "text,data,sim,serve,dev"
export JAX_PLATFORMS=cpu
set +e
# Two workers, one test file each at a time: the suite is nearly all single-threaded XLA compiles,
# so two processes use a 2-core machine about twice as well (README has the measured time); by
# file, so a module's compiled fixtures are built once. VDP_TEST_WORKERS=0 runs in this one process.
# --durations: the 25 slowest tests (setup, call and teardown each) end every log, so a slower
# suite shows where the time went without a second run.
.venv/bin/python -m pytest -q -n "${VDP_TEST_WORKERS:-2}" --dist loadfile --durations=25 "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "launch/test.sh: pytest collected no tests; that is a failure, not a pass" >&2
  exit 1
fi
exit "$rc"
