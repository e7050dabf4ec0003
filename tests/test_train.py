"""vdp_jax.train on a micro config: exact resume and logging; the update step's NaN guard, schedule,
EMA and optimiser. (The command line is exercised by test_train_sweep and test_checkpoint.)"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import test_train_utils as tu


@pytest.fixture(scope="session")
def micro(tmp_path_factory):
  base = tmp_path_factory.getbasetemp()
  data = tu.write_dataset(str(base))
  return {"data": data, "config": tu.write_config(str(base), data), "cache": str(base / "jax_cache")}


def test_two_steps_then_resume_to_four_equals_four_in_one_go_and_serves(micro, tmp_path):
  # One child runs all three trainings so the compiled step is reused (persistent cache).
  proc = tu.run_python(
    f"""
    import importlib.util, json, os
    import jax, numpy as np
    import orbax.checkpoint as ocp
    from vdp_jax import train

    spec = importlib.util.spec_from_file_location("micro", {micro["config"]!r})
    module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module)
    config = module.get_config()
    split, whole = {str(tmp_path / "split")!r}, {str(tmp_path / "whole")!r}
    first = train.train(config, split, stop_at_step=2)
    assert first["step"] == 2, first
    assert sorted(os.listdir(os.path.join(split, "checkpoints"))) == ["2"], os.listdir(os.path.join(split, "checkpoints"))
    resumed = train.train(config, split)
    once = train.train(config, whole)
    assert resumed["step"] == once["step"] == 4, (resumed, once)

    def load(workdir):
      return ocp.StandardCheckpointer().restore(os.path.join(workdir, "checkpoints", "4", "state"))

    a, b = load(split), load(whole)
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b) > 10
    for x, y in zip(leaves_a, leaves_b):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Training moved the parameters (the comparison is not of two untouched inits).
    init = jax.tree.leaves(ocp.StandardCheckpointer().restore(os.path.join(split, "checkpoints", "2", "state"))["params"])
    assert any(not np.array_equal(np.asarray(p), np.asarray(q)) for p, q in zip(init, jax.tree.leaves(a["params"])))
    # The checkpoint serves on its own: moved away from the workdir and the config file.
    from vdp_jax import checkpoint
    from vdp_jax.data import rlds, transforms
    moved = {str(tmp_path / "moved")!r}
    os.rename(os.path.join(whole, "checkpoints"), moved)
    policy, params, loaded = checkpoint.load_policy(moved)
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(b["ema_params"])):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert tuple(loaded.model.image_hw) == (16, 16) and loaded.total_steps == 4
    stats = transforms.compute_norm_stats(rlds.RLDSDataset(config.data.paths[0]), config.data.norm_stats_cache)
    assert policy.norm_stats["action"] == stats["action"] and policy.norm_stats["state"] == stats["state"]
    lines = [json.loads(l) for l in open(os.path.join(split, "metrics.jsonl"))]
    print(json.dumps({{"steps": [l["step"] for l in lines], "keys": sorted(lines[-1])}}))
    """,
    tu.child_env(micro["cache"]),
  )
  report = json.loads(proc.stdout.strip().splitlines()[-1])
  assert report["steps"] == [1, 2, 3, 4]  # the resumed run logs steps 3, 4 after 1, 2
  for key in (
    "train/loss",
    "train/lr",
    "train/grad_norm",
    "train/aux_loss",
    "perf/samples_per_s",
    "perf/step_time_s",
  ):
    assert key in report["keys"]
  events = os.listdir(tmp_path / "split" / "tb")
  assert any(name.startswith("events.out.tfevents") for name in events), events


class _LinearPolicy:
  """A policy stand-in with the trainer's interface: loss = mean((x @ w - y)^2)."""

  def init(self, rng):
    return {"w": jax.random.normal(rng, (3, 2)), "b": jnp.zeros((2,))}

  def compute_loss(self, params, batch, rng):
    del rng
    err = batch["x"] @ params["w"] + params["b"] - batch["y"]
    loss = jnp.mean(err**2)
    return loss, {"diffusion_loss": loss, "aux_loss": jnp.zeros(())}


def _toy_config():
  from vdp_jax import presets

  c = presets.train_config("tiny")
  c.total_steps = 10
  c.optim.warmup_steps = 0
  c.optim.lr = 0.1
  return c


def test_nan_step_leaves_state_unchanged_and_raises_with_step_and_batch(tmp_path):
  from vdp_jax import sharding, trainer

  policy, config = _LinearPolicy(), _toy_config()
  tx, schedule = trainer.make_optimizer(config)
  mesh = sharding.make_mesh(jax.devices()[:1])
  state, shardings = trainer.init_train_state(policy, tx, mesh, jax.random.key(0), config)
  step = trainer.make_train_step(policy, tx, schedule, config, shardings, mesh)
  rng = jax.random.key(1)
  good = {"x": jnp.ones((4, 3)), "y": jnp.zeros((4, 2))}
  state, metrics = step(state, good, rng)
  assert float(metrics["finite"]) == 1.0 and int(state.step) == 1
  before = jax.device_get(state)
  bad = {"x": jnp.ones((4, 3)).at[2, 1].set(jnp.nan), "y": jnp.zeros((4, 2))}
  state, metrics = step(state, bad, rng)
  host = {k: float(v) for k, v in jax.device_get(metrics).items()}
  assert host["finite"] == 0.0 and np.isnan(host["loss"])
  after = jax.device_get(state)
  for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
    np.testing.assert_array_equal(x, y)  # the poisoned update was not applied
  dump = str(tmp_path / "bad.npz")
  with pytest.raises(trainer.NonFiniteLossError) as err:
    trainer.check_finite(host, 1, bad, batch_number=1, dump_path=dump)
  message = str(err.value)
  assert "non-finite training step 1" in message and "batch number 1" in message
  assert "x: (4, 3) float32" in message and "non-finite 1" in message
  np.testing.assert_array_equal(np.load(dump)["x"], np.asarray(bad["x"]))
  trainer.check_finite({**host, "finite": 1.0}, 1, good, batch_number=1)  # finite: no error


def test_schedule_warmup_cosine_and_ema_decay():
  from vdp_jax import trainer

  c = _toy_config()
  c.optim.warmup_steps = 4
  c.optim.lr = 1.0
  c.optim.end_lr_ratio = 0.1
  schedule = trainer.make_schedule(c)
  np.testing.assert_allclose([float(schedule(k)) for k in (0, 2, 4)], [0.0, 0.5, 1.0], atol=1e-6)
  # Cosine from 1 at step 4 to 0.1 at step 10: halfway (step 7) is 0.1 + 0.9 * 0.5.
  np.testing.assert_allclose(float(schedule(7)), 0.55, atol=1e-6)
  np.testing.assert_allclose(float(schedule(10)), 0.1, atol=1e-6)
  decay = [float(trainer.ema_decay(k, 0.75, 0.9999)) for k in (0, 1, 15, 10**9)]
  np.testing.assert_allclose(decay, [0.0, 1 - 2**-0.75, 1 - 16**-0.75, 0.9999], rtol=1e-6)


def test_adamw_skips_weight_decay_on_vectors_and_clips():
  from vdp_jax import trainer

  c = _toy_config()
  c.optim.lr = 1.0
  c.optim.weight_decay = 0.5
  c.optim.grad_clip = 1.0
  tx, _ = trainer.make_optimizer(c)
  params = {"w": jnp.ones((2, 2)), "b": jnp.ones((2,))}
  zero = jax.tree.map(jnp.zeros_like, params)
  updates, _ = tx.update(zero, tx.init(params), params)
  # Zero gradient: only decoupled weight decay moves w (by -lr * wd * w at lr(0) = 1), never b.
  np.testing.assert_allclose(updates["w"], -0.5 * np.ones((2, 2)), rtol=1e-6)
  np.testing.assert_array_equal(updates["b"], np.zeros(2))
  big = {"w": jnp.full((2, 2), 100.0), "b": jnp.full((2,), 100.0)}
  clip = optax.clip_by_global_norm(1.0)
  clipped, _ = clip.update(big, clip.init(big))
  np.testing.assert_allclose(float(optax.tree.norm(clipped)), 1.0, rtol=1e-6)


def test_best_metric_must_be_one_the_run_logs(micro):
  import importlib.util

  from vdp_jax import train

  spec = importlib.util.spec_from_file_location("micro", micro["config"])
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  config = module.get_config()
  train.validate_config(config)  # train/loss
  config.unlock()
  config.checkpoint.best_metric = "train/los"
  with pytest.raises(ValueError) as err:
    train.validate_config(config)
  message = str(err.value)
  assert message.startswith("config.checkpoint.best_metric: 'train/los' is not a metric this run logs")
  for name in ("train/loss", "train/diffusion_loss", "train/aux_loss", "perf/samples_per_s"):
    assert name in message
  assert "bc_loss" not in message  # a diffusion method
  assert "or eval/<eval.task>/success_rate etc. with eval.every > 0" in message
  config.eval.task = "poke_cube"  # evaluation configured but switched off (eval.every = 0): a warning
  config.checkpoint.best_metric = "eval/poke_cube/success_rate"
  train.validate_config(config)
  config.checkpoint.keep_best = 0  # no best checkpoint kept: the name is not used
  train.validate_config(config)
  config.checkpoint.keep_best = 1
  config.model.method = "bc"
  config.eval.every = 10
  train.validate_config(config)
  config.checkpoint.best_metric = "eval/poke_cube/succes_rate"
  with pytest.raises(ValueError, match="one of .*eval/poke_cube/success_rate"):
    train.validate_config(config)
  names = train.logged_metrics(config)
  assert "train/bc_loss" in names and "train/diffusion_loss" not in names


def test_init_from_loads_the_source_ema_weights_reinitialises_the_new_head_and_keeps_its_own_stats(
  micro, tmp_path
):
  """Fine-tuning: a VolumeDP run's EMA weights start a DiT-Block Policy run on other data (the
  decoder and text token are shared, the image-token encoder is new); a changed decoder width is
  refused by name. Workdirs are epath and pathlib paths, not str."""
  other = tu.write_dataset(str(tmp_path), num_episodes=5, num_steps=12)
  proc = tu.run_python(
    f"""
    import importlib.util, json, logging, pathlib
    import jax, numpy as np
    from etils import epath
    from vdp_jax import checkpoint, train
    from vdp_jax.data import rlds, transforms

    lines = []
    handler = logging.Handler(); handler.emit = lambda record: lines.append(record.getMessage())
    logging.getLogger("vdp_jax").addHandler(handler)
    spec = importlib.util.spec_from_file_location("micro", {micro["config"]!r})
    module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module)
    source = epath.Path({str(tmp_path / "source")!r})
    config = module.get_config()
    assert train.train(config, source, stop_at_step=2)["step"] == 2
    _, source_ema, _ = checkpoint.load_policy(source / "checkpoints")

    tuned = pathlib.Path({str(tmp_path / "tuned")!r})
    config = module.get_config()
    with config.unlocked():
      config.model.method = "dit_block_policy"
      config.init_from = f"{{source}}@2"
      config.optim.lr = 0.0  # the step leaves the loaded weights as they are
      config.data.paths = ({other!r},)
      config.data.norm_stats_cache = {str(tmp_path / "stats")!r}
    assert train.train(config, tuned, stop_at_step=1)["step"] == 1
    _, tuned_ema, saved = checkpoint.load_policy(tuned / "checkpoints")
    src = {{jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(source_ema)[0]}}
    same, fresh = [], []
    for k, v in jax.tree_util.tree_flatten_with_path(tuned_ema)[0]:
      name = jax.tree_util.keystr(k)
      (same if name in src and np.array_equal(np.asarray(src[name]), np.asarray(v)) else fresh).append(name)
    _, norm_stats, _ = checkpoint.read_config(tuned / "checkpoints")
    own = transforms.compute_norm_stats(rlds.RLDSDataset({other!r}), {str(tmp_path / "stats")!r})
    _, source_stats, _ = checkpoint.read_config(source / "checkpoints")

    wide = module.get_config()
    with wide.unlocked():
      wide.model.decoder.width = 64
      wide.init_from = str(source)
    try:
      train.train(wide, epath.Path({str(tmp_path / "wide")!r}), stop_at_step=1)
      refused = ""
    except checkpoint.InitFromError as err:
      refused = str(err)
    print(json.dumps({{
      "same": same, "fresh": fresh, "log": [l for l in lines if l.startswith("init_from")],
      "own_stats": norm_stats["action"] == own["action"], "source_stats": norm_stats["action"] == source_stats["action"],
      "refused": refused, "method": saved.model.method,
    }}))
    """,
    tu.child_env(micro["cache"]),
    timeout=900,
  )
  report = json.loads(proc.stdout.strip().splitlines()[-1])
  assert report["method"] == "dit_block_policy"
  assert any(name.startswith("['decoder']") for name in report["same"]), report
  assert any(name.startswith("['text_token']") for name in report["same"]), report
  assert any(name.startswith("['image_encoders_0']") for name in report["fresh"]), report
  log = report["log"][0]
  assert "(EMA weights)" in log and f"{len(report['fresh'])} re-initialised" in log, log
  for name in report["fresh"]:  # every parameter not taken from the source is listed, as new
    assert f"re-initialised: {name} (absent -> " in log, (name, log)
  assert report["own_stats"] and not report["source_stats"], report
  assert (
    "config.init_from: parameter" in report["refused"] and "decoder.width: 32 -> 64" in report["refused"]
  ), report
