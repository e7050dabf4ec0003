"""The token learner's 3D convolution, native (``nn.Conv``) against ``StackedConv3D`` (one 2D conv).

    JAX_PLATFORMS=cpu python bench/conv3d.py                 # the quickstart's first conv at 12^3
    JAX_PLATFORMS=cpu python bench/conv3d.py --grid=8 --cin=32 --cout=16

Times the forward pass and forward + backward (gradients wrt the input and both parameters) of
one SAME 3^3 convolution on (B, X, X, X, Cin), jitted, best of --repeats means over --iters calls.
Prints a table and writes JSON (--out).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax.models.tokens import StackedConv3D


def time_call(fn, args, iters, repeats):
  jax.block_until_ready(fn(*args))  # compile + warm-up
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    for _ in range(iters):
      out = fn(*args)
    jax.block_until_ready(out)
    best = min(best, (time.perf_counter() - t0) / iters)
  return best * 1e3


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--batch", type=int, default=16)
  p.add_argument("--grid", type=int, default=12)
  p.add_argument("--cin", type=int, default=32)
  p.add_argument("--cout", type=int, default=16)
  p.add_argument("--kernel", type=int, default=3)
  p.add_argument("--iters", type=int, default=20)
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--out", default="bench/results/conv3d.json")
  a = p.parse_args(argv)
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(a.batch,) + (a.grid,) * 3 + (a.cin,)), jnp.float32)
  cotangent = jnp.asarray(rng.normal(size=x.shape[:-1] + (a.cout,)), jnp.float32)
  modules = {
    "native": nn.Conv(a.cout, (a.kernel,) * 3, padding="SAME"),
    "stacked2d": StackedConv3D(a.cout, a.kernel),
  }
  params = modules["native"].init(jax.random.key(0), x)  # the same tree serves both
  rows = []
  print(f"{'conv':<10}{'fwd ms':>10}{'fwd+bwd ms':>12}")
  for name, module in modules.items():
    fwd = jax.jit(module.apply)
    grad = jax.jit(jax.grad(lambda p, v, m=module: jnp.sum(m.apply(p, v) * cotangent), argnums=(0, 1)))
    row = {
      "conv": name,
      "fwd_ms": time_call(fwd, (params, x), a.iters, a.repeats),
      "fwd_bwd_ms": time_call(grad, (params, x), a.iters, a.repeats),
      "shape": list(x.shape),
      "cout": a.cout,
      "kernel": a.kernel,
      "device": jax.devices()[0].device_kind,
    }
    rows.append(row)
    print(f"{name:<10}{row['fwd_ms']:>10.1f}{row['fwd_bwd_ms']:>12.1f}", flush=True)
  os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
  with open(a.out, "w") as f:
    json.dump(rows, f, indent=2)
  print(f"wrote {a.out}")


if __name__ == "__main__":
  main()
