#!/usr/bin/env bash
# Recipe levers of the embedded default (configs/mjx.py:poke_cube,quickstart: VolumeDP, here at
# 2000 steps, evaluated on 64 episodes at its 150-step limit), training seeds SEEDS (default 0,1),
# on one GPU in one call: what each lever buys in success before any is paid for in CPU minutes.
# The sweep in RESULTS.md ran when the variant's volume was 12^3 (it is 8^3 now); EXTRA (passed
# on to compare_one_gpu.sh) reproduces it: EXTRA='--set model.volume.grid_shape=(12,12,12)'.
#
#   OUT=$OUT bash launch/gpu/quickstart_sweep.sh      # carry .whl (launch/gpu/compare_one_gpu.sh)
#
# Variants (compare.py --methods, each a change to the quickstart recipe):
#   qs     the recipe as shipped               rp4    replan after 4 of 8 actions
#   lr2e3  peak lr 2e-3                         ah16   16-action chunks (8 executed)
#   tok32  32 tokens                            oh1    one observation frame (half the encoder)
#   s1000  1000 steps                           s3000  3000 steps
# and qs / rp4 on 600 demonstrations instead of 200. Outputs: $OUT/a (200 demonstrations) and
# $OUT/b (600), each with compare.md, log.txt and runs.tgz (every report and metrics file).
set -u
OUT=${OUT:?OUT: where the tables go}; TRAIN_S=${TRAIN_S:-450}; SEEDS=${SEEDS:-0,1}
M='qs=volumedp,rp4=volumedp;eval.replan_every=4,lr2e3=volumedp;optim.lr=2e-3,ah16=volumedp;model.action_horizon=16'
M="$M,tok32=volumedp;model.tokens.num_tokens=32,oh1=volumedp;model.obs_horizon=1"
M="$M,s1000=volumedp;total_steps=1000,s3000=volumedp;total_steps=3000"
W=/tmp/qs_sweep_200 OUT=$OUT/a TASKS=poke_cube EP=200 STEPS=2000 SEEDS=$SEEDS TRAIN_S=$TRAIN_S METHODS="$M" \
  bash launch/gpu/compare_one_gpu.sh &
W=/tmp/qs_sweep_600 OUT=$OUT/b TASKS=poke_cube EP=600 STEPS=2000 SEEDS=$SEEDS TRAIN_S=$TRAIN_S \
  METHODS='qs=volumedp,rp4=volumedp;eval.replan_every=4' bash launch/gpu/compare_one_gpu.sh &
wait
# At most 8 files come back from the device: keep the tables, logs and tarballs.
rm -f "$OUT"/*/compare.json "$OUT"/*/compare.png
cat "$OUT"/a/compare.md "$OUT"/b/compare.md 2>/dev/null | head -n 40
