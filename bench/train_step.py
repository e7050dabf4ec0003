"""Train-step throughput of a VolumeDP configuration: samples/s, step time, memory high-water mark.

    python bench/train_step.py --size=paper --batch=8,64 --dtype=float32,bfloat16
    python bench/train_step.py --batch=64 --dtype=bfloat16 --set tokens.num_conv_layers=1 --profile_dir=/tmp/prof

One step = loss (Eq. 4 + auxiliary BCE) + gradient + AdamW update, jitted with donated buffers.
Prints a table and writes JSON (--out). The FLOPs per sample come from XLA's cost analysis of the
same program, so MFU = achieved FLOP/s over --peak_tflops (the device's dense peak; H100 SXM
bf16 ~989 TFLOP/s, tf32 ~495).
"""

from __future__ import annotations

import argparse
import ast
import gzip
import glob
import json
import os
import time

import jax
import optax


from vdp_jax.presets import model_config  # noqa: E402
from vdp_jax.models import make_policy  # noqa: E402


def apply_overrides(c, overrides):
  """`key.sub=value` strings (value a Python literal) -> fields of the model config."""
  for item in overrides:
    key, _, value = item.partition("=")
    node = c
    *parents, leaf = key.split(".")
    for name in parents:
      node = node[name]
    if leaf not in node:
      raise ValueError(f"--set {item!r}: model config has no field {key!r}")
    try:
      node[leaf] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      node[leaf] = value


def summarize_trace(profile_dir, top=25):
  """Top device ops of a perfetto trace (jax.profiler, create_perfetto_trace=True): name -> total ms."""
  paths = sorted(glob.glob(os.path.join(profile_dir, "**", "*.trace.json.gz"), recursive=True))
  if not paths:
    return []
  with gzip.open(paths[-1]) as f:
    trace = json.load(f)
  events = trace["traceEvents"] if isinstance(trace, dict) else trace
  # Device (GPU stream) threads: the process names in metadata events say /device:GPU.
  gpu_pids = {
    e["pid"]
    for e in events
    if e.get("ph") == "M"
    and e.get("name") == "process_name"
    and "GPU" in str(e.get("args", {}).get("name", ""))
  }
  totals = {}
  for e in events:
    if e.get("ph") != "X" or (gpu_pids and e.get("pid") not in gpu_pids):
      continue
    name = e.get("args", {}).get("hlo_op") or e.get("name", "?")
    totals[name] = totals.get(name, 0.0) + float(e.get("dur", 0.0)) / 1e3
  return sorted(({"op": k, "ms": round(v, 3)} for k, v in totals.items()), key=lambda r: -r["ms"])[:top]


def bench_one(size, batch, dtype, cameras, iters, peak_tflops, overrides=(), profile_dir=None):
  c = model_config(size)
  c.dtype = dtype
  c.num_cameras = cameras
  apply_overrides(c, overrides)
  policy = make_policy(c)
  params = policy.init(jax.random.key(0))
  tx = optax.adamw(1e-4)
  opt_state = tx.init(params)
  data = jax.device_put(policy.fake_batch(batch))

  def step(params, opt_state, batch, rng):
    (loss, _), grads = jax.value_and_grad(policy.compute_loss, has_aux=True)(params, batch, rng)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  step = jax.jit(step, donate_argnums=(0, 1))
  lowered = step.lower(params, opt_state, data, jax.random.key(1))
  # FLOPs from the lowered (pre-backend) HLO: on GPU the compiled program's cost analysis leaves
  # out convolutions that became cuDNN custom calls (most of the model's FLOPs are in them).
  cost = lowered.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
  t_compile = time.perf_counter()
  compiled = lowered.compile()
  compile_s = time.perf_counter() - t_compile
  params, opt_state, loss = compiled(params, opt_state, data, jax.random.key(1))  # warm-up
  loss.block_until_ready()
  t0 = time.perf_counter()
  for i in range(iters):
    params, opt_state, loss = compiled(params, opt_state, data, jax.random.fold_in(jax.random.key(2), i))
  loss.block_until_ready()
  dt = (time.perf_counter() - t0) / iters
  mem = jax.local_devices()[0].memory_stats() or {}
  top_ops = []
  if profile_dir:
    run_dir = os.path.join(profile_dir, f"{size}_b{batch}_{dtype}")
    with jax.profiler.trace(run_dir, create_perfetto_trace=True):
      params, opt_state, loss = compiled(params, opt_state, data, jax.random.key(3))
      loss.block_until_ready()
    top_ops = summarize_trace(run_dir)
    with open(os.path.join(run_dir, "hlo.txt"), "w") as f:
      f.write(compiled.as_text())
  return {
    "size": size,
    "batch": batch,
    "dtype": dtype,
    "cameras": cameras,
    "step_ms": dt * 1e3,
    "samples_per_s": batch / dt,
    "gflop_per_sample": flops / batch / 1e9,
    "mfu": flops / dt / (peak_tflops * 1e12),
    "peak_memory_gib": mem.get("peak_bytes_in_use", 0) / 2**30,
    "loss": float(loss),
    "device": jax.devices()[0].device_kind,
    "compile_s": compile_s,
    "overrides": list(overrides),
    "top_ops": top_ops,
  }


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--size", default="paper")
  p.add_argument("--batch", default="8,64")
  p.add_argument("--dtype", default="float32,bfloat16")
  p.add_argument("--cameras", type=int, default=1)
  p.add_argument("--iters", type=int, default=10)
  p.add_argument("--peak_tflops", type=float, default=989.0)
  p.add_argument("--out", default="bench/results/train_step.json")
  p.add_argument("--set", action="append", default=[], help="model config override key=value (repeatable)")
  p.add_argument(
    "--profile_dir", default=None, help="also trace one step (jax.profiler) and list the top ops"
  )
  a = p.parse_args(argv)
  rows = []
  print(
    f"{'size':<6}{'batch':>6}{'dtype':>10}{'step ms':>10}{'samples/s':>11}{'GFLOP/s.':>10}{'MFU':>7}{'peak GiB':>10}"
  )
  for dtype in a.dtype.split(","):
    for batch in map(int, a.batch.split(",")):
      r = bench_one(a.size, batch, dtype, a.cameras, a.iters, a.peak_tflops, a.set, a.profile_dir)
      rows.append(r)
      print(
        f"{r['size']:<6}{batch:>6}{dtype:>10}{r['step_ms']:>10.1f}{r['samples_per_s']:>11.1f}"
        f"{r['gflop_per_sample']:>10.1f}{r['mfu']:>7.3f}{r['peak_memory_gib']:>10.2f}",
        flush=True,
      )
      for op in r["top_ops"][:12]:
        print(f"    {op['ms']:>9.3f} ms  {op['op'][:100]}")
      os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
      with open(a.out, "w") as f:
        json.dump(rows, f, indent=2)
  print(f"wrote {a.out}")


if __name__ == "__main__":
  main()
