"""The token learner's softmax pooling and the aux BCE's coverage: XLA against the Pallas kernels.

    python bench/token_pooling.py --size=paper --out=bench/results/token_pooling.json
    python bench/token_pooling.py --size=small --iters=2      # CPU smoke run (interpret mode)

What is timed (``vdp_jax.ops.token_pooling``), forward ("fwd") and forward + backward ("fwd+bwd"
of sum(pooled * g) + sum(log_not_picked * h) for fixed random g, h, as a training step with the aux
loss needs them):
  pool       ``softmax_pool``: logits (B, N, V) -> pooled (B, N, C) (tokens.aux_weight = 0)
  coverage   ``softmax_pool_coverage``: pooled and log(1 - p_v) (B, V), what the aux BCE reads
each with impl "xla" (the float32 weights materialised) and "pallas" (streamed). Paper size
(Sec. IV-A): B = 64, N = 200 tokens, V = 40^3 = 64,000 voxels, C = 32, logits in bfloat16 (the
token learner's last convolution in bf16 compute).

Before timing, every Pallas row is checked on the device against its XLA row (outputs and
gradients allclose, rtol 1e-3, atol 1e-3 max|ref|); a row that disagrees is reported, not timed,
and the script exits 1 after writing the JSON.

Floor: what any implementation must move through HBM. fwd: the logits once (B N V e_l) and the
features once (B V C 4), the outputs written. fwd+bwd: that, plus the backward reading the logits
and the features again and writing d_logits (B N V e_l) and d_features: 3 logit passes in all.
Paper size, bf16 logits: one logit pass is 1.64 GB, so the fwd+bwd floor is ~5 GB, 1.5 ms at
3.35 TB/s (H100 SXM; --peak_gbps). The Pallas coverage path makes 5 logit passes (8.2 GB).
"Peak temp" is XLA's compiled temporary allocation (``memory_analysis().temp_size_in_bytes``).

Prints a table and writes JSON (--out) after every row.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax.ops import token_pooling

SIZES = {
  "paper": dict(batch=64, tokens=200, voxels=64000, channels=32),
  "small": dict(batch=2, tokens=8, voxels=512, channels=8),
}
OPS = ("pool", "coverage")
IMPLS = ("xla", "pallas")


def make_inputs(size: dict, logits_dtype, seed: int = 0) -> dict:
  b, n, v, c = size["batch"], size["tokens"], size["voxels"], size["channels"]
  keys = jax.random.split(jax.random.key(seed), 4)
  return dict(
    logits=(3.0 * jax.random.normal(keys[0], (b, n, v), jnp.float32)).astype(logits_dtype),
    features=jax.random.normal(keys[1], (b, v, c), jnp.float32),
    g=jax.random.normal(keys[2], (b, n, c), jnp.float32),
    h=jax.random.normal(keys[3], (b, v), jnp.float32) / v,
  )


def op_fn(op: str, impl: str):
  """(logits, features) -> outputs of one op and implementation (a tuple)."""
  if op == "pool":
    return lambda l, f: (token_pooling.softmax_pool(l, f, impl=impl),)
  return lambda l, f: token_pooling.softmax_pool_coverage(l, f, impl=impl)


def build(op: str, impl: str, mode: str):
  fn = op_fn(op, impl)
  if mode == "fwd":
    return jax.jit(lambda inputs: fn(inputs["logits"], inputs["features"]))

  def fwd_bwd(inputs):
    def loss(l, f):
      outs = fn(l, f)
      total = jnp.sum(outs[0] * inputs["g"])
      return total + (jnp.sum(outs[1] * inputs["h"]) if len(outs) > 1 else 0.0)

    return jax.value_and_grad(loss, argnums=(0, 1))(inputs["logits"], inputs["features"])

  return jax.jit(fwd_bwd)


def floor_bytes(size: dict, logit_bytes: int, mode: str, op: str) -> int:
  b, n, v, c = size["batch"], size["tokens"], size["voxels"], size["channels"]
  logits, features = b * n * v * logit_bytes, b * v * c * 4
  outputs = b * n * c * 4 + (b * v * 4 if op == "coverage" else 0)
  fwd = logits + features + outputs
  if mode == "fwd":
    return fwd
  return fwd + outputs + logits + features + logits + features  # cotangents, re-reads, gradient writes


def _max_rel_err(result, reference) -> float:
  errs = []
  for a, r in zip(jax.tree.leaves(result), jax.tree.leaves(reference)):
    a, r = np.asarray(a, np.float64), np.asarray(r, np.float64)
    errs.append(float(np.abs(a - r).max() / max(np.abs(r).max(), 1e-30)))
  return max(errs)


def _median_ms(fn, inputs, iters: int) -> float:
  jax.block_until_ready(fn(inputs))  # warm-up
  times = []
  for _ in range(iters):
    start = time.perf_counter()
    jax.block_until_ready(fn(inputs))
    times.append((time.perf_counter() - start) * 1e3)
  return statistics.median(times)


def run(args) -> dict:
  size = SIZES[args.size]
  logits_dtype = jnp.dtype(args.logits_dtype)
  inputs = make_inputs(size, logits_dtype)
  result = dict(
    device=str(jax.devices()[0].device_kind),
    backend=jax.default_backend(),
    jax=jax.__version__,
    size=args.size,
    shapes=size,
    logits_dtype=str(logits_dtype),
    peak_gbps=args.peak_gbps,
    rows=[],
  )
  ok = True

  def write():
    if args.out:
      os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
      with open(args.out, "w") as f:
        json.dump(result, f, indent=2)

  print(f"{'op':<9} {'impl':<7} {'mode':<8} {'ms':>9} {'floor ms':>9} {'peak temp GB':>13} {'max err':>9}")
  for op in OPS:
    for mode in ("fwd", "fwd+bwd"):
      reference = None
      for impl in IMPLS:
        fn = build(op, impl, mode)
        row = dict(op=op, impl=impl, mode=mode)
        try:
          compiled = fn.lower(inputs).compile()
          memory = compiled.memory_analysis()
          row["peak_temp_bytes"] = int(memory.temp_size_in_bytes) if memory is not None else None
          out = jax.device_get(compiled(inputs))
          if reference is None:
            reference, row["max_rel_err"] = out, 0.0
          else:
            row["max_rel_err"] = _max_rel_err(out, reference)
          row["agrees"] = row["max_rel_err"] <= 1e-3
          if row["agrees"]:
            row["ms"] = _median_ms(compiled, inputs, args.iters)
          else:
            ok = False
        except Exception as error:  # a kernel the backend cannot compile is a result, not a crash
          row["error"] = f"{type(error).__name__}: {str(error).splitlines()[0][:300]}"
          ok = False
        row["floor_bytes"] = floor_bytes(size, logits_dtype.itemsize, mode, op)
        row["floor_ms"] = row["floor_bytes"] / (args.peak_gbps * 1e9) * 1e3
        result["rows"].append(row)
        write()
        temp = row.get("peak_temp_bytes")
        print(
          f"{op:<9} {impl:<7} {mode:<8} {row.get('ms', float('nan')):>9.3f} {row['floor_ms']:>9.3f} "
          f"{(temp or 0) / 1e9:>13.2f} {row.get('max_rel_err', float('nan')):>9.1e}"
          + (f"  {row['error']}" if "error" in row else "")
        )
  result["all_agree"] = ok
  write()
  return result


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--size", default="paper", choices=sorted(SIZES))
  p.add_argument("--logits_dtype", default="bfloat16")
  p.add_argument("--iters", type=int, default=10)
  p.add_argument("--peak_gbps", type=float, default=3350.0, help="HBM bandwidth for the floor (H100 SXM)")
  p.add_argument("--out", default="bench/results/token_pooling.json")
  args = p.parse_args(argv)
  result = run(args)
  return 0 if result["all_agree"] else 1


if __name__ == "__main__":
  sys.exit(main())
