"""vdp_jax.checkpoint and the trainer's faults: retention, SIGKILL during a save, SIGTERM, Ctrl-C, a
damaged latest checkpoint, a changed model, a held workdir. (Guard and lock units: test_workdir.)"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import pytest
import test_train_utils as tu

from vdp_jax import checkpoint

# Runs `python -m vdp_jax.train` with two test hooks installed from outside the package:
# VDP_TEST_HANG_STEP makes orbax's final rename of that step hang (after every file of the step
# was written into its temporary directory), so the parent can SIGKILL the run mid-save;
# VDP_TEST_SLOW_STEPS slows each step's host work so the parent can SIGTERM a running loop.
WRAPPER = r"""
import os, sys, time
from orbax.checkpoint._src.path import atomicity
from vdp_jax import train, trainer

hang = os.environ.get("VDP_TEST_HANG_STEP")
marker = os.environ["VDP_TEST_MARKER"]
original_finalize = atomicity.AtomicRenameTemporaryPath.finalize

async def finalize(self, *args, **kwargs):
  if self.get_final().name == hang:
    open(marker, "w").close()
    time.sleep(600)
  return await original_finalize(self, *args, **kwargs)

atomicity.AtomicRenameTemporaryPath.finalize = finalize
if os.environ.get("VDP_TEST_SLOW_STEPS"):
  original_check = trainer.check_finite

  def slow_check(*args, **kwargs):
    open(marker, "a").close()
    time.sleep(float(os.environ["VDP_TEST_SLOW_STEPS"]))
    return original_check(*args, **kwargs)

  trainer.check_finite = slow_check
from absl import app
train._define_flags()
app.run(train.main, argv=["vdp_jax.train"] + sys.argv[1:])
"""


@pytest.fixture(scope="session")
def micro(tmp_path_factory):
  base = tmp_path_factory.getbasetemp()
  data = tu.write_dataset(str(base))
  return {"data": data, "config": tu.write_config(str(base), data), "cache": str(base / "jax_cache")}


def _start(micro, workdir, marker, *overrides, **hooks):
  env = tu.child_env(micro["cache"])
  env["VDP_TEST_MARKER"] = str(marker)
  env.update({k: str(v) for k, v in hooks.items()})
  return subprocess.Popen(
    [sys.executable, "-c", WRAPPER, f"--config={micro['config']}", f"--workdir={workdir}", *overrides],
    cwd=tu.ROOT,
    env=env,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )


def _wait_for(path, proc, timeout=240):
  deadline = time.time() + timeout
  while not os.path.exists(path):
    if proc.poll() is not None:
      out, err = proc.communicate()
      raise AssertionError(
        f"child exited (rc {proc.returncode}) before {path}:\n{out[-2000:]}\n{err[-4000:]}"
      )
    if time.time() > deadline:
      proc.kill()
      raise AssertionError(f"timed out waiting for {path}")
    time.sleep(0.05)


def _state(workdir, step):
  return ocp.StandardCheckpointer().restore(os.path.join(workdir, "checkpoints", str(step), "state"))


def _rows(workdir):
  return [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"), encoding="utf-8")]


def _train(micro, workdir, *overrides):
  return subprocess.run(
    tu.train_command(micro["config"], str(workdir), *overrides),
    cwd=tu.ROOT,
    env=tu.child_env(micro["cache"]),
    capture_output=True,
    check=False,
    text=True,
    timeout=300,
  )


def test_sigkill_during_a_save_then_sigterm_then_resume(micro, tmp_path):
  """A preempted life: killed mid-save at step 4, resumed and stopped by SIGTERM, resumed again."""
  run = tmp_path / "run"
  proc = _start(micro, run, tmp_path / "hung", VDP_TEST_HANG_STEP=4)
  _wait_for(tmp_path / "hung", proc)
  os.kill(proc.pid, signal.SIGKILL)
  proc.communicate()
  assert proc.returncode == -signal.SIGKILL
  entries = os.listdir(run / "checkpoints")
  assert "2" in entries and "4" not in entries  # step 4 was written but never committed
  assert any(".orbax-checkpoint-tmp" in e for e in entries), entries
  assert [r["step"] for r in _rows(run)] == [1, 2, 3, 4]  # 3 and 4 were logged, never checkpointed

  # Resume: from step 2, not from the half-saved 4; SIGTERM during step 3 saves 3 and exits 0.
  marker = tmp_path / "running"
  proc = _start(micro, run, marker, VDP_TEST_SLOW_STEPS=1.5)
  _wait_for(marker, proc)
  proc.send_signal(signal.SIGTERM)
  out, err = proc.communicate(timeout=240)
  assert proc.returncode == 0, err[-4000:]
  assert "resumed from" in err and "at step 2" in err
  assert "stopped at step 3 of 4 (SIGTERM): checkpoint" in err and "Traceback" not in err
  final = json.loads(out.strip().splitlines()[-1])
  assert final["stopped"] == f"signal {int(signal.SIGTERM)}" and final["step"] == 3, final
  entries = sorted(os.listdir(run / "checkpoints"))
  assert entries == ["2", "3"], entries  # the stale temporary directory was removed
  assert int(_state(run, 3)["step"]) == 3
  rows = _rows(run)
  assert [r["step"] for r in rows] == [1, 2, 3]  # the SIGKILLed run's rows of 3 and 4 were dropped
  assert final["train/loss"] == rows[-1]["train/loss"]

  resumed = _train(micro, run)
  assert resumed.returncode == 0, resumed.stderr[-4000:]
  assert "at step 3" in resumed.stderr
  assert json.loads(resumed.stdout.strip().splitlines()[-1])["step"] == 4
  assert [r["step"] for r in _rows(run)] == [1, 2, 3, 4]
  state = _state(run, 4)
  assert int(state["step"]) == 4
  assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state["params"]))


def test_ctrl_c_saves_the_stop_step_and_a_second_ctrl_c_exits_at_once(micro, tmp_path):
  """Ctrl-C stops after the step with its checkpoint (status 130, no traceback); pressed twice it
  exits at once; resuming ends where an uninterrupted run ends, with each step logged once."""
  run = tmp_path / "run"
  # Ctrl-C while step 0's metrics are read: step 1 is running and completes, so the run stops at 2.
  # Logging every 4 steps, step 2 is logged all the same and the final line carries its metrics.
  proc = _start(micro, run, tmp_path / "first", "--config.log_every=4", VDP_TEST_SLOW_STEPS=1.5)
  _wait_for(tmp_path / "first", proc)
  proc.send_signal(signal.SIGINT)
  out, err = proc.communicate(timeout=240)
  assert proc.returncode == 130, err[-4000:]
  assert "Traceback" not in err and "Event loop is closed" not in err
  final = json.loads(out.strip().splitlines()[-1])
  assert final["stopped"] == f"signal {int(signal.SIGINT)}" and final["step"] == 2, final
  assert f"stopped at step 2 of 4 (SIGINT): checkpoint {run / 'checkpoints' / '2'}" in err
  assert sorted(os.listdir(run / "checkpoints")) == ["2"] and int(_state(run, 2)["step"]) == 2
  rows = _rows(run)
  assert [r["step"] for r in rows] == [2] and final["train/loss"] == rows[0]["train/loss"]

  proc = _start(micro, run, tmp_path / "second", VDP_TEST_SLOW_STEPS=5)
  _wait_for(tmp_path / "second", proc)
  proc.send_signal(signal.SIGINT)
  time.sleep(0.5)
  t0 = time.time()
  proc.send_signal(signal.SIGINT)
  out, err = proc.communicate(timeout=60)
  assert time.time() - t0 < 4, "a second Ctrl-C waits for the step"  # the step sleeps 5 s
  assert proc.returncode == 130 and "second SIGINT: exiting now without saving" in err, err[-4000:]
  assert "Traceback" not in err
  assert sorted(os.listdir(run / "checkpoints")) == ["2"]

  resumed = _train(micro, run)
  assert resumed.returncode == 0 and "at step 2" in resumed.stderr, resumed.stderr[-4000:]
  whole = _train(micro, tmp_path / "whole")
  assert whole.returncode == 0, whole.stderr[-4000:]
  assert [r["step"] for r in _rows(run)] == [2, 3, 4]
  assert [r["train/loss"] for r in _rows(run)[1:]] == [r["train/loss"] for r in _rows(tmp_path / "whole")[2:]]
  for a, b in zip(jax.tree.leaves(_state(run, 4)), jax.tree.leaves(_state(tmp_path / "whole", 4))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_damaged_latest_checkpoint_falls_back_and_a_changed_model_or_a_held_workdir_exit_2(micro, tmp_path):
  """A truncated latest checkpoint is set aside and the previous one resumed (retraining to the same
  state); a changed config.model exits 2 naming the fields; so does a workdir another run holds."""
  run = str(tmp_path / "run")
  proc = tu.run_python(
    f"""
    import importlib.util, logging, os
    import jax, numpy as np
    import orbax.checkpoint as ocp
    from vdp_jax import train

    logging.basicConfig(level=logging.INFO)
    spec = importlib.util.spec_from_file_location("micro", {micro["config"]!r})
    module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module)
    config = module.get_config()
    run = {run!r}
    assert train.train(config, run)["step"] == 4
    state_dir = os.path.join(run, "checkpoints", "4", "state")
    before = ocp.StandardCheckpointer().restore(state_dir)
    for root, _, files in os.walk(state_dir):  # a half-copied checkpoint
      for name in files:
        path = os.path.join(root, name)
        os.truncate(path, os.path.getsize(path) // 2)
    assert train.train(config, run)["step"] == 4
    after = ocp.StandardCheckpointer().restore(state_dir)
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    print(sorted(os.listdir(os.path.join(run, "corrupt_checkpoints"))))
    """,
    tu.child_env(micro["cache"]),
  )
  assert proc.stdout.strip().splitlines()[-1] == "['4']"
  lines = [line for line in proc.stderr.splitlines() if "cannot be restored" in line]
  assert len(lines) == 1 and "checkpoint step 4 cannot be restored (" in lines[0], proc.stderr[-4000:]
  assert f"moved to {os.path.join(run, 'corrupt_checkpoints', '4')}; resuming from step 2 instead" in lines[0]
  assert [r["step"] for r in _rows(run)] == [1, 2, 3, 4]

  changed = _train(micro, run, "--config.model.decoder.width=64", "--config.model.tokens.num_tokens=2")
  assert changed.returncode == 2, changed.stderr[-4000:]
  assert "was trained with a different model" in changed.stderr
  assert "model.decoder.width: 32 -> 64; model.tokens.num_tokens: 4 -> 2" in changed.stderr
  assert "partial_restore" not in changed.stderr and "Traceback" not in changed.stderr

  with checkpoint.WorkdirLock(run):
    held = _train(micro, run)
  assert held.returncode == 2 and f"is in use by pid {os.getpid()}" in held.stderr, held.stderr[-4000:]
  assert "Traceback" not in held.stderr


def _tiny_config():
  c = ml_collections.ConfigDict({"name": "unit", "model": {"width": 3}})
  c.lock()
  return c


def test_keeps_last_n_and_best(tmp_path):
  ckpt = checkpoint.Checkpointer(
    tmp_path / "ckpt",
    every=1,
    keep=2,
    keep_best=1,
    best_metric="train/loss",
    best_mode="min",
    async_save=True,
  )
  losses = {1: 0.9, 2: 0.1, 3: 0.5, 4: 0.7, 5: 0.6, 6: 0.8}
  for step, loss in losses.items():
    state = {"w": jnp.full((3,), float(step)), "step": jnp.asarray(step)}
    assert ckpt.save(
      step, state, _tiny_config(), {"action": {"min": [0.0], "max": [1.0]}}, {"train/loss": loss}
    )
  assert not ckpt.save(6, {"w": jnp.zeros(3), "step": jnp.asarray(6)}, _tiny_config(), None)  # exists
  ckpt.wait()
  assert ckpt.all_steps() == [2, 5, 6]  # the best (lowest loss) plus the last two
  abstract = {"w": jax.ShapeDtypeStruct((3,), jnp.float32), "step": jax.ShapeDtypeStruct((), jnp.int32)}
  state, config, stats = ckpt.restore(abstract, 2)
  np.testing.assert_array_equal(state["w"], np.full(3, 2.0))
  assert config["model"]["width"] == 3 and stats["action"]["max"] == [1.0]
  ckpt.close()

  best_max = checkpoint.Checkpointer(
    tmp_path / "max", every=1, keep=1, keep_best=1, best_metric="eval/sr", best_mode="max", async_save=False
  )
  for step, rate in {1: 0.2, 2: 0.9, 3: 0.1}.items():
    best_max.save(step, {"w": jnp.zeros(1)}, _tiny_config(), None, {"eval/sr": rate})
  assert best_max.all_steps() == [2, 3]
  best_max.close()


def test_maybe_save_period_and_bad_arguments(tmp_path):
  ckpt = checkpoint.Checkpointer(tmp_path / "c", every=3, keep=5, keep_best=0, async_save=False)
  saved = [s for s in range(1, 8) if ckpt.maybe_save(s, {"w": jnp.zeros(1)}, _tiny_config(), None)]
  assert saved == [3, 6]
  ckpt.close()
  with pytest.raises(ValueError, match="best_mode"):
    checkpoint.Checkpointer(tmp_path / "d", best_mode="lowest")
  with pytest.raises(ValueError, match="every >= 1"):
    checkpoint.Checkpointer(tmp_path / "e", every=0)
  with pytest.raises(FileNotFoundError, match="does not exist"):
    checkpoint.read_config(tmp_path / "empty")
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match="no checkpoint in"):
    checkpoint.read_config(tmp_path / "empty")


def test_load_policy_restores_parameters_only_and_names_bad_directories(tmp_path):
  """load_policy reads the EMA parameters (or the raw ones), the config and the statistics, and
  never the optimiser state; a directory without a finished checkpoint says what it holds."""
  import policy_reference

  from vdp_jax import presets
  from vdp_jax.models import make_policy

  config = presets.train_config("tiny")
  policy = make_policy(config.model)
  params = policy_reference.params_for(policy)
  ema = jax.tree.map(lambda x: x + 1.0, params)
  # The optimiser state has a structure load_policy cannot build (no optimiser is made).
  state = {"step": jnp.int32(7), "params": params, "opt_state": {"unknown_moments": params}, "ema_params": ema}
  stats = {"action": {"min": [-1.0] * 7, "max": [1.0] * 7}, "state": {"min": [0.0] * 8, "max": [1.0] * 8}}
  ckpt = checkpoint.Checkpointer(tmp_path / "run" / "checkpoints", keep_best=0, async_save=False)
  ckpt.save(7, state, config, stats)
  ckpt.close()

  loaded, got, saved_config = checkpoint.load_policy(tmp_path / "run" / "checkpoints")
  assert loaded.method.name == "volumedp" and loaded.norm_stats == stats
  assert json.loads(saved_config.model.to_json()) == json.loads(config.model.to_json())  # tuples come back as lists
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ema)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  _, raw, _ = checkpoint.load_policy(tmp_path / "run" / "checkpoints" / "7", use_ema=False)  # one step's dir
  for a, b in zip(jax.tree.leaves(raw), jax.tree.leaves(params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

  # The exported serving checkpoint holds the EMA parameters alone and loads the same way.
  exported = checkpoint.export_policy(tmp_path / "run" / "checkpoints", tmp_path / "export")
  assert exported == tmp_path / "export" / "7"
  with ocp.PyTreeCheckpointer() as reader:
    assert set(reader.metadata(exported / "state").item_metadata.tree) == {"ema_params"}
  size = lambda d: sum(f.stat().st_size for f in pathlib.Path(d).rglob("*") if f.is_file())  # noqa: E731
  assert size(exported) < 0.4 * size(tmp_path / "run" / "checkpoints" / "7")
  again, got_exported, exported_config = checkpoint.load_policy(tmp_path / "export", step=7)
  assert again.norm_stats == stats and exported_config.to_dict() == saved_config.to_dict()
  for a, b in zip(jax.tree.leaves(got_exported), jax.tree.leaves(ema)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert checkpoint.read_config(tmp_path / "export")[2] == 7

  with pytest.raises(FileNotFoundError, match="does not exist"):
    checkpoint.load_policy(tmp_path / "nowhere")
  with pytest.raises(FileNotFoundError, match=r"no checkpoint in .*found \['checkpoints'\]"):
    checkpoint.load_policy(tmp_path / "run")  # the workdir, not its checkpoints/
  half = tmp_path / "half"
  (half / "3.orbax-checkpoint-tmp-1766100000").mkdir(parents=True)
  with pytest.raises(FileNotFoundError, match="only unfinished saves"):
    checkpoint.load_policy(half)
  with pytest.raises(FileNotFoundError, match=r"no checkpoint of step 9 .*\[7\]"):
    checkpoint.load_policy(tmp_path / "run" / "checkpoints", step=9)


def test_resume_check_allows_another_implementation_of_the_same_model(caplog):
  """The sampler, remat, pooling and conv3d choices compute the same model: a resume may switch
  them; a real model change beside them is refused naming that field alone."""
  import logging

  from vdp_jax import presets, train

  saved = presets.train_config("tiny")
  now = presets.train_config("tiny")
  now.model.volume.sampler, now.model.tokens.pooling, now.model.volume.remat = "pallas", "pallas", True
  now.model.tokens.conv3d = "stacked2d"
  with caplog.at_level(logging.INFO, logger="vdp_jax.train"):
    train.check_same_model(ml_collections.ConfigDict(saved.to_dict()), now, "run/checkpoints/4")
  switched = [r.getMessage() for r in caplog.records if "another implementation" in r.getMessage()]
  assert len(switched) == 4 and any("model.tokens.pooling: 'xla' -> 'pallas'" in m for m in switched)
  assert any("model.tokens.conv3d: 'xla' -> 'stacked2d'" in m for m in switched)
  now.model.decoder.width = 32
  with pytest.raises(checkpoint.ResumeError, match=r"fields \(saved -> now\): model.decoder.width: 64 -> 32\. "):
    train.check_same_model(ml_collections.ConfigDict(saved.to_dict()), now, "run/checkpoints/4")
