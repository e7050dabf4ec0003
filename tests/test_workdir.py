"""What guards a run's workdir: the signal guard, the one-trainer lock, metrics.jsonl on resume.
(The trainer's own reaction to signals, damaged checkpoints and a changed model: test_checkpoint.)"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import test_train_utils as tu

from vdp_jax import checkpoint, train

# The main thread blocks SIGINT / SIGTERM and sleeps, as it would sit for minutes in an XLA compile
# or a blocking device call: a Python-level handler would only run after the sleep.
GUARDED_SLEEP = r"""
import signal, sys, time
from vdp_jax import checkpoint

with checkpoint.PreemptionGuard():
  signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
  print("ready", flush=True)
  time.sleep(120)
print("slept through", flush=True)
"""


def test_second_signal_exits_at_once_while_the_main_thread_is_busy():
  proc = subprocess.Popen(
    [sys.executable, "-c", GUARDED_SLEEP],
    cwd=tu.ROOT,
    env=tu.child_env("/nonexistent"),
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  assert proc.stdout.readline().strip() == "ready"
  proc.send_signal(signal.SIGINT)
  time.sleep(1.0)
  assert proc.poll() is None  # the first Ctrl-C only asks the loop to stop
  t0 = time.time()
  proc.send_signal(signal.SIGINT)
  out, err = proc.communicate(timeout=30)
  assert time.time() - t0 < 10
  assert proc.returncode == 130, (out, err)
  assert "received SIGINT: saving a checkpoint after this step" in err
  assert "second SIGINT: exiting now without saving" in err
  assert "Traceback" not in err and "slept through" not in out
  assert len(err.strip().splitlines()) <= 3, err


def test_guard_sets_the_flag_and_restores_the_handlers():
  previous = signal.getsignal(signal.SIGINT)
  with checkpoint.PreemptionGuard() as guard:
    assert not guard.requested and guard.name == ""
    os.kill(os.getpid(), signal.SIGTERM)
    deadline = time.time() + 10
    while not guard.requested and time.time() < deadline:
      time.sleep(0.01)
    assert guard.requested and guard.received == signal.SIGTERM and guard.name == "SIGTERM"
  assert signal.getsignal(signal.SIGINT) is previous


HOLD_LOCK = r"""
import sys
from vdp_jax import checkpoint

with checkpoint.WorkdirLock(sys.argv[1]):
  print("locked", flush=True)
  sys.stdin.readline()
"""


def test_a_held_workdir_refuses_a_second_trainer_naming_the_holder(tmp_path):
  holder = subprocess.Popen(
    [sys.executable, "-c", HOLD_LOCK, str(tmp_path)],
    cwd=tu.ROOT,
    env=tu.child_env("/nonexistent"),
    stdin=subprocess.PIPE,
    stdout=subprocess.PIPE,
    text=True,
  )
  try:
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(checkpoint.ResumeError) as err:
      checkpoint.WorkdirLock(tmp_path).acquire()
    message = str(err.value)
    assert f"is in use by pid {holder.pid} on host {socket.gethostname()}" in message
    assert f"kill -TERM {holder.pid}" in message and "another --workdir" in message
  finally:
    holder.communicate("\n", timeout=60)
  assert not (tmp_path / ".lock").exists()  # released on exit
  with checkpoint.WorkdirLock(tmp_path):
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()


def test_a_lock_left_by_a_dead_process_is_taken_over_with_a_warning(tmp_path, caplog):
  gone = subprocess.Popen([sys.executable, "-c", "pass"])
  gone.wait()  # its pid no longer exists
  stale = {"pid": gone.pid, "host": socket.gethostname(), "started": "earlier", "command": "vdp_jax.train"}
  (tmp_path / ".lock").write_text(json.dumps(stale))
  with caplog.at_level(logging.WARNING, logger="vdp_jax.checkpoint"):
    lock = checkpoint.WorkdirLock(tmp_path).acquire()
  try:
    assert f"took over the stale lock {tmp_path / '.lock'} of pid {gone.pid}" in caplog.text
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
  finally:
    lock.release()


def test_resume_drops_metrics_rows_after_the_resumed_step(tmp_path):
  path = tmp_path / "metrics.jsonl"
  rows = [{"step": k, "train/loss": 1.0 / k} for k in (1, 2, 3, 4)]
  path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"step": 5, "train/lo')  # cut by a kill
  writer = train.MetricWriter(str(tmp_path), resume_step=2)
  writer.scalars(3, {"train/loss": 0.5})
  writer.close()
  assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [1, 2, 3]
  fresh = train.MetricWriter(str(tmp_path), resume_step=0)  # a fresh start keeps no rows
  fresh.close()
  assert path.read_text() == ""


def test_config_changes_name_fields_old_to_new():
  saved = {"model": {"decoder": {"width": 32, "depth": 1}, "image_hw": [16, 16], "old": 1}}
  new = {"model": {"decoder": {"width": 64, "depth": 1}, "image_hw": (16, 16), "added": True}}
  changed, one_side = checkpoint.config_changes(saved, new)
  assert changed == ["model.decoder.width: 32 -> 64"]
  assert one_side == ["model.old: 1 -> (absent)", "model.added: (absent) -> True"]
