"""`vdp_jax.train` as 2 processes x 2 CPU devices (JAX's distributed runtime, gloo collectives).

One run of the micro config is trained four ways: as one process with 4 devices (the
reference); as 2 processes through `launch/slurm.sbatch`, with `launch/multihost.py
--emulate=slurm` standing in for `srun`, stopped at step 2; resumed to step 4 through
`launch/tpu_vm.sh train`, with a stand-in `gcloud` that runs the template's ssh command as two
local workers; and through `launch/multihost.py` directly, with one process SIGKILLed mid-run.
So the three launch paths of a cluster run are the ones tested. The 2-process run must log the
reference's losses and end with its parameters, load disjoint rows of each global batch, write
one checkpoint (orbax's multi-host protocol), and the killed run must end within a bounded time
with an error that names the dead process.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import test_train_utils as tu

ROOT = tu.ROOT
BATCH = 4
HEARTBEAT_S = 10  # the killed run's survivors must notice within this (plus the launcher's report)


def _executable(path, text: str) -> str:
  with open(path, "w", encoding="utf-8") as f:
    f.write(text)
  os.chmod(path, os.stat(path).st_mode | stat.S_IXUSR)
  return str(path)


@pytest.fixture(scope="module")
def micro(tmp_path_factory):
  base = tmp_path_factory.mktemp("multi_process")
  data = tu.write_dataset(str(base), num_episodes=4)
  bin_dir = base / "bin"
  bin_dir.mkdir()
  # The templates call `python`; the tests' interpreter (with its environment) stands in.
  _executable(bin_dir / "python", f'#!/bin/sh\nexec {sys.executable} "$@"\n')
  launcher = f"{sys.executable} {os.path.join(ROOT, 'launch', 'multihost.py')}"
  # srun: drop its options, start the job step's tasks as 2 local processes with SLURM's variables.
  _executable(
    bin_dir / "srun",
    '#!/usr/bin/env bash\nwhile [[ "$1" == --* ]]; do shift; done\n'
    f'exec {launcher} --processes=2 --devices_per_process=2 --emulate=slurm --as_is -- "$@"\n',
  )
  # gcloud compute tpus tpu-vm ssh NAME --worker=all --command=CMD: CMD on 2 local "workers".
  _executable(
    bin_dir / "gcloud",
    '#!/usr/bin/env bash\nfor a in "$@"; do case "$a" in --command=*) cmd="${a#--command=}";; esac; done\n'
    f'exec {launcher} --processes=2 --devices_per_process=2 --as_is -- bash -c "$cmd"\n',
  )
  # The TPU VM template runs from ~/vdp_jax with its .venv: a home holding this checkout's package.
  home = base / "home"
  (home / "vdp_jax" / ".venv" / "bin").mkdir(parents=True)
  for name in ("vdp_jax", "launch", "configs"):
    os.symlink(os.path.join(ROOT, name), home / "vdp_jax" / name)
  _executable(home / "vdp_jax" / ".venv" / "bin" / "python", f'#!/bin/sh\nexec {sys.executable} "$@"\n')
  env = tu.child_env(str(base / "jax_cache"))
  env["PATH"] = os.pathsep.join([str(bin_dir), env["PATH"]])
  env["PYTHONUNBUFFERED"] = "1"
  return {"base": base, "config": tu.write_config(str(base), data), "env": env, "home": str(home)}


def _overrides(extra=()):
  return [f"--config.batch_size={BATCH}", "--config.checkpoint.async_save=False", *extra]


def _run(argv, env, timeout=600) -> str:
  proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout, check=False)
  out = proc.stdout + proc.stderr
  assert proc.returncode == 0, f"{argv[:3]} failed (rc {proc.returncode}):\n{out[-8000:]}"
  return out


def _losses(workdir) -> dict[int, float]:
  with open(os.path.join(workdir, "metrics.jsonl"), encoding="utf-8") as f:
    rows = [json.loads(line) for line in f]
  assert len({r["step"] for r in rows}) == len(rows), rows  # every step logged once
  return {r["step"]: r["train/loss"] for r in rows}


def _params(workdir, use_ema):
  import jax  # pylint: disable=import-outside-toplevel

  from vdp_jax import checkpoint  # pylint: disable=import-outside-toplevel

  _, params, _ = checkpoint.load_policy(os.path.join(workdir, "checkpoints"), use_ema=use_ema)
  return jax.tree_util.tree_flatten_with_path(jax.device_get(params))[0]


@pytest.fixture(scope="module")
def reference(micro):
  workdir = str(micro["base"] / "one_process")
  env = tu.child_env(str(micro["base"] / "jax_cache"), devices=4)
  _run(tu.train_command(micro["config"], workdir, *_overrides()), env)
  return workdir


def test_two_processes_train_resume_and_match_one_process(micro, reference):
  workdir = str(micro["base"] / "two_processes")
  # Steps 1-2: the SLURM template, srun emulated.
  slurm_env = {**micro["env"], "SLURM_SUBMIT_DIR": ROOT}
  train = ["python", "-m", "vdp_jax.train", f"--config={micro['config']}", f"--workdir={workdir}"]
  out = _run(
    ["bash", os.path.join(ROOT, "launch", "slurm.sbatch"), *train, *_overrides(["--stop_at_step=2"])],
    slurm_env,
  )
  assert "scheduler-detected" in out, out[-3000:]  # jax found the cluster through SLURM's variables
  for p, rows in ((0, "[0, 2)"), (1, "[2, 4)")):
    assert (
      f"[p{p}]" in out and f"process {p} of 2 loads rows {rows} of each global batch of {BATCH}" in out
    ), out[-3000:]
  steps = sorted(os.listdir(os.path.join(workdir, "checkpoints")))
  assert steps == ["2"], steps  # one checkpoint, written together by both processes
  assert os.path.exists(os.path.join(workdir, "checkpoints", "2", "_CHECKPOINT_METADATA"))

  # Steps 3-4: the TPU VM template resumes the same workdir.
  tpu_env = {**micro["env"], "HOME": micro["home"], "TPU_NAME": "local", "ZONE": "here"}
  args = [f"--config={micro['config']}", f"--workdir={workdir}", *_overrides()]
  out = _run(["bash", os.path.join(ROOT, "launch", "tpu_vm.sh"), "train", *args], tpu_env)
  assert "launch/multihost.py" in out and "resumed from" in out, out[-3000:]
  assert sorted(os.listdir(os.path.join(workdir, "checkpoints"))) == ["2", "4"]

  expected = _losses(reference)
  got = _losses(workdir)
  assert sorted(got) == [1, 2, 3, 4] == sorted(expected), (got, expected)
  for step, loss in expected.items():
    np.testing.assert_allclose(got[step], loss, rtol=2e-5, err_msg=f"step {step}")
  # Parameters: Adam turns a gradient that is pure rounding noise (an attention key's bias, which
  # softmax ignores) into a step of about lr, so single entries may differ by a few lr; a
  # different batch or a missed all-reduce moves every entry by that much.
  lr = 1e-4  # the micro config's optim.lr
  for use_ema in (False, True):
    pairs = list(zip(_params(workdir, use_ema), _params(reference, use_ema), strict=True))
    for (path, a), (_, b) in pairs:
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=4 * lr, err_msg=f"{path} (ema={use_ema})")
    diff = np.concatenate([np.ravel(a - b) for (_, a), (_, b) in pairs])
    rms = float(np.sqrt(np.mean(np.square(diff, dtype=np.float64))))
    assert rms < 1e-2 * lr, f"parameters (ema={use_ema}) differ by {rms:.3g} RMS"


def test_a_killed_process_stops_the_run_with_an_error_naming_it(micro):
  workdir = str(micro["base"] / "killed")
  command = [
    sys.executable,
    os.path.join(ROOT, "launch", "multihost.py"),
    "--processes=2",
    "--devices_per_process=2",
    f"--grace_s={6 * HEARTBEAT_S}",
    "--",
    *tu.train_command(micro["config"], workdir, *_overrides(["--config.total_steps=100000"])),
    f"--config.distributed_heartbeat_s={HEARTBEAT_S}",
  ]
  proc = subprocess.Popen(
    command,
    cwd=ROOT,
    env=micro["env"],
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
    start_new_session=True,  # a failed test stops the launcher and its processes together
  )
  lines: list[str] = []
  reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
  reader.start()
  metrics = os.path.join(workdir, "metrics.jsonl")
  deadline = time.monotonic() + 400
  try:
    while not (os.path.exists(metrics) and os.path.getsize(metrics)):  # training has started
      assert proc.poll() is None and time.monotonic() < deadline, "".join(lines)[-4000:]
      time.sleep(0.5)
    pid = next(int(l.split("pid ")[1]) for l in lines if l.startswith("multihost: process 1: pid"))
    os.kill(pid, signal.SIGKILL)
    killed_at = time.monotonic()
    rc = proc.wait(timeout=8 * HEARTBEAT_S + 30)
  finally:
    if proc.poll() is None:
      os.killpg(proc.pid, signal.SIGKILL)
  elapsed = time.monotonic() - killed_at
  reader.join(timeout=5)
  out = "".join(lines)
  assert rc != 0, out[-4000:]
  assert f"process 1 (pid {pid}) was killed by SIGKILL" in out, out[-4000:]
  assert "the run failed: process 1 was killed by SIGKILL first" in out, out[-4000:]
  # The survivor left on its own, within the heartbeat timeout: its collective lost the peer's
  # connection, or the coordination service missed the dead task's heartbeats (and names it).
  assert "(stopped by the launcher)" not in out, out[-4000:]
  survivor = "".join(l for l in lines if l.startswith("[p0]"))
  assert any(m in survivor for m in ("Connection closed by peer", "stopped sending heartbeats")), survivor[
    -4000:
  ]
  assert elapsed < 6 * HEARTBEAT_S + 15, (elapsed, out[-4000:])
