#!/usr/bin/env bash
# The GPU train-step, sampling and latency figures, baseline beside every change (one H100 or
# H200; two parts of under 10 minutes each):
# bf16 batch-64 train step of the paper configuration with the gather sampler (baseline), the
# fused sampler (+ a profile whose compiled HLO bench/hlo_traffic.py splits into bytes per kernel),
# the fused sampler + a 1^3 logit head; deformable attention at the attention level (gather
# baseline, the Pallas kernels, the fused op, four separate gathers); action-chunk latency at batch 1.
#
#   OUT=runs/gpu_suite PART=train bash launch/gpu/train_step_suite.sh   # then PART=rest
#
# Each step has its own time limit and writes its JSON as soon as it ends, so a run cut short
# keeps what finished; everything printed goes to $OUT/log.txt. Needs ml-collections beside jax.
set -u
OUT=${OUT:-runs/gpu_suite}; mkdir -p "$OUT"
# The package runs from this checkout uninstalled: the repository root is on the import path.
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}
PY=${PY:-python3}
L=$OUT/log.txt
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv >> "$L" 2>&1
$PY -c "import jax; print(jax.__version__, jax.devices())" >> "$L" 2>&1
TS="$PY bench/train_step.py --size=paper --batch=64 --dtype=bfloat16 --iters=5"
run() { local t=$1; shift; echo "=== $(date +%T) $*" >> "$L"; timeout "$t" "$@" >> "$L" 2>&1; echo "rc=$? $(date +%T)" >> "$L"; }
# Two parts, each under one device call's 10 minutes: a paper-size train step compiles for longer
# than a minute on one GPU, so each gets 270 s.
PART=${PART:-train}
if [ "$PART" = train ]; then
  run 270 $TS --out="$OUT/ts_gather.json"
  run 270 $TS --set volume.sampler=fused --out="$OUT/ts_fused.json" --profile_dir=/tmp/vdp_prof
  run 40 $PY bench/hlo_traffic.py /tmp/vdp_prof/paper_b64_bfloat16/hlo.txt --out="$OUT/hlo_fused.json"
else
  run 270 $TS --set volume.sampler=fused --set tokens.logit_kernel=1 --out="$OUT/ts_fused_lk1.json"
  # The Pallas kernels right after the baseline, so a step cut short still has their rows.
  run 100 $PY bench/sampling.py --sizes=paper --dtype=float32 --levels=attention \
    --formulations=current,pallas,fused,four_gathers --out="$OUT/sampling.json"
  run 200 $PY bench/inference.py --size=paper --dtype=bfloat16 --batch=1 --out="$OUT/inference_b1.json"
fi
echo "=== end $(date +%T)" >> "$L"
