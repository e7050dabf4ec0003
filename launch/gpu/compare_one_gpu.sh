#!/usr/bin/env bash
# The Table II-style comparison on one GPU: the five MJX tasks x three methods (seed 0; SEEDS=1 on the
# next call for the next seed) as 15 concurrent launch/compare.py shards sharing the GPU (the
# quickstart models are far too small to fill it one at a time). Datasets missing under $W/data
# are collected first, in parallel, with precomputed instruction embeddings (the GPU host may lack
# the text encoder's weights); the table, plot and JSON land in $W and are copied to $OUT, with a
# tarball of every report and metrics file that is refreshed every 40 s, so a run cut short keeps
# what finished.
#
#   W=/tmp/cmp OUT=runs/compare_gpu STEPS=2000 TRAIN_S=470 bash launch/gpu/compare_one_gpu.sh
#
# One seed per call: the training seed moves a method's Poke Cube success by up to 20 points at
# the quickstart budget (RESULTS.md), so a table needs SEEDS=0, SEEDS=1 and SEEDS=2 (three calls;
# the demonstrations are the same, collect seed 0). SEEDS=0,1,2 in one call starts 45 shards. The
# three-seed table: untar each call's runs.tgz into one folder D, then
#   python launch/compare.py --workdir=D --seeds=0,1,2 <the same --variant/--steps/... flags> --summary_only
# (a missing seed shows as pending).
#
# The device image lacks MuJoCo, MJX, Brax and ml-collections (it has matplotlib, imageio, h5py),
# and the GPU host has no package index, so carry those as cp312 wheels, 21 MB, built with
# `pip wheel mujoco==4.0.1 brax==0.14.2 jaxopt glfw pyopengl -w .whl` and then copying
# mujoco_core, mujoco-4, mujoco_mjx, trimesh, ml_collections, brax, jaxopt, glfw and pyopengl from
# .whl into .whlB, plus the tensorflow-datasets wheels that launch/gpu/train_for_eval.sh lists
# (training reads the RLDS datasets through it); start the command with
#   python3 -m pip install -q --no-index --no-deps --target /tmp/site .whlB/*.whl && export PYTHONPATH=/tmp/site:$PWD
#
# TRAIN_S bounds each shard (train + evaluate); on timeout compare.py passes SIGTERM to the
# trainer, which checkpoints, and the same command resumes. Expected cost: about 1.5 min of
# collection and compilation, then training and 64-episode evaluation, each shard bounded by
# TRAIN_S.
set -u
SEEDS=${SEEDS:-0}
PY=${PY:-python3}; STEPS=${STEPS:-2000}; TRAIN_S=${TRAIN_S:-470}; EVAL_EP=${EVAL_EP:-64}; EP=${EP:-100}
W=${W:-/tmp/cmp}; OUT=${OUT:-runs/compare_gpu}; mkdir -p "$W/data" "$OUT"; L=$OUT/log.txt
VARIANT=${VARIANT:-quickstart}
# EXTRA: further compare.py arguments, split on spaces, e.g. "--set eval.episode_length=0".
read -r -a EXTRA_ARGS <<< "${EXTRA:-}"
# vdp_12: the CPU table's VolumeDP (the quickstart variant's own volume is 8^3, configs/mjx.py).
METHODS=${METHODS:-"vdp_12=volumedp;model.volume.grid_shape=(12,12,12),dit_block_policy,dp_small=diffusion_policy;model.unet.down_dims=(64,128,256)"}
read -r -a TASKS <<< "${TASKS:-poke_cube place_sphere hook_cube stack_pyramid insert_peg}"
# The package runs from this checkout uninstalled: the repository root is on the import path.
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_COMPILATION_CACHE_DIR=$W/jax_cache
nvidia-smi --query-gpu=name,memory.total --format=csv >> "$L" 2>&1
echo "=== $(date +%T) collect" >> "$L"
for t in "${TASKS[@]}"; do
  d=$W/data/${t}_64px_${EP}ep
  [ -d "$d" ] || $PY launch/gpu/collect_with_embeddings.py --embeddings=launch/gpu/instruction_embeddings.json \
    --task="$t" --episodes="$EP" --dst="$d" --image_size=64 --batch_size=20 --seed=0 > "$W/collect_$t.log" 2>&1 &
done
wait
echo "=== $(date +%T) collected" >> "$L"
snap() { (cd "$W" && tar czf "$OUT/runs.tgz" --exclude='*.gif' --ignore-failed-read compare.md compare.json ./*.log \
  runs/*/*/*/eval_final runs/*/*/*/compare_result.json runs/*/*/*/metrics.jsonl 2>/dev/null); }
(while sleep 40; do snap; done) &
SNAP=$!
CMP=($PY launch/compare.py --workdir="$W" --variant="$VARIANT" --steps="$STEPS" --seeds="$SEEDS" --episodes="$EP" --tasks="$(IFS=,; echo "${TASKS[*]}")"
     --eval_episodes="$EVAL_EP" --set=eval.every=0 "--methods=$METHODS" "${EXTRA_ARGS[@]}")
runs=$("${CMP[@]}" --mode=count 2>> "$L") || { echo "compare.py --mode=count failed" >> "$L"; kill "$SNAP"; exit 1; }
PIDS=()
for k in $(seq 0 $((runs - 1))); do
  timeout -s TERM "$TRAIN_S" "${CMP[@]}" --shard="$k/$runs" > "$W/shard$k.log" 2>&1 &
  PIDS+=($!)
done
wait "${PIDS[@]}"
echo "=== $(date +%T) shards done" >> "$L"
kill "$SNAP"
"${CMP[@]}" --summary_only >> "$L" 2>&1
cp "$W/compare.md" "$W/compare.json" "$W/compare.png" "$OUT/" 2>/dev/null
snap
echo "=== end $(date +%T)" >> "$L"
