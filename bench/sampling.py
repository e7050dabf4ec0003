"""Bilinear sampling and deformable attention at the paper's sizes: time, bytes moved, GB/s.

    python bench/sampling.py --sizes=paper --dtype=float32 --out=bench/results/sampling_float32.json
    python bench/sampling.py --sizes=paper --dtype=bfloat16 --out=bench/results/sampling_bfloat16.json
    python bench/sampling.py --sizes=small --iters=2          # CPU smoke run

Sizes (paper, Sec. IV-A): B = 64 samples, V = 2 views (frames t-1, t), h = w = 32 feature pixels
(256 / stride 8), C = 32 channels in 4 heads of Ch = 8, 40^3 = 64,000 voxel queries, P = 4 points
per head and view: M = B V heads = 512 maps and S = M N P = 131,072,000 samples.

Two levels, each timed forward ("fwd") and forward + backward ("fwd+bwd": the output and the
gradients wrt every float input for a fixed random cotangent, as a training step needs them):
  sampler    the raw kernel, features (M, h, w, Ch) at uv (M, N, P, 2) -> (M, N, P, Ch): the call
             ``volume._deformable_attention_core`` makes, with the same layout and values, but
             the features stay in --dtype (volume.py samples float32 maps).
  attention  ``volume.multiview_deformable_attention`` (value (B, V, h, w, heads, Ch), reference
             points (B, V, N, 2), valid (B, V, N), offsets (B, N, heads, P, 2), weights
             (B, N, heads, P) -> (B, N, heads, Ch), float32), with each formulation as its sampler.

Formulations, all with the batched signature (M, h, w, Ch), (M, ..., 2) -> (M, ..., Ch):
  current           sampling.bilinear_sample_batched: ONE gather of the 4 corner rows per sample
  fused             (attention level only) sampling.deformable_sample_fused: sampling and the sum
                    over views and points as one op with a custom VJP (volume.sampler="fused")
  pallas            (attention level only) deformable_pallas.deformable_sample_pallas: the same op
                    as Pallas kernels (Triton on a GPU, interpret mode on CPU) that keep the
                    samples on chip (volume.sampler="pallas")
  stacked           sampling.bilinear_sample_batched_stacked: one 4 Ch-wide row of a corner-stacked
                    (M, h+1, w+1, 4 Ch) table per sample; custom VJP (float32 scatter-add of the
                    packed rows, corners gathered again for d/duv)
  stacked_autodiff  the same forward, autodiff backward
  four_gathers      four separate gathers, one per corner
  map_coordinates   jax.scipy.ndimage.map_coordinates(order=1, mode='constant'), vmapped over
                    channels and maps (coordinates uv - 0.5)
Before any timing, every formulation is checked on the device against a float32 reference,
``current`` on float32 copies of the inputs: run on those float32 inputs, its output and
gradients must be allclose (rtol 1e-4, atol 1e-4 max|ref|), else it is not timed and the script
exits 1 after writing the JSON ("agrees"). The timed run in --dtype is compared with the same
reference too ("max err" = max |a - r| / max |r|): for bfloat16 that is an accuracy figure, which
shows where a formulation accumulates the feature gradient in bfloat16.

Bytes model (what an ideal kernel must move; the same for every formulation, so GB/s ratios
are time ratios). e_f = bytes of a feature element (4 float32, 2 bfloat16), e_m = bytes of a
sampled map element (= e_f for the sampler level, 4 for the attention level, whose maps volume.py
casts to float32), coordinates and weights float32, gradient accumulation float32:
  sampler fwd    = 4 S Ch e_f   corner reads (4 corners x samples x channels)
                 + M h w Ch e_f feature map read
                 + 2 S 4        uv read
                 + S Ch e_f     output write
  sampler bwd    = S Ch e_f     cotangent read
                 + 2 S 4        uv re-read
                 + 4 S Ch e_f   corner re-reads (d/duv needs the corner values)
                 + 4 S Ch 4     scatter-add of the weighted cotangent into the feature gradient
                 + M h w Ch e_f feature-gradient write
                 + 2 S 4        uv-gradient write
  attention fwd  = 4 S Ch e_m + B V h w C e_f (value) + B V N (2 * 4 + 1) (reference points, valid)
                 + B N heads P (2 + 1) 4 (offsets, weights) + B N C 4 (output write)
  attention bwd  = B N C 4 (cotangent) + B V N 9 + B N heads P 12 (inputs re-read)
                 + 4 S Ch e_m (corner re-reads, for d/doffsets and d/dweights) + 4 S Ch 4 (scatter-add)
                 + B V h w C e_f (value-gradient write) + B N heads P 12 (offset and weight gradients)
  fwd+bwd = fwd + bwd. Paper sizes, float32 features: sampler fwd 22.0 GB, fwd+bwd 61.9 GB
  (bfloat16: 11.5, 40.9); attention fwd 18.2 GB, fwd+bwd 53.9 GB; the corner reads alone are
  16.8 GB per pass (4 x 131 M samples x 8 channels x 4 bytes).
"min HBM" leaves out the corner reads and the scatter-add: a head map is 32 KB (139 KB
corner-stacked; 16.8 / 71 MB for all 512) and consecutive samples belong to the same map, so
those accesses mostly hit the H100's 50 MB L2, and what must cross HBM is the sample-sized
inputs and outputs (paper float32: sampler 5.26 / 11.57 GB, attention 1.40 /
3.59 GB for fwd / fwd+bwd). Both are reported as a fraction of the device's measured HBM
bandwidth: a jitted ``x * 1.5 + 1`` over a buffer of --bandwidth_gib / 2 (read + write =
--bandwidth_gib, 4 GiB at paper size), printed as "measured HBM GB/s" (or --peak_gbps, if
given, as the denominator). A gather-model fraction above 1 means the cache is doing its job.

Prints a table and writes JSON (--out) after every row.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


from vdp_jax.presets import model_config  # noqa: E402
from vdp_jax import geometry  # noqa: E402
from vdp_jax.models import volume as volume_lib  # noqa: E402
from vdp_jax.models import make_policy  # noqa: E402
from vdp_jax.ops import sampling  # noqa: E402

SIZES = {
  # B, V, h = w, C, voxels per axis, heads, points, image side (for the camera), bandwidth GiB
  "paper": dict(
    batch=64, views=2, hw=32, channels=32, grid=40, heads=4, points=4, image=256, bandwidth_gib=4.0
  ),
  "small": dict(
    batch=2, views=2, hw=8, channels=8, grid=6, heads=2, points=2, image=64, bandwidth_gib=1 / 32
  ),
}
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
# allclose tolerance (rtol, and atol relative to max |ref|) of a float32 run against the float32
# reference: formulations differ only in the summation order (and the order of atomic adds).
TOLERANCE = 1e-4


# --------------------------------------------------------------------------- formulations


def four_gathers_sample(features: jax.Array, uv: jax.Array) -> jax.Array:
  """Bilinear sampling with one gather per corner: (M, h, w, C), (M, ..., 2) -> (M, ..., C)."""
  batch, height, width, channels = features.shape
  x = uv[..., 0].astype(jnp.float32) - 0.5
  y = uv[..., 1].astype(jnp.float32) - 0.5
  x0 = jnp.floor(x)
  y0 = jnp.floor(y)
  dx = x - x0
  dy = y - y0
  table = features.reshape(batch * height * width, channels)
  base = (jnp.arange(batch, dtype=jnp.int32) * (height * width)).reshape((batch,) + (1,) * (x.ndim - 1))
  out = jnp.zeros(x.shape + (channels,), jnp.float32)
  for cy, cx, weight in (
    (y0, x0, (1 - dy) * (1 - dx)),
    (y0, x0 + 1, (1 - dy) * dx),
    (y0 + 1, x0, dy * (1 - dx)),
    (y0 + 1, x0 + 1, dy * dx),
  ):
    inside = (cx >= 0) & (cx < width) & (cy >= 0) & (cy < height)
    index = jnp.clip(cy, 0, height - 1).astype(jnp.int32) * width + jnp.clip(cx, 0, width - 1).astype(
      jnp.int32
    )
    values = table.at[index + base].get(mode="promise_in_bounds")
    out = out + values.astype(jnp.float32) * jnp.where(inside, weight, 0.0)[..., None]
  return out.astype(features.dtype)


def map_coordinates_sample(features: jax.Array, uv: jax.Array) -> jax.Array:
  """jax.scipy.ndimage.map_coordinates (linear, zeros outside) vmapped over channels and maps."""

  def one_map(feature_map, points):  # (h, w, C), (..., 2) -> (..., C)
    coordinates = [points[..., 1] - 0.5, points[..., 0] - 0.5]  # (row, column) array indices
    per_channel = lambda image: jax.scipy.ndimage.map_coordinates(
      image, coordinates, order=1, mode="constant"
    )
    return jax.vmap(per_channel, in_axes=-1, out_axes=-1)(feature_map)

  return jax.vmap(one_map)(features, uv)


def fused_attention_marker(features, uv):
  """Stands for ``volume.multiview_deformable_attention(sampler="fused")``: the fused op has no
  sampler-level form (it returns the weighted sum, never the samples), so it is timed only at
  the attention level and skipped at the sampler level."""
  raise TypeError("the fused formulation exists only at the attention level")


def pallas_attention_marker(features, uv):
  """Stands for ``volume.multiview_deformable_attention(sampler="pallas")``; attention level only,
  as ``fused_attention_marker``."""
  raise TypeError("the pallas formulation exists only at the attention level")


# Attention-only formulations: the marker -> the volume.py sampler it stands for.
ATTENTION_ONLY = {fused_attention_marker: "fused", pallas_attention_marker: "pallas"}

FORMULATIONS = {
  "current": sampling.bilinear_sample_batched,
  "fused": fused_attention_marker,
  "pallas": pallas_attention_marker,
  "stacked": sampling.bilinear_sample_batched_stacked,
  "stacked_autodiff": functools.partial(sampling.bilinear_sample_batched_stacked, custom_gradient=False),
  "four_gathers": four_gathers_sample,
  "map_coordinates": map_coordinates_sample,
}


# volume.multiview_deformable_attention's `sampler` argument while the attention level is traced.
_ATTENTION_SAMPLER = "gather"


@contextlib.contextmanager
def attention_sampler(level: str, sampler):
  """volume.py calls ``sampling.bilinear_sample_batched`` while it is traced; swapping the
  module attribute during tracing times the unchanged attention code with another sampler.
  The sampler level gets its sampler passed directly, so nothing is swapped there."""
  global _ATTENTION_SAMPLER
  if level != "attention":
    yield
    return
  if sampler in ATTENTION_ONLY:
    _ATTENTION_SAMPLER = ATTENTION_ONLY[sampler]
    try:
      yield
    finally:
      _ATTENTION_SAMPLER = "gather"
    return
  original = sampling.bilinear_sample_batched
  sampling.bilinear_sample_batched = sampler
  try:
    yield
  finally:
    sampling.bilinear_sample_batched = original


# --------------------------------------------------------------------------- inputs


def make_inputs(size: dict, batch: int, dtype, uv_kind: str, seed: int = 0) -> dict:
  """Attention inputs (device arrays) and the sampler inputs derived from them as volume.py does.

  Reference points are the voxel centres of the paper config's bounds projected by the test
  camera of ``Policy.fake_obs`` (``uv_kind='projected'``: neighbouring voxels sample
  neighbouring pixels, as in the model; the same camera for every sample and frame, as with a
  fixed camera) or uniform over the map and a pixel around it (``'uniform'``); offsets are the
  ring initialisation plus N(0, 1) pixels; weights a softmax of N(0, 1) logits. Drawn with numpy
  on the host: every distinct device program costs a compile, which dominates at small sizes.
  """
  c = model_config("paper")
  c.image_hw = (size["image"], size["image"])
  views, hw, heads, points = size["views"], size["hw"], size["heads"], size["points"]
  head_dim = size["channels"] // heads
  centers = geometry.voxel_centers(np.asarray(c.volume.bounds), grid_shape=(size["grid"],) * 3).reshape(-1, 3)
  n = centers.shape[0]
  rng = np.random.default_rng(seed)
  if uv_kind == "projected":
    obs = make_policy(c).fake_obs(1)
    uv, valid = jax.jit(volume_lib.project_reference_points, static_argnums=(3, 4))(
      centers, obs["intrinsics"][:, -1:, 0], obs["extrinsics"][:, -1:, 0], tuple(c.image_hw), (hw, hw)
    )
    reference_uv = np.broadcast_to(np.asarray(uv), (batch, views, n, 2))
    valid = np.broadcast_to(np.asarray(valid), (batch, views, n))
  elif uv_kind == "uniform":
    reference_uv = rng.uniform(-1.0, hw + 1.0, (batch, views, n, 2)).astype(np.float32)
    valid = np.all((reference_uv >= 0) & (reference_uv < hw), axis=-1)
  else:
    raise ValueError(f"--uv: expected 'projected' or 'uniform', got {uv_kind!r}")

  value = rng.standard_normal((batch, views, hw, hw, heads, head_dim), np.float32).astype(dtype)
  ring = np.asarray(volume_lib.ring_offset_init(heads, points)(None, (heads * points * 2,))).reshape(
    heads, points, 2
  )
  offsets = ring + rng.standard_normal((batch, n, heads, points, 2), np.float32)
  logits = rng.standard_normal((batch, n, heads, points), np.float32)
  weights = np.exp(logits - logits.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  # The sampler's view of the same data, built as in volume._deformable_attention_core.
  maps = np.transpose(value, (0, 1, 4, 2, 3, 5)).reshape(batch * views * heads, hw, hw, head_dim)
  delta = np.transpose(offsets, (0, 2, 1, 3, 4))[:, None]  # (B, 1, heads, N, P, 2)
  locations = (reference_uv[:, :, None, :, None, :] + delta).reshape(batch * views * heads, n, points, 2)
  put = lambda *arrays: tuple(jax.device_put(np.ascontiguousarray(a)) for a in arrays)
  return {
    "attention": put(value, reference_uv, valid, offsets, weights),
    "sampler": put(maps, locations),
    "shapes": dict(
      batch=batch,
      views=views,
      h=hw,
      w=hw,
      channels=size["channels"],
      heads=heads,
      head_dim=head_dim,
      points=points,
      voxels=n,
      maps=batch * views * heads,
      samples=batch * views * heads * n * points,
      valid_fraction=float(np.mean(valid)),
    ),
  }


# --------------------------------------------------------------------------- bytes model


def bytes_model(level: str, shapes: dict, feature_bytes: int) -> dict:
  """{"fwd", "bwd", "fwd_min_hbm", "bwd_min_hbm"} bytes of the module docstring's model."""
  b, v, n, p = shapes["batch"], shapes["views"], shapes["voxels"], shapes["points"]
  heads, ch, c = shapes["heads"], shapes["head_dim"], shapes["channels"]
  hw = shapes["h"] * shapes["w"]
  m, s = shapes["maps"], shapes["samples"]
  if level == "sampler":
    e = feature_bytes
    cached_fwd = 4 * s * ch * e
    fwd = cached_fwd + m * hw * ch * e + 2 * s * 4 + s * ch * e
    cached_bwd = 4 * s * ch * e + 4 * s * ch * 4
    bwd = s * ch * e + 2 * s * 4 + cached_bwd + m * hw * ch * e + 2 * s * 4
  else:
    e_map = 4  # volume.py samples float32 maps whatever the value dtype
    inputs = b * v * hw * c * feature_bytes + b * v * n * 9 + b * n * heads * p * 12
    cached_fwd = 4 * s * ch * e_map
    fwd = cached_fwd + inputs + b * n * c * 4
    cached_bwd = 4 * s * ch * e_map + 4 * s * ch * 4
    bwd = b * n * c * 4 + (inputs - b * v * hw * c * feature_bytes) + cached_bwd
    bwd += b * v * hw * c * feature_bytes + b * n * heads * p * 12
  return {"fwd": fwd, "bwd": bwd, "fwd_min_hbm": fwd - cached_fwd, "bwd_min_hbm": bwd - cached_bwd}


# --------------------------------------------------------------------------- programs


def level_forward(level: str):
  """(forward(*args), argnums differentiated in fwd+bwd) of one level; the sampler is swapped by
  ``attention_sampler`` (attention) or passed (sampler) when the program is built."""
  if level == "sampler":
    return None, (0, 1)  # features, uv

  def forward(value, reference_uv, valid, offsets, weights):
    return volume_lib.multiview_deformable_attention(
      value, reference_uv, valid, offsets, weights, sampler=_ATTENTION_SAMPLER
    )[0]

  return forward, (0, 3, 4)  # value, offsets, attention weights


def output_shape(level: str, inputs: dict) -> jax.ShapeDtypeStruct:
  forward, _ = level_forward(level)
  return jax.eval_shape(forward or sampling.bilinear_sample_batched, *inputs[level])


def build_program(level: str, mode: str, sampler, inputs: dict, cotangent=None):
  """(jitted fn, args): the level's computation with ``sampler``; fwd+bwd returns (out, grads)
  for the given cotangent (the output's shape and dtype)."""
  args = inputs[level]
  forward, diff_argnums = level_forward(level)
  forward = forward or sampler
  if mode == "fwd":
    return jax.jit(forward), args

  def forward_backward(*args_and_cotangent):
    *call_args, g = args_and_cotangent
    diff = [call_args[i] for i in diff_argnums]

    def of_diff(*diff_values):
      full = list(call_args)
      for i, value in zip(diff_argnums, diff_values):
        full[i] = value
      return forward(*full)

    out, vjp = jax.vjp(of_diff, *diff)
    return out, vjp(g)

  return jax.jit(forward_backward), tuple(args) + (cotangent,)


@jax.jit
def _compare(result, reference, tolerance):
  """max |a - r|, max |r| and allclose(a, r, rtol=tol, atol=tol * max|r|) over matching pytrees."""
  leaves = list(zip(jax.tree.leaves(result), jax.tree.leaves(reference)))
  max_err = jnp.zeros((), jnp.float32)
  max_ref = jnp.zeros((), jnp.float32)
  close = jnp.ones((), bool)
  for a, r in leaves:
    a = a.astype(jnp.float32)
    r = r.astype(jnp.float32)
    scale = jnp.max(jnp.abs(r))
    err = jnp.abs(a - r)
    close &= jnp.all(err <= tolerance * (scale + jnp.abs(r))) & jnp.all(jnp.isfinite(a))
    max_err = jnp.maximum(max_err, jnp.max(err) / jnp.maximum(scale, 1e-30))
    max_ref = jnp.maximum(max_ref, scale)
  return max_err, max_ref, close


def time_formulation(
  level, mode, name, inputs, ref_inputs, cotangents, reference, ref_program, dtype_name, iters
) -> dict:
  """Checks one formulation against the reference, then times it: a partial JSON row.

  ``agrees``: the formulation run on the float32 inputs matches the float32 reference
  (allclose, rtol = atol / max|ref| = TOLERANCE); this checks the code. ``current`` in float32
  is the reference program itself (``ref_program``: compiled, args, compile seconds), reused
  rather than compiled twice. ``cotangents``: (float32, --dtype) output cotangents for fwd+bwd.
  ``max_rel_err``: the timed run (in --dtype) against the same
  reference, max |a - r| / max |r|; for bfloat16 it measures accuracy (rounding, and bfloat16
  scatter-adds where a formulation does them). Only formulations that agree are timed.
  """
  sampler = FORMULATIONS[name]
  row = {}
  if name == "current":
    compiled32, args32, compile32_s = ref_program
    out = reference
  else:
    fn32, args32 = build_program(level, mode, sampler, ref_inputs, cotangents[0])
    start = time.perf_counter()
    with attention_sampler(level, sampler):
      compiled32 = fn32.lower(*args32).compile()
    compile32_s = time.perf_counter() - start
    out = compiled32(*args32)
  err32, max_ref, close = (float(x) for x in _compare(out, reference, TOLERANCE))
  del out
  if dtype_name == "float32":
    compiled, fn_args, row["compile_s"], err = compiled32, args32, compile32_s, err32
  else:
    del compiled32, args32  # the float32 copies' cotangent is sample-sized
    fn, fn_args = build_program(level, mode, sampler, inputs, cotangents[1])
    start = time.perf_counter()
    with attention_sampler(level, sampler):
      compiled = fn.lower(*fn_args).compile()
    row["compile_s"] = time.perf_counter() - start
    out = compiled(*fn_args)  # also the warm-up run
    err, max_ref, _ = (float(x) for x in _compare(out, reference, TOLERANCE))
    del out
  row.update(max_rel_err=err, max_abs_ref=max_ref, float32_max_rel_err=err32, agrees=bool(close))
  if close:
    jax.block_until_ready(compiled(*fn_args))  # warm-up
    row["time_ms"] = _median_ms(compiled, fn_args, iters)
  return row


def _num(x: float) -> str:
  """Table number: 3 significant digits below 1, 2 decimals below 100, an integer above."""
  return f"{x:.0f}" if abs(x) >= 100 else f"{x:.2f}" if abs(x) >= 1 else f"{x:.3g}"


def _median_ms(fn, args, iters: int) -> float:
  times = []
  for _ in range(iters):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return 1e3 * statistics.median(times)


def measure_hbm_gbps(gib: float, iters: int) -> float:
  """Achieved bandwidth of a jitted elementwise ``x * 1.5 + 1`` (reads and writes gib / 2 GiB each)."""
  n = int(gib * 2**30) // 8  # float32 elements of the source: 4 bytes read + 4 written each
  x = jax.jit(lambda: jnp.arange(n, dtype=jnp.float32))()
  fn = jax.jit(lambda x: x * 1.5 + 1.0).lower(x).compile()
  jax.block_until_ready(fn(x))
  return 8 * n / (_median_ms(fn, (x,), max(iters, 3)) * 1e-3) / 1e9


# --------------------------------------------------------------------------- main


def run(args) -> dict:
  size = dict(SIZES[args.sizes])
  batch = args.batch or size["batch"]
  dtype = DTYPES[args.dtype]
  formulations = args.formulations.split(",")
  unknown = [f for f in formulations if f not in FORMULATIONS]
  if unknown:
    raise ValueError(f"--formulations: unknown {unknown}; expected some of {list(FORMULATIONS)}")
  levels = args.levels.split(",")
  if any(level not in ("sampler", "attention") for level in levels):
    raise ValueError(f"--levels: expected 'sampler' and/or 'attention', got {args.levels!r}")
  modes = args.modes.split(",")
  if any(mode not in ("fwd", "fwd+bwd") for mode in modes):
    raise ValueError(f"--modes: expected 'fwd' and/or 'fwd+bwd', got {args.modes!r}")

  hbm = measure_hbm_gbps(args.bandwidth_gib or size["bandwidth_gib"], args.iters)
  peak = args.peak_gbps or hbm
  inputs = make_inputs(size, batch, dtype, args.uv)
  shapes = inputs["shapes"]
  feature_bytes = jnp.dtype(dtype).itemsize
  result = {
    "device": jax.devices()[0].device_kind,
    "jax_version": jax.__version__,
    "sizes": args.sizes,
    "dtype": args.dtype,
    "uv": args.uv,
    "iters": args.iters,
    "batch": batch,
    "shapes": shapes,
    "measured_hbm_gbps": hbm,
    "peak_gbps": peak,
    "peak_source": "--peak_gbps" if args.peak_gbps else "measured",
    "tolerance": TOLERANCE,
    "rows": [],
  }
  print(
    f"device {result['device']}; measured HBM GB/s {hbm:.0f}; denominator {peak:.0f} ({result['peak_source']})"
  )
  print(
    f"shapes: B={batch} V={shapes['views']} h=w={shapes['h']} C={shapes['channels']} heads={shapes['heads']} "
    f"points={shapes['points']} voxels={shapes['voxels']} samples={shapes['samples']:,} "
    f"(valid views {shapes['valid_fraction']:.2f}); features {args.dtype}"
  )
  print(
    f"{'level':<10}{'mode':<8}{'formulation':<18}{'ms':>10}{'model GB':>11}{'GB/s':>9}{'%HBM':>7}"
    f"{'min GB':>11}{'%HBM':>7}{'max err':>10}{'ok':>4}"
  )

  def write():
    if args.out:
      os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
      with open(args.out, "w") as f:
        json.dump(result, f, indent=2)

  # Float32 reference: ``current`` on float32 copies of the inputs (the inputs themselves for float32).
  ref_inputs = {
    key: tuple(x.astype(jnp.float32) if x.dtype == dtype else x for x in inputs[key])
    for key in ("sampler", "attention")
  }
  mismatches = []
  for level in levels:
    model = bytes_model(level, shapes, feature_bytes)
    for mode in modes:
      cotangents = (None, None)
      if mode == "fwd+bwd":
        shape = output_shape(level, inputs)
        cotangent32 = jax.random.normal(jax.random.key(7, impl="rbg"), shape.shape, jnp.float32)
        cotangents = (cotangent32, cotangent32.astype(shape.dtype))
      ref_fn, ref_args = build_program(
        level, mode, sampling.bilinear_sample_batched, ref_inputs, cotangents[0]
      )
      start = time.perf_counter()
      ref_compiled = ref_fn.lower(*ref_args).compile()
      ref_program = (ref_compiled, ref_args, time.perf_counter() - start)
      reference = jax.block_until_ready(ref_compiled(*ref_args))
      nbytes = model["fwd"] if mode == "fwd" else model["fwd"] + model["bwd"]
      min_bytes = model["fwd_min_hbm"] if mode == "fwd" else model["fwd_min_hbm"] + model["bwd_min_hbm"]
      for name in formulations:
        if level == "sampler" and FORMULATIONS[name] in ATTENTION_ONLY:
          continue  # no sampler-level form
        row = {"level": level, "mode": mode, "formulation": name, "bytes": nbytes, "min_hbm_bytes": min_bytes}
        try:
          row.update(
            time_formulation(
              level,
              mode,
              name,
              inputs,
              ref_inputs,
              cotangents,
              reference,
              ref_program,
              args.dtype,
              args.iters,
            )
          )
        except jax.errors.JaxRuntimeError as e:  # e.g. RESOURCE_EXHAUSTED for one formulation
          row["error"] = str(e).splitlines()[0][:300]
        if "time_ms" in row:
          seconds = row["time_ms"] * 1e-3
          row.update(
            gbps=nbytes / seconds / 1e9,
            fraction_of_peak=nbytes / seconds / 1e9 / peak,
            min_hbm_gbps=min_bytes / seconds / 1e9,
            min_hbm_fraction_of_peak=min_bytes / seconds / 1e9 / peak,
          )
        elif "error" not in row:
          mismatches.append(
            f"{level}/{mode}/{name}: float32 max error {row['float32_max_rel_err']:.3g} of max |ref|"
          )
        result["rows"].append(row)
        write()
        label = f"{level:<10}{mode:<8}{name:<18}"
        if "error" in row:
          print(f"{label}  error: {row['error'][:80]}", flush=True)
        elif not row["agrees"]:
          print(f"{label}  MISMATCH: float32 max error {row['float32_max_rel_err']:.3g}", flush=True)
        else:
          print(
            f"{label}{_num(row['time_ms']):>10}{_num(nbytes / 1e9):>11}{_num(row['gbps']):>9}"
            f"{100 * row['fraction_of_peak']:>7.1f}{_num(min_bytes / 1e9):>11}"
            f"{100 * row['min_hbm_fraction_of_peak']:>7.1f}{row['max_rel_err']:>10.2e}{'y':>4}",
            flush=True,
          )
      del reference, ref_program, ref_compiled, ref_args, cotangents
  result["mismatches"] = mismatches
  write()
  if args.out:
    print(f"wrote {args.out}")
  return result


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--sizes", default="paper", choices=sorted(SIZES))
  p.add_argument("--batch", type=int, default=0, help="batch size B (0: the size's default, 64 for paper)")
  p.add_argument("--dtype", default="float32", choices=sorted(DTYPES), help="feature (value map) dtype")
  p.add_argument(
    "--iters", type=int, default=10, help="timed iterations after the warm-up; the median is reported"
  )
  p.add_argument("--formulations", default=",".join(FORMULATIONS))
  p.add_argument("--levels", default="sampler,attention")
  p.add_argument("--modes", default="fwd,fwd+bwd")
  p.add_argument("--uv", default="projected", choices=("projected", "uniform"))
  p.add_argument(
    "--bandwidth_gib", type=float, default=0.0, help="GiB moved by the bandwidth kernel (0: size default)"
  )
  p.add_argument(
    "--peak_gbps", type=float, default=0.0, help="denominator of %%HBM (0: the measured bandwidth)"
  )
  p.add_argument("--out", default="bench/results/sampling.json")
  args = p.parse_args(argv)
  result = run(args)
  if result["mismatches"]:
    raise SystemExit("formulations disagree with the float32 reference: " + "; ".join(result["mismatches"]))
  return result


if __name__ == "__main__":
  main()
