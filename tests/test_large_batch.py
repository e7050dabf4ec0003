"""Large batches: gradient accumulation inside the jitted step, learning-rate scaling with the
batch, and the loader's split of a global batch over processes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import test_train_utils as tu

from vdp_jax import presets, trainer
from vdp_jax import sharding as sharding_lib
from vdp_jax.data import loader as loader_lib
from vdp_jax.data import schema, transforms
from vdp_jax.models import make_policy


def _micro_train_config(method: str, batch: int) -> ml_collections.ConfigDict:
  c = presets.train_config("tiny")
  m = c.model
  m.method = method
  m.image_hw = (16, 16)
  m.backbone.channels, m.backbone.width = 8, 16
  m.volume.grid_shape = (4, 4, 4)
  m.volume.bounds = tu.MICRO_BOUNDS
  m.tokens.num_tokens, m.tokens.hidden, m.tokens.num_conv_layers = 4, 8, 1
  m.decoder.width, m.decoder.depth, m.decoder.num_heads = 32, 1, 2
  m.action_horizon = 4
  c.batch_size = batch
  c.total_steps = 10
  c.optim.warmup_steps = 0
  return c


def _batch(policy, size: int) -> dict[str, np.ndarray]:
  batch = policy.fake_batch(size)
  # Micro-batches with different numbers of valid action steps: the masked mean must be the whole
  # batch's, not the mean of the micro-batches' means.
  mask = np.ones((size, policy.config.action_horizon), np.float32)
  mask[0, 1:] = 0.0
  mask[2, 3:] = 0.0
  batch[schema.ACTION_PAD_MASK] = mask
  return batch


def _step(config, policy, batch):
  mesh = sharding_lib.make_mesh()
  tx, schedule = trainer.make_optimizer(config)
  state, shardings = trainer.init_train_state(policy, tx, mesh, jax.random.key(0), config)
  step = trainer.make_train_step(policy, tx, schedule, config, shardings, mesh)
  return step(state, sharding_lib.shard_batch(batch, mesh), jax.random.key(1))


def test_accumulated_step_equals_one_big_batch():
  # BC's objective draws no noise, so the two computations see exactly the same samples.
  one = _micro_train_config("bc", batch=4)
  four = one.copy_and_resolve_references()
  four.grad_accum = 4
  policy = make_policy(one.model)
  batch = _batch(policy, 4)
  state_one, metrics_one = _step(one, policy, batch)
  state_four, metrics_four = _step(four, policy, batch)
  for name in ("loss", "bc_loss", "aux_loss", "grad_norm"):
    np.testing.assert_allclose(float(metrics_four[name]), float(metrics_one[name]), rtol=1e-5, err_msg=name)
  # Adam's first update is about lr * sign(g), also for a gradient that is pure rounding noise (an
  # attention key's bias, which softmax ignores): single entries may differ by up to 2 lr, while
  # over all parameters the difference must be far below lr.
  pairs = list(
    zip(
      jax.tree_util.tree_flatten_with_path(state_four.params)[0],
      jax.tree_util.tree_flatten_with_path(state_one.params)[0],
    )
  )
  for (path, a), (_, b) in pairs:
    np.testing.assert_allclose(
      np.asarray(a), np.asarray(b), rtol=1e-5, atol=2 * one.optim.lr, err_msg=str(path)
    )
  diff = np.concatenate([np.ravel(np.asarray(a) - np.asarray(b)) for (_, a), (_, b) in pairs])
  assert float(np.sqrt(np.mean(np.square(diff, dtype=np.float64)))) < 1e-2 * one.optim.lr
  # The gradients themselves, entry by entry.
  params = policy.init(jax.random.key(0))
  jbatch = {k: jnp.asarray(v) for k, v in batch.items()}
  grads_one = jax.jit(lambda p: trainer.loss_and_grads(policy, p, jbatch, jax.random.key(1))[1])(params)
  grads_four = jax.jit(
    lambda p: trainer.accumulated_loss_and_grads(policy, p, jbatch, jax.random.key(1), 4)[1]
  )(params)
  scale = float(metrics_one["grad_norm"])
  assert scale > 0
  for (path, a), (_, b) in zip(
    jax.tree_util.tree_flatten_with_path(grads_four)[0], jax.tree_util.tree_flatten_with_path(grads_one)[0]
  ):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6 * scale, err_msg=str(path))


def test_accumulated_diffusion_loss_is_the_mean_of_its_micro_batches():
  """For a diffusion method micro-batch i draws its noise from fold_in(rng, i): the accumulated
  loss is the valid-step-weighted mean of those micro-batch losses (numpy float64 reference)."""
  config = _micro_train_config("volumedp", batch=4)
  policy = make_policy(config.model)
  params = policy.init(jax.random.key(0))
  batch = {k: jnp.asarray(v) for k, v in _batch(policy, 4).items()}
  rng = jax.random.key(3)
  (loss, metrics), _ = trainer.accumulated_loss_and_grads(policy, params, batch, rng, 2)
  mask = np.asarray(batch[schema.ACTION_PAD_MASK], np.float64)
  parts, weights, aux = [], [], []
  for i in range(2):
    rows = {k: v[i::2] for k, v in batch.items()}  # micro-batch i: rows i, i + 2
    _, m = policy.compute_loss(params, rows, jax.random.fold_in(rng, i))
    parts.append(float(m["diffusion_loss"]))
    weights.append(mask[i::2].sum())
    aux.append(float(m["aux_loss"]))
  expected = np.dot(parts, weights) / np.sum(weights)
  np.testing.assert_allclose(float(metrics["diffusion_loss"]), expected, rtol=1e-5)
  np.testing.assert_allclose(float(metrics["aux_loss"]), np.mean(aux), rtol=1e-5)
  aux_weight = config.model.tokens.aux_weight
  np.testing.assert_allclose(float(loss), expected + aux_weight * np.mean(aux), rtol=1e-5)


@pytest.mark.parametrize(
  "rule, batch, expected",
  [("none", 256, 1e-4), ("linear", 256, 4e-4), ("sqrt", 256, 2e-4), ("sqrt", 16, 5e-5)],
)
def test_learning_rate_scales_with_the_batch(rule, batch, expected):
  config = _micro_train_config("bc", batch=batch)
  config.optim.lr, config.optim.lr_reference_batch, config.optim.lr_scaling = 1e-4, 64, rule
  config.optim.warmup_steps = 2
  assert trainer.peak_lr(config) == pytest.approx(expected)
  assert float(trainer.make_schedule(config)(2)) == pytest.approx(expected, rel=1e-6)  # the end of warmup


def test_unknown_lr_scaling_is_refused():
  config = _micro_train_config("bc", batch=64)
  config.optim.lr_scaling = "cubic"
  with pytest.raises(ValueError, match="optim.lr_scaling"):
    trainer.peak_lr(config)


def test_processes_load_disjoint_rows_that_make_up_the_global_batch(tmp_path):
  data = tu.write_dataset(str(tmp_path), num_episodes=4)
  config = loader_lib.LoaderConfig(
    batch_size=8,
    sample=transforms.SampleConfig(cameras=("front",), obs_horizon=2, action_horizon=4),
    num_workers=0,
    augment=False,
  )
  whole = loader_lib.Loader(data, config, process_index=0, process_count=1)
  parts = [loader_lib.Loader(data, config, process_index=p, process_count=2) for p in range(2)]
  assert [p.local_rows for p in parts] == [(0, 4), (4, 8)]
  streams = [p._local_specs() for p in parts]  # pylint: disable=protected-access
  for batch_number, rows in zip(range(6), whole._global_specs()):  # pylint: disable=protected-access
    local = [next(s) for s in streams]
    assert local[0].shape == local[1].shape == (4, 5)
    np.testing.assert_array_equal(np.concatenate(local), rows)  # together: the global batch, in order
    examples = {tuple(r[:3]) for r in rows}  # (dataset, episode, step)
    assert len(examples) == len(rows), f"batch {batch_number} holds an example twice: {rows}"
