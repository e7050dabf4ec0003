#!/usr/bin/env bash
# The GPU kernel, train-step and latency figures, baseline beside every change (one H100 or H200;
# parts of under 10 minutes each, one device call per part):
#
#   OUT=runs/gpu_suite PART=ops   bash launch/gpu/train_step_suite.sh
#   OUT=runs/gpu_suite PART=train bash launch/gpu/train_step_suite.sh
#
# ops:   the token learner's pooling + aux coverage, XLA against the Pallas kernels
#        (bench/token_pooling.py); deformable attention at the attention level with every sampler,
#        the Pallas one included (bench/sampling.py); batch-1 action-chunk latency, DDIM-10 and
#        DDPM-100 (bench/inference.py).
# train: bf16 batch-64 paper train step: the gather sampler with XLA pooling (the baseline), then
#        the Pallas sampler with the Pallas pooling (the combination); with EXTRA=1 also each kernel
#        alone and the fused XLA sampler, and the batch-256 chunk throughput.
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
PART=${PART:-ops}
if [ "$PART" = ops ]; then
  run 120 $PY bench/token_pooling.py --size=paper --out="$OUT/token_pooling.json"
  run 150 $PY bench/sampling.py --sizes=paper --dtype=float32 --levels=attention \
    --formulations=current,fused,pallas --out="$OUT/sampling.json"
  run 270 $PY bench/inference.py --size=paper --dtype=bfloat16 --batch=1 --samplers=ddim:10,ddpm:100 \
    --out="$OUT/inference_b1.json"
else
  # A paper-size train step compiles for minutes on one GPU, so each gets 270 s.
  run 270 $TS --out="$OUT/ts_gather.json"
  run 270 $TS --set volume.sampler=pallas --set tokens.pooling=pallas --out="$OUT/ts_pallas_both.json"
  if [ "${EXTRA:-0}" = 1 ]; then
    run 270 $TS --set volume.sampler=fused --out="$OUT/ts_fused.json"
    run 270 $TS --set tokens.pooling=pallas --out="$OUT/ts_pallas_pooling.json"
    run 270 $TS --set volume.sampler=pallas --out="$OUT/ts_pallas_sampler.json"
    run 270 $PY bench/inference.py --size=paper --dtype=bfloat16 --batch=256 --iters=3 \
      --samplers=ddim:10 --out="$OUT/inference_b256.json"
  fi
fi
echo "=== end $(date +%T)" >> "$L"
