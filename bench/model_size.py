"""Parameter count and FLOPs of a VolumeDP configuration, by hand and by XLA's cost analysis.

    python bench/model_size.py                      # paper config (Sec. IV-A)
    python bench/model_size.py --size=tiny --cameras=2 --out=bench/results/model_size.json

Prints a table (per module: parameters, forward GFLOP per sample counted by hand) and the XLA
cost-analysis FLOPs of the forward pass (encode + one denoising step) and of the training step
(loss + gradient), and writes the same as JSON. Nothing is executed on the device: the programs
are only lowered, so the paper configuration is measured on any machine.

Hand counts use 2 FLOPs per multiply-add and count convolutions, dense layers, attention
matmuls and the bilinear sampling; norms, activations and softmax are left out (a few percent).
"""

from __future__ import annotations

import argparse
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np


from vdp_jax.presets import model_config  # noqa: E402
from vdp_jax.models import make_policy  # noqa: E402


def backbone_flops(c) -> float:
  """ResNet-18 (GroupNorm) truncated at the output stride, plus the 1x1 projection; per image."""
  h, w = c.image_hw
  width = c.backbone.width

  def conv(hw, cin, cout, k):
    return 2.0 * hw[0] * hw[1] * cin * cout * k * k

  hw = (h // 2, w // 2)
  total = conv(hw, 3, width, 7)  # stem, stride 2
  hw = (hw[0] // 2, hw[1] // 2)  # max-pool
  cin = width
  stages = {4: 1, 8: 2, 16: 3, 32: 4}[c.backbone.output_stride]
  for stage in range(stages):
    cout = width * 2**stage
    if stage > 0:
      hw = (hw[0] // 2, hw[1] // 2)
      total += conv(hw, cin, cout, 1)  # downsample shortcut
    total += conv(hw, cin, cout, 3) + 3 * conv(hw, cout, cout, 3)  # two BasicBlocks
    cin = cout
  total += conv(hw, cin, c.backbone.channels, 1)
  return total


def volume_flops(c) -> float:
  """Deformable volume-image cross-attention (Sec. III-A), all layers; per sample."""
  v = c.obs_horizon * c.num_cameras
  nvox = math.prod(c.volume.grid_shape)
  ch = c.backbone.channels
  s = c.backbone.output_stride
  hw = (c.image_hw[0] // s) * (c.image_hw[1] // s)
  hp = c.volume.num_heads * c.volume.num_points
  ffn = c.volume.ffn_dim or 4 * ch
  per_layer = (
    2.0 * v * hw * ch * ch  # value projection of every view's feature map
    + 2.0 * nvox * ch * hp * 3  # sampling offsets (2 per point) and attention logits
    + 2.0 * 4 * nvox * v * hp * (ch // c.volume.num_heads)  # 4 bilinear corners per sample
    + 2.0 * nvox * ch * ch  # output projection
    + 2.0 * nvox * 2 * ch * ffn  # FFN
  )
  pos_mlp = 2.0 * nvox * (6 * 6 + ch) * ch  # sinusoidal encoding -> 2-layer MLP (once)
  return c.volume.num_layers * per_layer + pos_mlp


def token_flops(c) -> float:
  """Spatial token generation (Sec. III-B): 3D convolutions, softmax pooling, MLP; per sample."""
  nvox = math.prod(c.volume.grid_shape)
  ch, hid, n, d = c.backbone.channels, c.tokens.hidden, c.tokens.num_tokens, c.decoder.width
  k3 = 27
  convs, cin = 0.0, 2 * ch
  for layer in range(c.tokens.num_conv_layers):
    cout = n if layer == c.tokens.num_conv_layers - 1 else hid
    convs += 2.0 * nvox * k3 * cin * cout
    cin = cout
  return convs + 2.0 * nvox * n * ch + 2.0 * n * (ch * d + d * d)


def decoder_flops(c) -> tuple[float, float]:
  """DiT-Block decoder: (observation encoder over N + 2 tokens, one denoising pass); per sample."""
  d, depth = c.decoder.width, c.decoder.depth
  m, ha = c.tokens.num_tokens + 2, c.action_horizon
  mlp = c.decoder.mlp_ratio

  def layer(tokens):
    return 2.0 * tokens * (4 * d * d + 2 * mlp * d * d) + 2.0 * 2 * tokens * tokens * d

  encoder = depth * layer(m)
  denoise = depth * (layer(ha) + 2.0 * d * 6 * d) + 2.0 * d * 2 * d  # + adaLN modulation linears
  return encoder, denoise


def count_params(tree) -> int:
  return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def xla_flops(lowered) -> float | None:
  for stage in (lowered, None):
    try:
      analysis = (stage or lowered.compile()).cost_analysis()
    except Exception:  # some backends only analyse compiled programs
      continue
    if isinstance(analysis, (list, tuple)):
      analysis = analysis[0] if analysis else None
    if analysis and "flops" in analysis:
      return float(analysis["flops"])
  return None


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size", default="paper", choices=["paper", "tiny"])
  parser.add_argument("--cameras", type=int, default=1)
  parser.add_argument("--batch", type=int, default=1, help="batch used for the XLA cost analysis")
  parser.add_argument("--out", default="bench/results/model_size.json")
  args = parser.parse_args(argv)

  c = model_config(args.size)
  c.num_cameras = args.cameras
  policy = make_policy(c)
  params = jax.eval_shape(policy.init, jax.random.key(0))
  groups = {
    "backbone": params["backbone"],
    "volume": params["volume"],
    "token_learner": params["token_learner"],
    "text+proprio tokens": {k: params[k] for k in ("text_token", "proprio_token")},
    "decoder": params["decoder"],
  }
  views = c.obs_horizon * c.num_cameras
  enc_flops, den_flops = decoder_flops(c)
  hand = {
    "backbone": views * backbone_flops(c),
    "volume": volume_flops(c),
    "token_learner": token_flops(c),
    "text+proprio tokens": 2.0 * c.decoder.width * (c.text_dim + c.state_dim + c.decoder.width),
    "decoder": enc_flops + den_flops,
  }

  batch = {
    k: jax.ShapeDtypeStruct(np.shape(v), np.asarray(v).dtype)
    for k, v in policy.fake_batch(args.batch).items()
  }
  key = jax.random.key(0)
  noisy = jax.ShapeDtypeStruct((args.batch, c.action_horizon, c.action_dim), jnp.float32)
  t = jax.ShapeDtypeStruct((args.batch,), jnp.int32)
  forward = jax.jit(lambda p, o, x, k: policy.denoise(p, x, k, policy.encode(p, o)[0])).lower(
    params, batch, noisy, t
  )
  train = jax.jit(jax.grad(lambda p, b, r: policy.compute_loss(p, b, r)[0])).lower(params, batch, key)
  xla_fwd, xla_train = xla_flops(forward), xla_flops(train)

  rows = [(name, count_params(groups[name]), hand[name]) for name in groups]
  total_params = count_params(params)
  total_hand = sum(hand.values())
  print(
    f"VolumeDP '{args.size}': {c.volume.grid_shape} voxels, C={c.backbone.channels}, N={c.tokens.num_tokens}, "
    f"width {c.decoder.width}, {tuple(c.image_hw)} images, {c.obs_horizon} frames x {c.num_cameras} camera(s)"
  )
  print(f"{'module':<22}{'params':>14}{'fwd GFLOP/sample (hand)':>26}")
  for name, n, f in rows:
    print(f"{name:<22}{n:>14,}{f / 1e9:>26.3f}")
  print(f"{'total':<22}{total_params:>14,}{total_hand / 1e9:>26.3f}")
  per = lambda x: None if x is None else x / args.batch / 1e9
  print(f"XLA cost analysis, forward (encode + 1 denoise): {per(xla_fwd)} GFLOP/sample")
  print(f"XLA cost analysis, train step (loss + grad):     {per(xla_train)} GFLOP/sample")
  print(f"hand estimate of the train step (3x forward):    {3 * total_hand / 1e9:.3f} GFLOP/sample")

  result = {
    "size": args.size,
    "num_cameras": c.num_cameras,
    "backend": jax.default_backend(),
    "params": {name: n for name, n, _ in rows} | {"total": total_params},
    "hand_forward_gflop_per_sample": {name: f / 1e9 for name, _, f in rows} | {"total": total_hand / 1e9},
    "xla_forward_gflop_per_sample": per(xla_fwd),
    "xla_train_step_gflop_per_sample": per(xla_train),
  }
  os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(result, f, indent=2)
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
