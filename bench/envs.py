"""Benchmark: rendered env steps per second of the MJX tasks vs MuJoCo's C loop.

For each batch size B the jitted program is one ``lax.scan`` of ``steps`` control steps of the
vmapped env (physics substeps + ray-cast render of every camera) with a constant action; the
reported rate is B * steps / wall time after one warm-up call (compile excluded, reported
separately). The reference is MuJoCo's C ``mj_step`` (same substeps) plus ``mujoco.Renderer``
for each camera, one env, on this host's CPU (it needs an OpenGL context: MUJOCO_GL=egl).

    python bench/envs.py --task=poke_cube --image_size=128 --batch_sizes=1,4,16,64 \
        --steps=20 --out=bench_envs.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402


from vdp_jax import envs  # noqa: E402


def bench_mjx(env: envs.TabletopEnv, batch: int, steps: int) -> dict:
  action = jnp.zeros((batch, 7)).at[:, 0].set(0.005)

  def program(keys):
    state = jax.vmap(env.reset)(keys)

    def body(s, _):
      s = jax.vmap(env.step)(s, action)
      return s, s.obs[f"image_{env.camera_names[0]}"][:, 0, 0, 0]

    _, probe = jax.lax.scan(body, state, None, length=steps)
    return probe

  run = jax.jit(program)
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  t0 = time.perf_counter()
  jax.block_until_ready(run(keys))
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  jax.block_until_ready(run(keys))
  wall = time.perf_counter() - t0
  return {"batch": batch, "steps_per_s": batch * steps / wall, "wall_s": wall, "first_call_s": compile_s}


def bench_mujoco_c(env: envs.TabletopEnv, steps: int) -> dict | None:
  m = env.mj_model
  d = mujoco.MjData(m)
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  d.qpos[:] = np.asarray(state.pipeline_state.qpos)
  d.mocap_pos[:] = np.asarray(state.pipeline_state.mocap_pos)
  d.mocap_quat[:] = np.asarray(state.pipeline_state.mocap_quat)
  mujoco.mj_forward(m, d)
  height, width = env.config.image_hw
  try:
    renderer = mujoco.Renderer(m, height, width)
  except Exception as err:  # pylint: disable=broad-except
    print(f"mujoco.Renderer unavailable ({err}); C reference without rendering only")
    renderer = None
  t0 = time.perf_counter()
  for _ in range(steps):
    d.mocap_pos[env.hand_mocap, 0] += 0.005 / env.substeps
    for _ in range(env.substeps):
      mujoco.mj_step(m, d)
    if renderer is not None:
      for cam in env.camera_names:
        renderer.update_scene(d, camera=cam)
        renderer.render()
  wall = time.perf_counter() - t0
  if renderer is not None:
    renderer.close()
  return {"batch": 1, "steps_per_s": steps / wall, "wall_s": wall, "rendered": renderer is not None}


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--task", default="poke_cube", choices=envs.TASKS)
  parser.add_argument("--image_size", type=int, default=128)
  parser.add_argument("--batch_sizes", default="1,4,16,64")
  parser.add_argument("--steps", type=int, default=20)
  parser.add_argument("--c_steps", type=int, default=200)
  parser.add_argument("--out", default="bench_envs.json")
  args = parser.parse_args()
  env = envs.make(args.task, image_hw=(args.image_size, args.image_size))
  rows = []
  for batch in (int(b) for b in args.batch_sizes.split(",")):
    row = bench_mjx(env, batch, args.steps)
    rows.append(row)
    print(
      f"mjx B={batch:5d}: {row['steps_per_s']:10.1f} env-steps/s (first call {row['first_call_s']:.1f}s)",
      flush=True,
    )
  c_row = bench_mujoco_c(env, args.c_steps)
  device = jax.devices()[0]
  result = {
    "task": args.task,
    "image_hw": [args.image_size] * 2,
    "cameras": list(env.camera_names),
    "substeps": env.substeps,
    "device": f"{device.platform}:{device.device_kind}",
    "host": platform.processor() or platform.machine(),
    "cpu_count": os.cpu_count(),
    "jax": jax.__version__,
    "mujoco": mujoco.__version__,
    "mjx": rows,
    "mujoco_c": c_row,
  }
  with open(args.out, "w") as f:
    json.dump(result, f, indent=2)
  print(
    f"\n| backend | batch | env-steps/s ({args.task}, {args.image_size}x{args.image_size}, "
    f"{len(env.camera_names)} cam) |\n|---|---|---|"
  )
  for row in rows:
    print(f"| MJX + mjx.ray ({result['device']}) | {row['batch']} | {row['steps_per_s']:.1f} |")
  label = "MuJoCo C mj_step + Renderer" if c_row["rendered"] else "MuJoCo C mj_step (no GL)"
  print(f"| {label} (1 CPU thread) | 1 | {c_row['steps_per_s']:.1f} |")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
