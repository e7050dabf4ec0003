"""Data-parallel training of every method through `vdp_jax.train` on 1 and 8 CPU devices.

Each device count runs in its own process (the fake device count is fixed when jax starts) and
trains the four methods on the micro config's data with one global batch of 8, with the default
``transfer_guard="disallow"``: no hidden host-device or device-device copy may happen. The
8-device runs stop after 2 steps and resume to 4, so a resumed sharded state is exercised too.
Every logged loss must be the one-device loss (up to the order of the batch mean's sum). Two
processes with two devices each are test_multi_process.py's.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import test_train_utils as tu

METHODS = ("volumedp", "bc", "diffusion_policy", "dit_block_policy")

CHILD = """
import importlib.util, json, os
import jax
from vdp_jax import train

assert jax.device_count() == {devices}, jax.devices()
spec = importlib.util.spec_from_file_location("micro", {config!r})
module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module)
out = {{}}
for method in {methods!r}:
  workdir = os.path.join({workdir!r}, method)
  config = module.get_config()
  with config.unlocked():
    config.model.method = method
    config.batch_size = 8
    config.total_steps = 4
    config.checkpoint.every = 2
    config.checkpoint.async_save = False
  for stop in ({stops}):  # a stop before total_steps, then a resume: the schedule stays the run's
    result = train.train(config, workdir, stop_at_step=stop)
    assert result["step"] == stop, result
  rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
  out[method] = {{row["step"]: row["train/loss"] for row in rows}}
print("LOSSES " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def micro(tmp_path_factory):
  base = tmp_path_factory.mktemp("multi_device")
  data = tu.write_dataset(str(base), num_episodes=4)
  return {"base": base, "config": tu.write_config(str(base), data), "cache": str(base / "jax_cache")}


def _job(micro, devices: int, stops: str):
  code = CHILD.format(
    devices=devices,
    config=micro["config"],
    methods=METHODS,
    workdir=str(micro["base"] / f"runs_{devices}"),
    stops=stops,
  )
  return code, tu.child_env(micro["cache"], devices=devices)


def _losses(proc) -> dict[str, dict[str, float]]:
  line = next(l for l in proc.stdout.splitlines() if l.startswith("LOSSES "))
  return json.loads(line[len("LOSSES ") :])


def test_every_method_trains_on_several_devices_with_the_one_device_losses(micro):
  # The reference and the 8-device run are independent processes: run at once.
  reference, sharded = tu.run_pythons([_job(micro, 1, "4,"), _job(micro, 8, "2, 4")], timeout=900)
  one_device, losses = _losses(reference), _losses(sharded)
  for method in METHODS:
    assert sorted(losses[method], key=int) == ["1", "2", "3", "4"], (method, losses[method])
    for step, loss in one_device[method].items():
      np.testing.assert_allclose(losses[method][step], loss, rtol=2e-5, err_msg=f"{method} step {step}")
