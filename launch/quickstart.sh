#!/usr/bin/env bash
# The README's first command: from a fresh clone to a trained, evaluated VolumeDP on CPU.
#
#   bash launch/quickstart.sh                 # everything under runs/quickstart
#   OUT=/tmp/qs STEPS=1000 bash launch/quickstart.sh
#
# 1. installs vdp_jax with the text, data and sim extras into ./.venv (launch/install.sh);
# 2. collects EPISODES (200) scripted-expert demonstrations of the MJX task poke_cube at 64x64
#    (python -m vdp_jax.collect; batched rollouts in one jitted scan);
# 3. trains a small VolumeDP (configs/mjx.py:poke_cube,quickstart) for STEPS steps on CPU, with
#    TensorBoard logs, checkpoints and periodic closed-loop evaluation under $OUT/train;
# 4. evaluates the final EMA policy and the random policy on the same EVAL_EPISODES reset seeds
#    in batched closed loop, prints both success rates, and writes $OUT/eval/summary.png (plot),
#    $OUT/eval/poke_cube_volumedp.gif (rollouts) and the JSON reports.
# Re-running resumes: the dataset is kept and training continues from its last checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/quickstart}"
TASK="${TASK:-poke_cube}"
EPISODES="${EPISODES:-200}"
STEPS="${STEPS:-3000}"
EVAL_EPISODES="${EVAL_EPISODES:-64}"
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
start=$(date +%s)
stamp() { echo "[quickstart +$(( $(date +%s) - start ))s] $*"; }

stamp "installing (launch/install.sh text,data,sim)"
bash launch/install.sh "text,data,sim"
PY=.venv/bin/python

if [ ! -d "$OUT/data/$TASK" ]; then
  stamp "collecting $EPISODES expert demonstrations of $TASK"
  "$PY" -m vdp_jax.collect --task="$TASK" --episodes="$EPISODES" --dst="$OUT/data/$TASK" --image_size=64 --batch_size=16
fi

stamp "training configs/mjx.py:$TASK,quickstart for $STEPS steps (TensorBoard: $OUT/train/tb)"
"$PY" -m vdp_jax.train --config="configs/mjx.py:$TASK,quickstart" --workdir="$OUT/train" \
  --config.data.paths="('$OUT/data/$TASK',)" --config.total_steps="$STEPS"

stamp "evaluating the trained policy and the random policy on $EVAL_EPISODES episodes"
# Same reset seeds for both; exits 1 if the trained policy does not beat the random one.
"$PY" -m vdp_jax.evaluate --checkpoint="$OUT/train/checkpoints" --baselines=random \
  --require_better_than=random --episodes="$EVAL_EPISODES" --seed=1000 --out="$OUT/eval"
stamp "done: $OUT/eval/summary.png (plot), $OUT/eval/${TASK}_volumedp.gif (rollouts)"
