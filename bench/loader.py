"""Loader throughput (samples/s) and memory over a run: 256x256, two frames, one camera, batch 64.

Writes a synthetic LIBERO-like RLDS dataset (128x128 JPEG frames, as LIBERO's HDF5 has, resized
to 256x256 by the loader; more episodes than the loader's episode cache so records are parsed
again and again as in a real suite), then times the loader for several worker counts and kinds.

    python bench/loader.py                       # table + bench/results/loader_<host>.json
    python bench/loader.py --workers 0,2,4,8,16 --batches 40
    python bench/loader.py --memory_batches 10000  # RSS over the run (flat = no leak)

Target: >= 1,500 samples/s on a 16-core host, faster than the train step consumes them (BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time

import numpy as np


from vdp_jax.data import loader as loader_lib  # noqa: E402
from vdp_jax.data import rlds, transforms  # noqa: E402


def synthetic_episode(seed: int, num_steps: int, hw=(128, 128)) -> dict:
  rng = np.random.default_rng(seed)
  rows, cols = np.mgrid[0 : hw[0], 0 : hw[1]]
  base = np.stack([rows * 2.0, cols * 2.0, (rows + cols) * 1.0], -1)
  # Smooth scene + texture noise: JPEG sizes close to rendered LIBERO frames (~6-9 KB).
  frames = (
    base[None] + rng.integers(0, 80, (num_steps, 1, 1, 3)) + rng.normal(0, 6, (num_steps,) + hw + (3,))
  ) % 256
  K = np.array([[154.5, 0, 64], [0, 154.5, 64], [0, 0, 1]], np.float32)
  E = np.eye(4, dtype=np.float32)
  E[2, 3] = 1.5
  T = num_steps
  gripper = np.where(np.arange(T) < T // 2, -1.0, 1.0)
  return {
    "steps": {
      "observation": {
        "image_agentview": frames.astype(np.uint8),
        "intrinsics_agentview": np.broadcast_to(K, (T, 3, 3)),
        "extrinsics_agentview": np.broadcast_to(E, (T, 4, 4)),
        "state": np.concatenate(
          [rng.normal(size=(T, 6)), np.where(gripper[:, None] > 0, 0.0, 0.04) * [1, -1]], 1
        ),
      },
      "action": np.concatenate([rng.normal(size=(T, 6)), gripper[:, None]], 1),
      "language_instruction": f"task {seed % 10}",
      "reward": np.zeros(T),
      "discount": np.ones(T),
      "is_first": np.arange(T) == 0,
      "is_last": np.arange(T) == T - 1,
      "is_terminal": np.arange(T) == T - 1,
    },
    "episode_metadata": {
      "file_path": f"synthetic_{seed}",
      "success": True,
      "volume_bounds": np.array([[-1, -1, 0], [1, 1, 1]], np.float32),
    },
  }


def embed(texts):
  return np.stack([np.random.default_rng(abs(hash(t)) % 2**32).standard_normal(384) for t in texts]).astype(
    np.float32
  )


def rss_mb() -> float:
  with open("/proc/self/status") as f:
    for line in f:
      if line.startswith("VmRSS"):
        return int(line.split()[1]) / 1024
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def loader_config(batch_size, workers, kind, image_size=256):
  return loader_lib.LoaderConfig(
    batch_size=batch_size,
    num_workers=workers,
    worker_type=kind,
    prefetch_batches=max(2, workers // 4 + 1),
    sample=transforms.SampleConfig(
      cameras=("agentview",),
      obs_horizon=2,
      action_horizon=16,
      frames=transforms.FrameConfig(image_hw=(image_size, image_size), augment="shift"),
    ),
  )


def time_loader(path, workers, kind, batches, batch_size, warmup=3):
  config = loader_config(batch_size, workers, kind)
  iterator = iter(loader_lib.Loader(path, config, process_index=0, process_count=1))
  for _ in range(warmup):
    next(iterator)
  start = time.perf_counter()
  for _ in range(batches):
    batch = next(iterator)
  elapsed = time.perf_counter() - start
  iterator.close()
  assert batch["images"].shape == (batch_size, 2, 1, 256, 256, 3)
  return batches * batch_size / elapsed


def main():
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--episodes", type=int, default=120)
  parser.add_argument("--steps", type=int, default=100)
  parser.add_argument("--batch_size", type=int, default=64)
  parser.add_argument("--batches", type=int, default=20)
  parser.add_argument("--workers", default=None, help="comma-separated worker counts (default: 0,2,...,cpus)")
  parser.add_argument("--kinds", default="thread,process")
  parser.add_argument(
    "--memory_batches", type=int, default=0, help="also run this many batches and record RSS"
  )
  parser.add_argument("--memory_image_size", type=int, default=256, help="image size of the memory run")
  parser.add_argument("--data_dir", default=None, help="reuse/keep the synthetic dataset here")
  parser.add_argument("--out", default=None)
  args = parser.parse_args()

  cpus = os.cpu_count() or 1
  workers = (
    [int(w) for w in args.workers.split(",")]
    if args.workers
    else sorted({0, 2, cpus} | ({4, 8} if cpus >= 8 else set()))
  )
  data_dir = args.data_dir or tempfile.mkdtemp(prefix="vdp_loader_bench_")
  path = os.path.join(data_dir, "bench_ds")
  if not os.path.exists(path):
    start = time.perf_counter()
    rlds.write_episodes(
      (synthetic_episode(i, args.steps) for i in range(args.episodes)),
      path,
      "bench_ds",
      embed_fn=embed,
      jpeg_quality=90,
    )
    print(f"wrote {args.episodes} x {args.steps} steps in {time.perf_counter() - start:.1f} s")
  results = []
  memory = []
  out = args.out or os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "results", f"loader_{platform.node()}.json"
  )
  os.makedirs(os.path.dirname(out), exist_ok=True)

  def save():  # after every measurement, so a run cut short still leaves its numbers
    with open(out, "w") as f:
      json.dump(
        {
          "host": platform.node(),
          "cpus": cpus,
          "batch_size": args.batch_size,
          "image_hw": [256, 256],
          "frames": 2,
          "cameras": 1,
          "episodes": args.episodes,
          "steps_per_episode": args.steps,
          "results": results,
          "memory": memory,
        },
        f,
        indent=1,
      )

  print(f"host {platform.node()}: {cpus} cpus; batch {args.batch_size}, 256x256, 2 frames, 1 camera")
  print(f"{'workers':>8} {'kind':>8} {'samples/s':>10}")
  for kind in [k for k in args.kinds.split(",") if k]:
    for w in workers:
      if w == 0 and kind == "process":
        continue
      rate = time_loader(path, w, kind, args.batches, args.batch_size)
      results.append({"workers": w, "kind": kind if w else "inline", "samples_per_s": round(rate, 1)})
      print(f"{w:>8} {results[-1]['kind']:>8} {rate:>10.1f}", flush=True)
      save()
  if args.memory_batches:
    best = max(results, key=lambda r: r["samples_per_s"]) if results else {"workers": 2, "kind": "thread"}
    kind = best["kind"] if best["kind"] != "inline" else "thread"
    config = loader_config(args.batch_size, best["workers"], kind, args.memory_image_size)
    print(
      f"memory run: {args.memory_batches} batches, {best['workers']} {kind} workers, "
      f"{args.memory_image_size}x{args.memory_image_size}"
    )
    iterator = iter(loader_lib.Loader(path, config, process_index=0, process_count=1))
    start = time.perf_counter()
    every = max(1, args.memory_batches // 20)
    for i in range(args.memory_batches):
      next(iterator)
      if i % every == 0 or i == args.memory_batches - 1:
        memory.append(
          {"batch": i, "rss_mb": round(rss_mb(), 1), "seconds": round(time.perf_counter() - start, 1)}
        )
        print(f"batch {i}: RSS {memory[-1]['rss_mb']} MB ({memory[-1]['seconds']} s)", flush=True)
        save()
    iterator.close()
  save()
  print(f"wrote {out}")


if __name__ == "__main__":
  main()
