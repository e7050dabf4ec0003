"""Action-chunk latency and throughput of Policy.sample_actions, with the encoder / loop split.

    python bench/inference.py --size=paper --dtype=bfloat16 --batch=1 --out=bench/results/inference_bf16_b1.json
    python bench/inference.py --size=paper --dtype=bfloat16 --batch=256 --iters=5 --out=bench/results/inference_bf16_b256.json
    python bench/inference.py --size=tiny --batch=1,2 --iters=2     # CPU smoke run

For every dtype, batch and sampler (default DDPM-100, the paper's, and DDIM-10):
  chunk      one call of ``Policy.sample_actions`` (one jitted program: observation
             encoder + the whole denoising ``lax.scan``), observation already on the device;
             the median wall time over --iters calls after compile and one warm-up call, and
             chunks/s = batch / that time (batch 1: the latency a robot waits for each chunk;
             batch 256: throughput, e.g. for parallel evaluation).
  encoder    ``Policy.encode`` alone (ResNet-18 GN, volume, token learner, text and proprio
             tokens, the decoder's observation encoder): what runs once per chunk.
  loop       ``diffusion.sample`` alone over a precomputed conditioning: num_steps denoiser passes.
The three are separate jitted programs timed the same way, so encoder + loop ~= chunk; the JSON
also has the largest difference between the chunk's actions and the split programs' (same rng),
which shows the split computes the same thing. Paper size is vdp_jax/presets.py
``model_config('paper')`` (one camera, two frames, 256x256, 40^3 voxels); --size=tiny is for CPU checks.

Prints a table and writes JSON (--out) after every row.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp


from vdp_jax.presets import model_config  # noqa: E402
from vdp_jax import diffusion  # noqa: E402
from vdp_jax.models import Policy, make_policy  # noqa: E402


def _median_ms(fn, iters: int) -> float:
  times = []
  for _ in range(iters):
    start = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - start)
  return 1e3 * statistics.median(times)


def _first_call_s(fn) -> float:
  """Wall time of the first call (trace + compile + one run), then one more warm-up call."""
  start = time.perf_counter()
  jax.block_until_ready(fn())
  seconds = time.perf_counter() - start
  jax.block_until_ready(fn())
  return seconds


def init_params(policy: Policy):
  """``policy.init`` compiled at XLA backend optimisation level 0: it runs once and is not timed,
  and its ~700 small initialiser fusions otherwise take longer to compile than the sampling
  program itself (on CPU, two to four times as long at the default level as at level 0). An
  'rbg' key draws each parameter with one RngBitGenerator op instead of a threefry expansion."""
  key = jax.random.key(0, impl="rbg")
  compiled = jax.jit(policy.init).lower(key).compile({"xla_backend_optimization_level": 0})
  return compiled(key)


def split_programs(policy: Policy):
  """(encoder(params, obs) -> cond, loop(params, cond, rng, num_steps, sampler) -> actions), jitted.

  Together they compute what ``policy.sample_actions`` does in one program (``_sample``).
  """
  c = policy.config

  @jax.jit
  def encoder(params, obs):
    context, _ = policy.encode(params, obs)
    return context  # (depth, B, width)

  @functools.partial(jax.jit, static_argnames=("num_steps", "sampler"))
  def loop(params, cond, rng, num_steps, sampler):
    def denoise_fn(x, t):
      return policy.denoise(params, x, t, cond)

    shape = (cond.shape[1], c.action_horizon, c.action_dim)
    x0 = diffusion.sample(
      denoise_fn,
      policy.schedule,
      shape,
      rng,
      num_inference_steps=num_steps,
      method=sampler,
      clip_sample=c.diffusion.clip_sample,
    )
    # Without norm_stats the policy's action range is the identity [-1, 1].
    return x0

  return encoder, loop


def time_one(policy, params, obs, encoder, loop, sampler: str, steps: int, iters: int) -> dict:
  """Chunk, encoder and loop timings of one (batch, sampler) as a JSON row."""
  batch = obs["images"].shape[0]
  rng = jax.random.key(1)
  chunk = lambda: policy.sample_actions(params, obs, rng, num_steps=steps, sampler=sampler)
  compile_s = _first_call_s(chunk)
  chunk_ms = _median_ms(chunk, iters)
  # The encoder program is the same for every sampler; jit's cache makes later compiles free.
  encoder_compile_s = _first_call_s(lambda: encoder(params, obs))
  encoder_ms = _median_ms(lambda: encoder(params, obs), iters)
  cond = encoder(params, obs)
  run_loop = lambda: loop(params, cond, rng, num_steps=steps, sampler=sampler)
  loop_compile_s = _first_call_s(run_loop)
  loop_ms = _median_ms(run_loop, iters)
  split_diff = float(jnp.max(jnp.abs(chunk() - run_loop())))
  mem = jax.local_devices()[0].memory_stats() or {}
  return dict(
    chunk_ms=chunk_ms,
    chunks_per_s=batch / (chunk_ms * 1e-3),
    encoder_ms=encoder_ms,
    loop_ms=loop_ms,
    loop_ms_per_step=loop_ms / steps,
    encoder_fraction=encoder_ms / (encoder_ms + loop_ms),
    split_max_abs_diff=split_diff,
    compile_s=compile_s,
    encoder_compile_s=encoder_compile_s,
    loop_compile_s=loop_compile_s,
    # Process-wide high-water mark so far (None on CPU), not this row's alone.
    peak_memory_gib_so_far=mem["peak_bytes_in_use"] / 2**30 if "peak_bytes_in_use" in mem else None,
  )


def parse_samplers(text: str) -> list[tuple[str, int]]:
  """'ddpm:100,ddim:10' -> [('ddpm', 100), ('ddim', 10)]."""
  out = []
  for item in text.split(","):
    name, _, steps = item.partition(":")
    if name not in diffusion.SAMPLING_METHODS or not steps.isdigit() or int(steps) < 1:
      raise ValueError(f"--samplers: expected items like 'ddpm:100' or 'ddim:10', got {item!r}")
    out.append((name, int(steps)))
  return out


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--size", default="paper", choices=("paper", "tiny"))
  p.add_argument("--dtype", default="float32,bfloat16", help="compute dtypes, comma-separated")
  p.add_argument("--batch", default="1,256", help="batch sizes, comma-separated")
  p.add_argument("--samplers", default="ddpm:100,ddim:10", help="sampler:num_steps, comma-separated")
  p.add_argument("--cameras", type=int, default=1)
  p.add_argument(
    "--iters", type=int, default=10, help="timed calls after the warm-up; the median is reported"
  )
  p.add_argument("--out", default="bench/results/inference.json")
  a = p.parse_args(argv)
  samplers = parse_samplers(a.samplers)
  batches = [int(b) for b in a.batch.split(",")]
  c = model_config(a.size)
  result = {
    "device": jax.devices()[0].device_kind,
    "jax_version": jax.__version__,
    "size": a.size,
    "iters": a.iters,
    "config": dict(
      image_hw=list(c.image_hw),
      cameras=a.cameras,
      obs_horizon=c.obs_horizon,
      grid_shape=list(c.volume.grid_shape),
      channels=c.backbone.channels,
      num_tokens=c.tokens.num_tokens,
      decoder_width=c.decoder.width,
      decoder_depth=c.decoder.depth,
      action_horizon=c.action_horizon,
    ),
    "rows": [],
  }

  def write():
    if a.out:
      os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
      with open(a.out, "w") as f:
        json.dump(result, f, indent=2)

  print(f"device {result['device']}; size {a.size}; median of {a.iters} calls after compile + warm-up")
  print(
    f"{'dtype':<10}{'batch':>6}{'sampler':>10}{'chunk ms':>10}{'chunks/s':>10}{'encoder ms':>11}"
    f"{'loop ms':>9}{'ms/step':>9}{'enc %':>7}{'compile s':>10}"
  )
  params = None
  for dtype in a.dtype.split(","):
    c = model_config(a.size)
    c.dtype = dtype
    c.num_cameras = a.cameras
    policy = make_policy(c)
    if params is None:  # float32 parameters whatever the compute dtype: one init serves all
      params = init_params(policy)
    encoder, loop = split_programs(policy)
    for batch in batches:
      obs = jax.device_put(policy.fake_obs(batch))
      for sampler, steps in samplers:
        row = {"dtype": dtype, "batch": batch, "sampler": sampler, "num_steps": steps}
        try:
          row.update(time_one(policy, params, obs, encoder, loop, sampler, steps, a.iters))
        except jax.errors.JaxRuntimeError as e:  # e.g. RESOURCE_EXHAUSTED at a large batch
          row["error"] = str(e).splitlines()[0][:300]
        result["rows"].append(row)
        write()
        name = f"{sampler}-{steps}"
        if "error" in row:
          print(f"{dtype:<10}{batch:>6}{name:>10}  error: {row['error'][:80]}", flush=True)
          continue
        print(
          f"{dtype:<10}{batch:>6}{name:>10}{row['chunk_ms']:>10.1f}{row['chunks_per_s']:>10.1f}"
          f"{row['encoder_ms']:>11.1f}{row['loop_ms']:>9.1f}{row['loop_ms_per_step']:>9.2f}"
          f"{100 * row['encoder_fraction']:>7.0f}{row['compile_s']:>10.1f}",
          flush=True,
        )
  if a.out:
    print(f"wrote {a.out}")
  return result


if __name__ == "__main__":
  main()
