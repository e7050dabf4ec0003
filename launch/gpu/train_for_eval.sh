#!/usr/bin/env bash
# Train the runs of a launch/compare.py plan on one GPU, concurrently, and bring them back as
# serving checkpoints for evaluation where the simulator is (ManiSkill3 has its own environment,
# which the GPU host lacks):
#
#   DATA=.msdata W=/tmp/msw OUT=$OUT METHODS=volumedp,dit_block_policy \
#   ARGS="--backend=maniskill --variant=quickstart --tasks=poke_cube,place_sphere --seeds=0,1 --steps=3000 --episodes=50" \
#   bash launch/gpu/train_for_eval.sh
#
# DATA: a directory holding the plan's datasets by their compare names (e.g.
# maniskill_poke_cube_128px_50ep), copied to $W/data, so nothing is collected here. Each of the
# plan's runs is one `compare.py --stage=train --shard=k/n` process (the CPU-budget models are far
# too small to fill a GPU one at a time), bounded by TRAIN_S seconds; each trained run is exported
# (`--export_to`: EMA weights, config, statistics, compare_point.json, metrics.jsonl) and the
# exports come back as $OUT/export.tgz.part-aa, -ab, ... of PART_MB MiB each (the device returns
# files of at most 16 MiB). On the evaluating machine:
#
#   cat export.tgz.part-* | tar xzf - -C <workdir>
#   python launch/compare.py --workdir=<workdir> <the same ARGS> --methods=<the same METHODS> \
#       --eval_episodes=64 --eval_max_steps=200 --eval_num_envs=2      # evaluates, trains nothing
#
# The device image lacks ml-collections and tensorflow-datasets: carry their cp312 wheels and
# those of tensorflow-datasets' own imports the image also lacks (array-record, dm-tree,
# immutabledict, promise, simple-parsing, termcolor, toml, tensorflow-metadata, whose generated
# code needs protobuf >= 6.31, so protobuf 6.33 and googleapis-common-protos too; MuJoCo is not
# needed here), about 17 MB, and start the command with
#   python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site:$PWD
set -u
PY=${PY:-python3}; TRAIN_S=${TRAIN_S:-450}; PART_MB=${PART_MB:-15}
W=${W:?W: the work directory}; OUT=${OUT:?OUT: where the exports go}; METHODS=${METHODS:?METHODS: compare --methods}
read -r -a PLAN_ARGS <<< "${ARGS:?ARGS: the compare.py arguments of the plan, without --methods}"
mkdir -p "$W/data" "$OUT"; L=$OUT/log.txt
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_COMPILATION_CACHE_DIR=$W/jax_cache
nvidia-smi --query-gpu=name,memory.total --format=csv >> "$L" 2>&1
[ -n "${DATA:-}" ] && cp -r "$DATA"/. "$W/data/"
ls "$W/data" >> "$L"
CMP=($PY launch/compare.py --workdir="$W" "${PLAN_ARGS[@]}" "--methods=$METHODS")
runs=$("${CMP[@]}" --mode=count 2>> "$L") || { echo "compare.py --mode=count failed" >> "$L"; exit 1; }
echo "=== $(date +%T) training $runs runs" >> "$L"
PIDS=()
for k in $(seq 0 $((runs - 1))); do
  timeout -s TERM "$TRAIN_S" "${CMP[@]}" --stage=train --export_to="$W/export" --shard="$k/$runs" \
    > "$W/shard$k.log" 2>&1 &
  PIDS+=($!)
done
wait "${PIDS[@]}"
echo "=== $(date +%T) shards done" >> "$L"
for k in $(seq 0 $((runs - 1))); do
  echo "--- shard $k" >> "$L"; grep -E "^\[|exported|FAILED" "$W/shard$k.log" >> "$L"
done
for f in "$W"/runs/*/*/*/train.log; do echo "--- $f" >> "$L"; tail -n 3 "$f" >> "$L"; done
(cd "$W/export" && tar czf - .) | split -b "${PART_MB}m" - "$OUT/export.tgz.part-"
ls -la "$OUT" >> "$L"
echo "=== end $(date +%T)" >> "$L"
