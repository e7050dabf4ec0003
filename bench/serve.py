"""Policy-server latency and throughput: vdp_jax.serve through a 127.0.0.1 websocket against the
same sampling call in process.

    python bench/serve.py --size=tiny                        # CPU: the BENCHMARKS.md row
    python bench/serve.py --size=paper --iters=20 --throughput_requests=4

Rows (random parameters of presets.train_config(--size), one camera, the sampler of --sampler and
--num_inference_steps; the instruction sent as an embedding, so no text encoder runs):
  in_process b1   ``Policy.sample_actions`` on a batch-1 observation from host numpy to host numpy
                  (what a client in the training process would wait for).
  socket b1       one client, one request at a time: ``serve_client.Client.infer`` round trip
                  (msgpack, websocket, the server's checks and history, the batched program at
                  batch 1, the reply); the server's own infer_ms beside it.
  in_process b8   ``Policy.sample_actions`` at batch 8: the throughput ceiling of the batcher.
  socket 8 cl.    8 client threads in this process, each sending --throughput_requests requests
                  back to back; chunks/s over the wall time, per-request p50/p99 and the mean batch
                  size the server formed (--max_batch 8, --max_wait_ms).
Latencies are p50 / p99 over --iters calls after compile and warm-up. Prints a table; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time

import jax
import numpy as np

from vdp_jax import presets, serve, serve_client
from vdp_jax.data import schema
from vdp_jax.models import make_policy

CAMERA = "front"


def percentiles(seconds: list[float]) -> dict:
  ms = 1e3 * np.asarray(seconds)
  return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)), "n": len(ms)}


def wire_frame(obs: dict, i: int) -> dict:
  """Request i: the batch-1 observation's last frame as wire keys, with its embedding and seed."""
  return {
    f"image_{CAMERA}": obs[schema.IMAGES][0, -1, 0],
    f"intrinsics_{CAMERA}": obs[schema.INTRINSICS][0, -1, 0],
    f"extrinsics_{CAMERA}": obs[schema.EXTRINSICS][0, -1, 0],
    "state": obs[schema.STATE][0, -1],
    "language_embedding": obs[schema.LANGUAGE_EMBEDDING][0],
    "is_first": i == 0,
    "seed": i,
  }


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--size", default="tiny", choices=("paper", "tiny"))
  p.add_argument("--sampler", default="ddim", choices=("ddpm", "ddim"))
  p.add_argument("--num_inference_steps", type=int, default=10)
  p.add_argument("--iters", type=int, default=100, help="timed batch-1 calls after warm-up")
  p.add_argument("--clients", type=int, default=8)
  p.add_argument("--throughput_requests", type=int, default=50, help="requests per client")
  p.add_argument("--max_wait_ms", type=float, default=5.0)
  p.add_argument("--out", default="bench/results/serve.json")
  a = p.parse_args(argv)

  config = presets.train_config(a.size)
  config.data.cameras = (CAMERA,)
  policy = make_policy(config.model)
  params = jax.jit(policy.init)(jax.random.key(0))
  server = serve.PolicyServer(
    policy,
    params,
    config,
    sampler=a.sampler,
    num_inference_steps=a.num_inference_steps,
    max_batch=a.clients,
    max_wait_ms=a.max_wait_ms,
    text_encoder=None,
  )
  start = time.perf_counter()
  server.warmup()
  compile_s = time.perf_counter() - start
  obs1 = policy.fake_obs(1, seed=0)
  obs8 = policy.fake_obs(a.clients, seed=0)
  result = {
    "device": jax.devices()[0].device_kind,
    "jax_version": jax.__version__,
    "size": a.size,
    "sampler": a.sampler,
    "num_inference_steps": a.num_inference_steps,
    "image_hw": list(config.model.image_hw),
    "grid_shape": list(config.model.volume.grid_shape),
    "max_wait_ms": a.max_wait_ms,
    "server_batch_sizes": list(server.batch_sizes),
    "server_compile_s": compile_s,
    "rows": {},
  }

  def in_process(obs, iters):
    key = jax.random.key(1)
    call = lambda: np.asarray(
      policy.sample_actions(params, obs, key, num_steps=a.num_inference_steps, sampler=a.sampler)
    )
    call()
    call()
    times = []
    for _ in range(iters):
      t = time.perf_counter()
      call()
      times.append(time.perf_counter() - t)
    return times

  b1 = in_process(obs1, a.iters)
  result["rows"]["in_process_b1"] = {**percentiles(b1), "chunks_per_s": 1 / float(np.median(b1))}
  b8 = in_process(obs8, max(10, a.iters // 4))
  result["rows"][f"in_process_b{a.clients}"] = {
    **percentiles(b8),
    "chunks_per_s": a.clients / float(np.median(b8)),
  }

  with serve.ServerThread(server) as thread:
    with serve_client.Client(port=thread.port) as client:
      for i in range(3):
        client.infer(wire_frame(obs1, i))
      times, infer_ms = [], []
      for i in range(a.iters):
        t = time.perf_counter()
        reply = client.infer(wire_frame(obs1, i))
        times.append(time.perf_counter() - t)
        infer_ms.append(reply["server_timing"]["infer_ms"])
    result["rows"]["socket_b1"] = {
      **percentiles(times),
      "chunks_per_s": 1 / float(np.median(times)),
      "server_infer_p50_ms": float(np.median(infer_ms)),
    }

    clients = [serve_client.Client(port=thread.port) for _ in range(a.clients)]
    barrier = threading.Barrier(a.clients + 1)
    latencies, batches = [], []

    def work(client):
      client.infer(wire_frame(obs1, 0))
      barrier.wait()
      for i in range(a.throughput_requests):
        t = time.perf_counter()
        reply = client.infer(wire_frame(obs1, i + 1))
        latencies.append(time.perf_counter() - t)
        batches.append(reply["server_timing"]["batch_size"])

    threads = [threading.Thread(target=work, args=(c,)) for c in clients]
    for t in threads:
      t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
      t.join()
    wall = time.perf_counter() - start
    for c in clients:
      c.close()
    result["rows"][f"socket_{a.clients}_clients"] = {
      **percentiles(latencies),
      "chunks_per_s": len(latencies) / wall,
      "mean_batch_size": float(np.mean(batches)),
    }

  print(
    f"device {result['device']}; size {a.size}; {a.sampler} {a.num_inference_steps} steps; "
    f"server batch sizes {result['server_batch_sizes']}, max_wait_ms {a.max_wait_ms}"
  )
  print(f"{'row':<22}{'p50 ms':>10}{'p99 ms':>10}{'chunks/s':>10}{'extra':>30}")
  for name, row in result["rows"].items():
    extra = ""
    if "server_infer_p50_ms" in row:
      extra = f"server infer p50 {row['server_infer_p50_ms']:.2f} ms"
    if "mean_batch_size" in row:
      extra = f"mean batch {row['mean_batch_size']:.2f}"
    print(f"{name:<22}{row['p50_ms']:>10.2f}{row['p99_ms']:>10.2f}{row['chunks_per_s']:>10.1f}{extra:>30}")
  if a.out:
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w") as f:
      json.dump(result, f, indent=2)
  return result


if __name__ == "__main__":
  main()
