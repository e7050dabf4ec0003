#!/usr/bin/env bash
# The README's first command: from a fresh clone to a trained, evaluated VolumeDP on CPU.
#
#   bash launch/quickstart.sh                 # everything under runs/quickstart
#   OUT=/tmp/qs STEPS=1000 bash launch/quickstart.sh
#
# 1. installs vdp_jax with the text, data and sim extras into ./.venv (launch/install.sh);
# 2. collects EPISODES scripted-expert demonstrations of the MJX task TASK at IMAGE_SIZE
#    (python -m vdp_jax.collect; batched rollouts in one jitted scan), into a directory named by
#    those arguments; a second run with the same ones reuses them (collect --reuse);
# 3. trains a small VolumeDP (configs/mjx.py:TASK,quickstart) for STEPS steps on CPU, with
#    TensorBoard logs and checkpoints under $OUT/train (a second run resumes from its checkpoint);
# 4. evaluates the final EMA policy beside the random policy and the scripted expert on the same
#    EVAL_EPISODES reset seeds in batched closed loop, at the config's evaluation time limit
#    (config.eval.episode_length), and fails (exit 1, with the numbers) unless the trained policy's
#    95% Wilson interval lies above the random policy's. Writes $OUT/eval/summary.png (the three
#    rates), $OUT/eval/${TASK}_volumedp.gif (a few successes and failures) and the JSON reports.
# Every compiled program goes into JAX's persistent cache ($OUT/jax_cache), so a second run
# loads instead of compiling; each command says how many programs it took from the cache.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/quickstart}"
TASK="${TASK:-poke_cube}"
EPISODES="${EPISODES:-200}"
IMAGE_SIZE="${IMAGE_SIZE:-64}"
STEPS="${STEPS:-}"  # empty: the config's total_steps
EVAL_EPISODES="${EVAL_EPISODES:-64}"
BASELINES="${BASELINES:-random,expert}"
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
export JAX_COMPILATION_CACHE_DIR="${JAX_COMPILATION_CACHE_DIR:-$OUT/jax_cache}"
mkdir -p "$OUT"
start=$(date +%s)
PHASE="install"
# Rough minutes of each phase on an otherwise idle 2-core CPU, for the time-left estimate; other
# jobs on the machine stretch them, and a second run takes less (cached demonstrations and
# compiled programs). The measured runs are in RESULTS.md, "The embedded default".
declare -A TYPICAL=([install]=2 [collect]=1 [train]=18 [evaluate]=3)
ORDER=(install collect train evaluate)
phase() {  # phase NAME MESSAGE: announce phase NAME with the typical time left from its start
  PHASE="$1"
  local left=0 seen=0 k=0 i
  for i in "${!ORDER[@]}"; do
    [ "${ORDER[$i]}" = "$1" ] && { seen=1; k=$((i + 1)); }
    [ "$seen" = 1 ] && left=$((left + TYPICAL[${ORDER[$i]}]))
  done
  echo "[quickstart +$(( $(date +%s) - start ))s] phase $k/${#ORDER[@]} $1: $2 (typically ~${TYPICAL[$1]} min; ~$left min left in all)"
}
trap 'status=$?; [ $status -ne 0 ] && echo "[quickstart +$(( $(date +%s) - start ))s] FAILED in phase $PHASE (exit $status); the lines above say why" >&2' EXIT

phase install "launch/install.sh text,data,sim into ./.venv"
bash launch/install.sh "text,data,sim"
PY=.venv/bin/python

DATA="$OUT/data/${TASK}_${EPISODES}ep_${IMAGE_SIZE}px"
phase collect "$EPISODES expert demonstrations of $TASK at ${IMAGE_SIZE}x${IMAGE_SIZE} into $DATA (reused when collected with the same arguments)"
"$PY" -m vdp_jax.collect --task="$TASK" --episodes="$EPISODES" --dst="$DATA" --image_size="$IMAGE_SIZE" \
  --batch_size=16 --reuse --overwrite

phase train "configs/mjx.py:$TASK,quickstart${STEPS:+ for $STEPS steps}; the bar says compile, then train with its ETA (TensorBoard: $OUT/train/tb)"
"$PY" -m vdp_jax.train --config="configs/mjx.py:$TASK,quickstart" --workdir="$OUT/train" \
  --config.data.paths="('$DATA',)" ${STEPS:+--config.total_steps="$STEPS"}

phase evaluate "the trained policy, then $BASELINES, on the same $EVAL_EPISODES episodes (each: compile, then roll out)"
# Same reset seeds for all; exits 1 unless the trained policy is statistically better than random.
"$PY" -m vdp_jax.evaluate --checkpoint="$OUT/train/checkpoints" --baselines="$BASELINES" \
  --require_better_than=random --episodes="$EVAL_EPISODES" --seed=1000 --out="$OUT/eval"
PHASE="done"
echo "[quickstart +$(( $(date +%s) - start ))s] done: $OUT/eval/summary.png (plot), $OUT/eval/${TASK}_volumedp.gif (rollouts)"
