#!/usr/bin/env bash
# The GPU kernel, train-step and latency figures, baseline beside every change (one H100 or H200;
# two parts of under 10 minutes each, one device call per part):
#
#   OUT=runs/gpu_suite PART=pooling bash launch/gpu/train_step_suite.sh
#   OUT=runs/gpu_suite PART=sampler bash launch/gpu/train_step_suite.sh
#   OUT=runs/gpu_suite PART=both    bash launch/gpu/train_step_suite.sh   # one call: the essentials
#
# pooling: the token learner's pooling + aux coverage alone, XLA against the Pallas kernels
#          (bench/token_pooling.py); the bf16 batch-64 paper train step with the gather sampler and
#          XLA pooling (the baseline) and with the Pallas pooling; then batch-1 DDIM-10 latency.
# sampler: deformable attention alone with every sampler, Pallas included (bench/sampling.py); the
#          baseline train step again and the one with both Pallas kernels; then batch-1 DDPM-100
#          latency and (EXTRA=1) the fused XLA sampler's train step and the batch-256 throughput.
# both:    each kernel alone beside its XLA baseline, then the baseline train step and the one with
#          both kernels, with shorter limits (when only one device call is to be had).
# The latency rows come last: a call cut at its 10 minutes still returns what finished.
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
PART=${PART:-pooling}
# A paper-size train step compiles for minutes on one GPU: each gets 220 s.
if [ "$PART" = both ]; then
  run 80 $PY bench/token_pooling.py --size=paper --out="$OUT/token_pooling.json"
  run 100 $PY bench/sampling.py --sizes=paper --dtype=float32 --levels=attention \
    --formulations=current,fused,pallas --out="$OUT/sampling.json"
  run 200 $TS --out="$OUT/ts_gather.json"
  run 200 $TS --set volume.sampler=pallas --set tokens.pooling=pallas --out="$OUT/ts_pallas_both.json"
elif [ "$PART" = pooling ]; then
  run 100 $PY bench/token_pooling.py --size=paper --out="$OUT/token_pooling.json"
  run 220 $TS --out="$OUT/ts_gather.json"
  run 220 $TS --set tokens.pooling=pallas --out="$OUT/ts_pallas_pooling.json"
  run 200 $PY bench/inference.py --size=paper --dtype=bfloat16 --batch=1 --samplers=ddim:10 \
    --out="$OUT/inference_b1_ddim.json"
else
  run 120 $PY bench/sampling.py --sizes=paper --dtype=float32 --levels=attention \
    --formulations=current,fused,pallas --out="$OUT/sampling.json"
  run 220 $TS --out="$OUT/ts_gather.json"
  run 220 $TS --set volume.sampler=pallas --set tokens.pooling=pallas --out="$OUT/ts_pallas_both.json"
  run 200 $PY bench/inference.py --size=paper --dtype=bfloat16 --batch=1 --samplers=ddpm:100 \
    --out="$OUT/inference_b1_ddpm.json"
  if [ "${EXTRA:-0}" = 1 ]; then
    run 220 $TS --set volume.sampler=fused --out="$OUT/ts_fused.json"
    run 220 $PY bench/inference.py --size=paper --dtype=bfloat16 --batch=256 --iters=3 \
      --samplers=ddim:10 --out="$OUT/inference_b256.json"
  fi
fi
echo "=== end $(date +%T)" >> "$L"
