"""vdp_jax.sharding: 8 fake CPU devices give the same loss and gradients as one, FSDP included."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
import test_train_utils as tu
from jax.sharding import PartitionSpec

from vdp_jax import sharding


@pytest.fixture(scope="session")
def micro(tmp_path_factory):
  base = tmp_path_factory.getbasetemp()
  data = tu.write_dataset(str(base))
  return {"data": data, "config": tu.write_config(str(base), data), "cache": str(base / "jax_cache")}


def test_fsdp_spec_picks_the_largest_divisible_dimension():
  assert sharding.fsdp_spec((64, 128), 8, min_size=16) == PartitionSpec(None, "data")
  assert sharding.fsdp_spec((48, 30), 8, min_size=16) == PartitionSpec("data", None)  # 30 % 8 != 0
  assert sharding.fsdp_spec((7, 9), 8, min_size=16) == PartitionSpec()  # nothing divisible
  assert sharding.fsdp_spec((64,), 8, min_size=1000) == PartitionSpec()  # too small to shard
  assert sharding.fsdp_spec((64, 64), 1, min_size=1) == PartitionSpec()  # one device


def test_shard_batch_rejects_indivisible_batch():
  mesh = sharding.make_mesh(jax.devices()[:1])
  out = sharding.shard_batch({"x": np.zeros((3, 2))}, mesh)
  assert out["x"].shape == (3, 2) and out["x"].sharding.spec == PartitionSpec("data", None)

  class TwoDeviceMesh:  # the size check runs before any device is touched
    def __init__(self):
      self.shape = {"data": 2}

  with pytest.raises(ValueError, match=r"batch\['x'\] has a global batch of 3 rows, not divisible by the 2"):
    sharding.shard_batch({"x": np.zeros((3, 2))}, TwoDeviceMesh())


def test_eight_devices_match_one_device(micro):
  proc = tu.run_python(
    f"""
    import importlib.util, json
    import jax, jax.numpy as jnp, numpy as np
    from vdp_jax import sharding, trainer
    from vdp_jax.models import make_policy
    assert jax.device_count() == 8, jax.devices()

    spec = importlib.util.spec_from_file_location("micro", {micro["config"]!r})
    module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module)
    config = module.get_config()
    policy = make_policy(config.model)
    batch = policy.fake_batch(8, seed=3)  # one global batch of 8, one row per device
    rng = jax.random.key(7)
    mesh1 = sharding.make_mesh(jax.devices()[:1])
    mesh8 = sharding.make_mesh()
    params1, _ = sharding.create_sharded(policy.init, mesh1, jax.random.key(0))
    params8 = jax.device_put(params1, sharding.replicated(mesh8))

    def loss_grads(mesh, params):
      fn = jax.jit(lambda p, b, r: trainer.loss_and_grads(policy, p, b, r), out_shardings=sharding.replicated(mesh))
      b = sharding.shard_batch(batch, mesh)
      if mesh is mesh8:
        assert b["images"].sharding.spec[0] == "data" and len(b["images"].addressable_shards) == 8
        assert b["images"].addressable_shards[0].data.shape[0] == 1
      return jax.device_get(fn(params, b, rng))

    (loss1, m1), g1 = loss_grads(mesh1, params1)
    (loss8, m8), g8 = loss_grads(mesh8, params8)
    np.testing.assert_allclose(loss8, loss1, rtol=1e-5)
    for k in m1:
      np.testing.assert_allclose(m8[k], m1[k], rtol=1e-5, atol=1e-7)
    worst = 0.0
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g8)):
      np.testing.assert_allclose(b, a, rtol=2e-4, atol=1e-6)
      worst = max(worst, float(np.max(np.abs(a - b))))
    gnorm = float(np.sqrt(sum(np.sum(np.square(a)) for a in jax.tree.leaves(g1))))
    assert gnorm > 1e-3  # gradients are not trivially zero

    # FSDP on 8 devices: a full train step (toy model, so it compiles fast) equals one device,
    # with the large parameter and its Adam moments born split over the data axis.
    class Linear:
      def init(self, r):
        return {{"w": jax.random.normal(r, (16, 8)), "b": jnp.zeros((8,))}}
      def compute_loss(self, p, b, r):
        loss = jnp.mean((b["x"] @ p["w"] + p["b"] - b["y"]) ** 2)
        return loss, {{"diffusion_loss": loss}}

    from vdp_jax import presets
    c = presets.train_config("tiny")
    c.sharding.fsdp_min_size = 64
    toy = {{"x": np.random.default_rng(0).normal(size=(16, 16)).astype(np.float32),
            "y": np.random.default_rng(1).normal(size=(16, 8)).astype(np.float32)}}
    results = {{}}
    for name, mesh, fsdp in (("one", mesh1, False), ("fsdp8", mesh8, True), ("dp8", mesh8, False)):
      c.sharding.fsdp = fsdp
      tx, schedule = trainer.make_optimizer(c)
      state, shardings = trainer.init_train_state(Linear(), tx, mesh, jax.random.key(0), c)
      if name == "fsdp8":
        assert state.params["w"].sharding.spec == jax.sharding.PartitionSpec("data", None), state.params["w"].sharding
        assert state.params["w"].addressable_shards[0].data.shape == (2, 8)  # born split, 16 / 8 rows
        assert state.opt_state[1][0].mu["w"].sharding.spec == jax.sharding.PartitionSpec("data", None)
        assert state.params["b"].sharding.spec == jax.sharding.PartitionSpec()  # small: replicated
      step = trainer.make_train_step(Linear(), tx, schedule, c, shardings, mesh)
      for _ in range(3):
        state, metrics = step(state, sharding.shard_batch(toy, mesh), jax.device_put(rng, sharding.replicated(mesh)))
      results[name] = jax.device_get((state.params, metrics))
    for name in ("fsdp8", "dp8"):
      for a, b in zip(jax.tree.leaves(results["one"]), jax.tree.leaves(results[name])):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    print(json.dumps({{"loss": float(loss1), "max_grad_diff": worst, "grad_norm": gnorm}}))
    """,
    tu.child_env(micro["cache"], devices=8),
  )
  report = json.loads(proc.stdout.strip().splitlines()[-1])
  assert np.isfinite(report["loss"])
