"""Reference losses and action chunks of every method and Table IV ablation, for
tests/test_policy_reference.py.

Each case is a tiny config; parameters are drawn in numpy from a seed derived from each
parameter's path (not from Flax's initialisers), so the values depend on the network and the
parameter names alone. The batch is `fake_batch(2)` with non-identity normalisation statistics.
`python tests/policy_reference.py` rewrites tests/fixtures/policy_reference.json; it is run by
hand only when a change is meant to alter a method's numbers.
"""

from __future__ import annotations

import hashlib
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from vdp_jax.models import make_policy
from vdp_jax.presets import model_config

FIXTURE = pathlib.Path(__file__).parent / "fixtures" / "policy_reference.json"
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}

# name -> (method, {dotted model-config field: value})
CASES = {
  "volumedp": ("volumedp", {}),
  "volumedp_tool_point": ("volumedp", {"tokens.aux_tool_offset": (0.1, 0.0, 0.02)}),
  "diffusion_policy": ("diffusion_policy", {}),
  "dit_block_policy": ("dit_block_policy", {}),
  "bc": ("bc", {}),
  "b_image": ("volumedp", {"ablation.representation": "image"}),
  "c_random": ("volumedp", {"ablation.token_selection": "random"}),
  "d_coarse": ("volumedp", {"ablation.token_selection": "coarse"}),
  "e_depth": ("volumedp", {"ablation.token_selection": "depth"}),
  "f_no_aux": ("volumedp", {"tokens.aux_weight": 0.0}),
  "g_concat": ("volumedp", {"ablation.conditioning": "concat"}),
  "h_conv": ("volumedp", {"ablation.conditioning": "conv"}),
}

NORM_STATS = {
  "action": {"min": [-0.5, -0.4, -0.3, -0.2, -0.1, -0.05, -1.0], "max": [0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 1.0]},
  "state": {"min": [0.1, -0.3, 0.0, -3.0, -3.0, -3.0, 0.0, 0.0], "max": [0.8, 0.3, 0.4, 3.0, 3.0, 3.0, 0.04, 0.04]},
}


def config(name: str):
  method, fields = CASES[name]
  c = model_config("tiny")
  c.method = method
  # Below 'tiny' where only compile time changes.
  c.decoder.depth = 1
  c.tokens.num_conv_layers = 1
  c.backbone.output_stride = c.image_encoder.output_stride = 4
  c.unet.down_dims = (16, 32)
  c.tokens.aux_radius = 0.15  # wide enough to mark voxels of the 6^3 grid around the fake eef
  for dotted, value in fields.items():
    *blocks, leaf = dotted.split(".")
    node = c
    for block in blocks:
      node = node[block]
    node[leaf] = value
  return c


def _seed(path) -> int:
  return int.from_bytes(hashlib.sha256(jax.tree_util.keystr(path).encode()).digest()[:8], "little")


def params_for(policy):
  """Parameters of `policy` drawn in numpy, N(0, 0.1^2) per leaf, seeded by the leaf's path."""
  shapes = jax.eval_shape(policy.init, jax.random.key(0))
  return jax.tree_util.tree_map_with_path(
    lambda path, s: jnp.asarray(np.random.default_rng(_seed(path)).normal(scale=0.1, size=s.shape), s.dtype),
    shapes,
  )


def compute(name: str) -> dict:
  """{loss, metrics, actions} of case `name` (host numpy / floats)."""
  policy = make_policy(config(name), NORM_STATS)
  params = params_for(policy)
  batch = jax.tree.map(jnp.asarray, policy.fake_batch(batch_size=2, seed=3))
  # fake_batch draws actions in [-1, 1]; bring them into the statistics' range so that the
  # normalisation is exercised in both directions.
  lo, hi = (np.asarray(NORM_STATS["action"][k], np.float32) for k in ("min", "max"))
  batch["actions"] = jnp.asarray(lo + (np.asarray(batch["actions"]) + 1) / 2 * (hi - lo))

  def run(params, batch):
    loss, metrics = policy.compute_loss(params, batch, jax.random.key(1))
    actions = policy.sample_actions(params, batch, jax.random.key(2), num_steps=2, sampler="ddim")
    return loss, metrics, actions

  loss, metrics, actions = jax.device_get(
    jax.jit(run).lower(params, batch).compile(FAST_COMPILE)(params, batch)
  )
  return {
    "loss": float(loss),
    "metrics": {k: float(v) for k, v in sorted(metrics.items())},
    "actions": np.asarray(actions, np.float64).round(7).tolist(),
  }


if __name__ == "__main__":
  jax.config.update("jax_platforms", "cpu")
  FIXTURE.write_text(json.dumps({name: compute(name) for name in CASES}, indent=1) + "\n")
  print(f"wrote {FIXTURE}")
