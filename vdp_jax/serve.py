"""Serve a trained policy over a websocket, in the protocol of openpi-client.

    python -m vdp_jax.serve --checkpoint=<workdir>/checkpoints [--host=127.0.0.1] [--port=8000]
        [--sampler=ddim --num_inference_steps=10] [--max_batch=8 --max_wait_ms=5]

``openpi_client.websocket_client_policy.WebsocketClientPolicy`` (and its ``ActionChunkBroker``)
work against this server unchanged; ``vdp_jax.serve_client.Client`` is the same client with
reconnection and backoff. Every message is one binary websocket frame of msgpack with
openpi-client's numpy extension (``vdp_jax.wire``).

On connect the server sends the metadata dict (``PolicyServer.metadata``): ``method``,
``cameras`` (names, in the policy's order), ``image_size`` [H, W], ``obs_horizon``,
``requires_intrinsics`` / ``requires_extrinsics`` / ``requires_depth``, ``state_dim`` and
``state_layout``, ``action_dim``, ``action_layout`` and ``gripper`` ({open: -1, close: +1}),
``action_horizon`` (the chunk length) and ``execute`` (actions to execute per chunk, from the
checkpoint's config.eval.replan_every), ``instruction`` (accepted keys, text_dim, whether text
is embedded here), ``sampler`` and ``num_inference_steps``, ``observation_keys`` (key -> shape
and dtype of one frame), ``max_batch``, ``batch_sizes``, ``max_message_bytes`` and ``seed``.

Then each request is ONE frame, the RLDS step keys without the "observation/" prefix:
    image_<cam>         uint8 (H, W, 3)       upright, un-mirrored; every camera of the metadata
    intrinsics_<cam>    float (3, 3)          OpenCV K of that image
    extrinsics_<cam>    float (4, 4)          world -> camera, OpenCV axes
    depth_<cam>         float (H, W)          metres; only when requires_depth
    state               float (8,)            eef pos (3), eef axis-angle (3), two finger positions
    one instruction:    prompt or language_instruction (str), or language_embedding float (text_dim,)
    is_first            bool, optional        starts an episode (default False)
    seed                int in [0, 2^32), optional   the request's sampling noise (below)
    infer               bool, optional        False: only add the frame to the history (default True)
The server keeps, per connection, the last obs_horizon frames, oldest first; the first frame of
an episode (``is_first``, or the first frame of a connection) fills the whole history, exactly
as the MJX evaluator does. The policy was trained on consecutive env steps, so a client that
executes several actions per chunk sends the frames between chunks with ``infer=False`` (an
``ActionChunkBroker`` alone sends only the frames it infers on). The instruction may be left out
of ``infer=False`` frames.

The reply is ``{"actions": float32 (action_horizon, 7) in env units (unnormalised),
"request_key": [stream, index] (the noise's key, below), "server_timing": {...}}``
(``infer=False``: ``{"observed": True, "server_timing": {...}}``);
server_timing holds ``queue_ms`` (enqueued -> batch start), ``infer_ms`` (the batched sampling
call), ``batch_size`` (requests in the batch), ``padded_batch_size``, ``embed_ms`` (instruction
text embedding; 0 when cached), ``prepare_ms`` (decode, checks, history) and ``server_ms``
(message received -> reply packed), all floats or ints (ActionChunkBroker slices only arrays).

Bad input gets a text frame naming the key, the expected shape/dtype and the received one;
openpi-client raises ``RuntimeError("Error in inference server:\\n<message>")`` on it. The
connection stays open, its history unchanged. A message over ``max_message_bytes`` closes the
connection with code 1009 (message too big) and a reason stating the limit.

Keepalive: the server pings every connection every ``keepalive_interval_s`` and closes one whose
pong has not come within ``keepalive_timeout_s`` (code 1011). The timeout is minutes, not
websockets' 20 s, because a simulator client stops answering while it holds the GIL in long
native calls (building a SAPIEN or robosuite scene takes tens of seconds on a loaded machine);
a dead client costs the server one idle connection until then.

Batching: requests of all connections are collected until ``max_batch`` are waiting, every open
connection has one waiting (a lone client waits for nobody), or ``max_wait_ms`` has passed since
the first, and run as one jitted program, padded (with copies
of the first row) to the next power of two up to max_batch (``pad="pow2"``: log2(max_batch) + 1
programs) or always to max_batch (``pad="max"``: one program); the programs compile at startup.

Sampling noise: every row gets its own key, so a reply does not depend on what else was batched
with it. A request with ``seed`` s uses ``request_key(server_seed, 0, s)``; without one, request
i (0, 1, ...) of connection c (1, 2, ... in the order the server accepted them) uses
``request_key(server_seed, c, i)``. ``policy.sample_actions(params, obs, request_key(...))``
in process gives the same chunk (up to float rounding of the batched program).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import functools
import itertools
import math
import os
import signal
import threading
import time
import types
from collections.abc import Callable, Mapping
from typing import Any, Self

import jax
import numpy as np

from vdp_jax import cli, geometry, wire
from vdp_jax.data import schema

PROG = "vdp_jax.serve"

TEXT_KEYS = ("prompt", "language_instruction")
EMBEDDING_KEY = "language_embedding"
STATE_LAYOUT = [["eef_pos", 3], ["eef_axis_angle", 3], ["gripper_qpos", 2]]
ACTION_LAYOUT = [["delta_pos", 3], ["delta_axis_angle", 3], ["gripper", 1]]
GRIPPER = {"open": -1.0, "close": 1.0}
PAD_MODES = ("pow2", "max")
# Head room over one frame's size in the default message limit: an instruction, msgpack overhead.
_MESSAGE_SLACK_BYTES = 1 << 20


class BadRequest(ValueError):
  """A request that does not match the wire format; the message goes back to the client."""


def request_key(server_seed: int, stream: int, index: int):
  """The PRNG key of a request: fold_in(fold_in(key(server_seed), stream), index) (module docstring)."""
  return jax.random.fold_in(jax.random.fold_in(jax.random.key(server_seed), stream), index)


def batch_sizes(max_batch: int, pad: str) -> tuple[int, ...]:
  """The batch sizes the server compiles: powers of two below max_batch and max_batch ("pow2"),
  or max_batch alone ("max")."""
  if max_batch < 1:
    raise ValueError(f"max_batch must be >= 1, got {max_batch}")
  if pad not in PAD_MODES:
    raise ValueError(f"pad must be one of {PAD_MODES}, got {pad!r}")
  if pad == "max":
    return (max_batch,)
  return tuple(sorted({2**k for k in range(int(math.log2(max_batch)) + 1) if 2**k < max_batch} | {max_batch}))


def _describe(value: Any) -> str:
  if isinstance(value, np.ndarray):
    return f"shape {tuple(value.shape)} dtype {value.dtype}"
  if isinstance(value, np.generic):
    return f"a numpy scalar of dtype {value.dtype}"
  if isinstance(value, str):
    return f"str {value[:60]!r}"
  return f"{type(value).__name__} {str(value)[:60]}"


@dataclasses.dataclass(frozen=True)
class Frame:
  """One validated frame: per-camera arrays stacked in the policy's camera order.

  Attributes:
    images: uint8 (Ncam, H, W, 3).
    intrinsics: float32 (Ncam, 3, 3).
    extrinsics: float32 (Ncam, 4, 4).
    state: float32 (8,).
    depth: float32 (Ncam, H, W), or None where the policy reads no depth.
    text: the instruction text, or None.
    text_key: the key the text came under (prompt or language_instruction), or None.
    embedding: the instruction embedding float32 (D,), or None.
    is_first, infer: the flags of the request.
    seed: the request's seed, or None.
  """

  images: np.ndarray
  intrinsics: np.ndarray
  extrinsics: np.ndarray
  state: np.ndarray
  depth: np.ndarray | None
  text: str | None
  text_key: str | None
  embedding: np.ndarray | None
  is_first: bool
  infer: bool
  seed: int | None


@dataclasses.dataclass(frozen=True)
class FrameSpec:
  """What one wire frame must hold (module docstring); ``parse`` checks a decoded request."""

  cameras: tuple[str, ...]
  image_hw: tuple[int, int]
  state_dim: int
  text_dim: int
  depth: bool
  text: bool  # whether instruction text is accepted (embedded on the server)

  def keys(self) -> dict[str, str]:
    """Key -> 'dtype (shape)' of every observation key of one frame."""
    h, w = self.image_hw
    out = {}
    for cam in self.cameras:
      out[f"image_{cam}"] = f"uint8 ({h}, {w}, 3)"
      out[f"intrinsics_{cam}"] = "float32 (3, 3)"
      out[f"extrinsics_{cam}"] = "float32 (4, 4)"
      if self.depth:
        out[f"depth_{cam}"] = f"float32 ({h}, {w})"
    out["state"] = f"float32 ({self.state_dim},)"
    if self.text:
      for key in TEXT_KEYS:
        out[key] = "str"
    out[EMBEDDING_KEY] = f"float32 ({self.text_dim},)"
    out.update({"is_first": "bool", "seed": "int", "infer": "bool"})
    return out

  def _array(self, request, key: str, shape: tuple, kind: str, what: str) -> np.ndarray:
    if key not in request:
      raise BadRequest(f"observation: missing key {key!r}: expected {kind} {shape} ({what})")
    value = request[key]
    expected = f"{kind} {shape} ({what})"
    if isinstance(value, (list, tuple)) and kind != "uint8":
      try:
        value = np.asarray(value, np.float64)
      except (TypeError, ValueError):
        raise BadRequest(
          f"observation[{key!r}]: expected {expected}, got a list that is not numeric"
        ) from None
    if not isinstance(value, np.ndarray):
      raise BadRequest(f"observation[{key!r}]: expected {expected}, got {_describe(value)}")
    dtype_ok = (
      value.dtype == np.uint8
      if kind == "uint8"
      else np.issubdtype(value.dtype, np.floating) or np.issubdtype(value.dtype, np.integer)
    )
    if tuple(value.shape) != shape or not dtype_ok:
      hint = ""
      if key.startswith("image_") and value.ndim == 3 and tuple(value.shape[:2]) != shape[:2]:
        hint = "; resize the image to image_size (and scale K to match) on the client"
      raise BadRequest(f"observation[{key!r}]: expected {expected}, got {_describe(value)}{hint}")
    if kind != "uint8":
      value = value.astype(np.float32)
      if not np.all(np.isfinite(value)):
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(value))[0])
        raise BadRequest(
          f"observation[{key!r}]: expected finite {expected}, got {value[index]} at index {list(index)}"
        )
    return value

  def _flag(self, request, key: str, default: bool) -> bool:
    value = request.get(key, default)
    if isinstance(value, np.ndarray) and value.shape == ():
      value = value[()]
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
      return bool(value)
    raise BadRequest(f"observation[{key!r}]: expected bool, got {_describe(value)}")

  def parse(self, request: Any) -> Frame:
    """A decoded request -> Frame; BadRequest naming the key, expected and received otherwise."""
    if not isinstance(request, Mapping):
      raise BadRequest(f"request: expected a map of observation keys, got {_describe(request)}")
    known = self.keys()
    for key in request:
      if not isinstance(key, str):
        raise BadRequest(f"observation: keys must be str, got {_describe(key)}")
      if key in known:
        continue
      if key.startswith("observation/"):
        raise BadRequest(
          f"observation[{key!r}]: keys go without the 'observation/' prefix of the RLDS files "
          f"(send {key.split('/', 1)[1]!r})"
        )
      for prefix in ("image_", "intrinsics_", "extrinsics_", "depth_"):
        if key.startswith(prefix):
          camera = key[len(prefix) :]
          if camera in self.cameras and prefix == "depth_":
            raise BadRequest(f"observation[{key!r}]: this policy reads no depth (requires_depth is False)")
          raise BadRequest(
            f"observation[{key!r}]: unknown camera {camera!r}; this policy reads cameras "
            f"{list(self.cameras)} (keys {', '.join(f'{prefix}{c}' for c in self.cameras)})"
          )
      if key in TEXT_KEYS:
        raise BadRequest(
          f"observation[{key!r}]: this server embeds no instruction text (started with "
          f"--text_encoder=none); send {EMBEDDING_KEY!r} float32 ({self.text_dim},)"
        )
      raise BadRequest(f"observation[{key!r}]: unknown key; expected keys {sorted(known)}")
    h, w = self.image_hw
    images, intrinsics, extrinsics, depth = [], [], [], []
    for cam in self.cameras:
      images.append(self._array(request, f"image_{cam}", (h, w, 3), "uint8", "upright RGB image"))
      k = self._array(request, f"intrinsics_{cam}", (3, 3), "float32", f"OpenCV K of image_{cam}")
      e = self._array(request, f"extrinsics_{cam}", (4, 4), "float32", "world -> camera, OpenCV axes")
      try:
        geometry.check_camera(k, e, name=f"observation['intrinsics_{cam}'] / ['extrinsics_{cam}']")
      except ValueError as err:
        raise BadRequest(str(err)) from None
      intrinsics.append(k)
      extrinsics.append(e)
      if self.depth:
        depth.append(self._array(request, f"depth_{cam}", (h, w), "float32", "metres, camera z"))
    layout = ", ".join(f"{name} {n}" for name, n in STATE_LAYOUT)
    state = self._array(request, "state", (self.state_dim,), "float32", layout)
    infer = self._flag(request, "infer", True)
    text_key, text, embedding = self._instruction(request, infer)
    seed = request.get("seed")
    if seed is not None:
      if isinstance(seed, np.ndarray) and seed.shape == () and np.issubdtype(seed.dtype, np.integer):
        seed = seed[()]
      if (
        isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32
      ):
        raise BadRequest(f"observation['seed']: expected an int in [0, 2^32), got {_describe(seed)}")
      seed = int(seed)
    return Frame(
      images=np.stack(images),
      intrinsics=np.stack(intrinsics),
      extrinsics=np.stack(extrinsics),
      state=state,
      depth=np.stack(depth) if self.depth else None,
      text=text,
      text_key=text_key,
      embedding=embedding,
      is_first=self._flag(request, "is_first", False),
      infer=infer,
      seed=seed,
    )

  def _instruction(self, request, infer: bool) -> tuple[str | None, str | None, np.ndarray | None]:
    given = [k for k in (*TEXT_KEYS, EMBEDDING_KEY) if k in request]
    accepted = (f"{' or '.join(map(repr, TEXT_KEYS))} (str) or " if self.text else "") + (
      f"{EMBEDDING_KEY!r} float32 ({self.text_dim},)"
    )
    if len(given) > 1:
      raise BadRequest(f"observation: more than one instruction key {given}; expected one of {accepted}")
    if not given:
      if infer:
        raise BadRequest(f"observation: missing the instruction; expected {accepted}")
      return None, None, None
    key = given[0]
    if key == EMBEDDING_KEY:
      return None, None, self._array(request, key, (self.text_dim,), "float32", "frozen text-encoder output")
    value = request[key]
    if not isinstance(value, str):
      raise BadRequest(f"observation[{key!r}]: expected str (the instruction text), got {_describe(value)}")
    if not value.strip():
      raise BadRequest(
        f"observation[{key!r}]: expected a non-empty instruction str, got {value!r}; the text encoder "
        f"cannot embed an empty instruction"
      )
    return key, value, None


def frame_spec(policy, config, cameras=None, text: bool = True) -> FrameSpec:
  """The FrameSpec of a policy and its (train) config; ``cameras`` overrides config.data.cameras."""
  model = config.model
  names = tuple(cameras) if cameras else tuple(config.get("data", {}).get("cameras", ()) or ())
  if len(names) != model.num_cameras or not all(names) or len(set(names)) != len(names):
    raise ValueError(
      f"cameras: the checkpoint's config.data.cameras {list(names)} do not name its "
      f"config.model.num_cameras={model.num_cameras} cameras (distinct, non-empty); pass "
      f"--cameras=<name>[,<name>...] in the policy's camera order"
    )
  return FrameSpec(
    cameras=names,
    image_hw=tuple(int(n) for n in model.image_hw),
    state_dim=int(model.state_dim),
    text_dim=int(model.text_dim),
    depth=schema.DEPTH in tuple(policy.obs_keys),
    text=text,
  )


class _History:
  """The last T frames of one connection, oldest first, as the MJX evaluator keeps them."""

  def __init__(self, length: int):
    self.frames: collections.deque[Frame] = collections.deque(maxlen=length)

  def push(self, frame: Frame) -> None:
    if frame.is_first or not self.frames:
      self.frames.extend([frame] * self.frames.maxlen)  # no earlier frame exists yet
    else:
      self.frames.append(frame)

  def observation(self, embedding: np.ndarray, depth: bool) -> dict[str, np.ndarray]:
    """One row of the policy observation (no batch axis): images (T, Ncam, H, W, 3), intrinsics
    (T, Ncam, 3, 3), extrinsics (T, Ncam, 4, 4), state (T, 8), language_embedding (D,)[, depth]."""
    frames = list(self.frames)
    row = {
      schema.IMAGES: np.stack([f.images for f in frames]),
      schema.INTRINSICS: np.stack([f.intrinsics for f in frames]),
      schema.EXTRINSICS: np.stack([f.extrinsics for f in frames]),
      schema.STATE: np.stack([f.state for f in frames]),
      schema.LANGUAGE_EMBEDDING: np.asarray(embedding, np.float32),
    }
    if depth:
      row[schema.DEPTH] = np.stack([f.depth for f in frames])
    return row


@dataclasses.dataclass
class _Pending:
  row: dict[str, np.ndarray]
  stream: int
  index: int
  future: asyncio.Future
  enqueued: float


class PolicyServer:
  """A policy, its parameters and sampler behind the websocket protocol of the module docstring.

  Args:
    policy, params, config: what ``checkpoint.load_policy`` returns (config: the train config,
      whose ``model``, ``data.cameras`` and ``eval`` are read).
    sampler, num_inference_steps: default config.eval's (else config.model.diffusion's).
    max_batch, max_wait_ms, pad: batching (module docstring).
    seed: the server seed of ``request_key``.
    cameras: camera names in the policy's order; default config.data.cameras.
    text_encoder: "default" (the frozen MiniLM of vdp_jax.data.text), None (embeddings only), a
      directory, or an object with ``dim`` and ``embed(list[str]) -> (B, D)``.
    max_message_bytes: the websocket message limit; default 4 frames' size plus 1 MiB.
    keepalive_interval_s, keepalive_timeout_s: the keepalive pings (module docstring).
  """

  def __init__(
    self,
    policy,
    params,
    config,
    *,
    sampler: str | None = None,
    num_inference_steps: int | None = None,
    max_batch: int = 8,
    max_wait_ms: float = 5.0,
    pad: str = "pow2",
    seed: int = 0,
    cameras=None,
    text_encoder: Any = "default",
    max_message_bytes: int | None = None,
    keepalive_interval_s: float = 20.0,
    keepalive_timeout_s: float = 300.0,
  ):
    self.policy, self.params, self.config = policy, params, config
    evaluation = config.get("eval", {}) or {}
    diffusion = config.model.diffusion
    self.sampler = sampler or evaluation.get("sampler") or diffusion.sampler
    self.num_inference_steps = int(
      num_inference_steps or evaluation.get("num_inference_steps") or diffusion.num_inference_steps
    )
    if self.sampler not in ("ddpm", "ddim"):
      raise ValueError(f"sampler must be 'ddpm' or 'ddim', got {self.sampler!r}")
    self.batch_sizes = batch_sizes(max_batch, pad)
    self.max_batch, self.max_wait_ms, self.pad, self.seed = max_batch, float(max_wait_ms), pad, int(seed)
    self.encoder = _text_encoder(text_encoder)
    if self.encoder is not None and int(self.encoder.dim) != int(config.model.text_dim):
      raise ValueError(
        f"text encoder: embeds to {self.encoder.dim} dimensions, but the checkpoint's config.model.text_dim "
        f"is {config.model.text_dim}; serve with the encoder it was trained with (--text_encoder=DIR), or "
        f"with --text_encoder=none and send language_embedding ({config.model.text_dim},)"
      )
    self.spec = frame_spec(policy, config, cameras, text=self.encoder is not None)
    h, w = self.spec.image_hw
    frame_bytes = len(self.spec.cameras) * (h * w * 3 + 8 * (9 + 16) + (8 * h * w if self.spec.depth else 0))
    self.max_message_bytes = int(max_message_bytes or 4 * frame_bytes + _MESSAGE_SLACK_BYTES)
    if keepalive_interval_s <= 0 or keepalive_timeout_s <= 0:
      raise ValueError(
        f"keepalive: interval and timeout must be positive seconds, got {keepalive_interval_s} and "
        f"{keepalive_timeout_s}"
      )
    self.keepalive_interval_s, self.keepalive_timeout_s = float(keepalive_interval_s), float(keepalive_timeout_s)
    self._text_cache: dict[str, np.ndarray] = {}
    self._text_lock = threading.Lock()
    self._connections = itertools.count(1)
    base = jax.random.key(self.seed)

    def one(params, row, pair):
      key = jax.random.fold_in(jax.random.fold_in(base, pair[0]), pair[1])
      obs = jax.tree.map(lambda x: x[None], row)
      return policy.sample_actions(
        params, obs, key, num_steps=self.num_inference_steps, sampler=self.sampler
      )[0]

    # One key per row (vmap), so that a row's noise does not depend on the rows batched with it.
    self._sample = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    self.metadata = self._metadata()

  def _metadata(self) -> dict[str, Any]:
    c = self.config.model
    execute = (self.config.get("eval", {}) or {}).get("replan_every")
    return {
      "server": PROG,
      "method": str(c.get("method", "volumedp")),
      "cameras": list(self.spec.cameras),
      "image_size": list(self.spec.image_hw),
      "obs_horizon": int(c.obs_horizon),
      "requires_intrinsics": True,
      "requires_extrinsics": True,
      "requires_depth": self.spec.depth,
      "state_dim": int(c.state_dim),
      "state_layout": STATE_LAYOUT,
      "action_dim": int(c.action_dim),
      "action_layout": ACTION_LAYOUT,
      "gripper": GRIPPER,
      "action_horizon": int(c.action_horizon),
      "execute": int(execute) if execute else int(c.action_horizon),
      "instruction": {
        "text_keys": list(TEXT_KEYS) if self.encoder is not None else [],
        "embedding_key": EMBEDDING_KEY,
        "text_dim": int(c.text_dim),
        "text_embedded_on_server": self.encoder is not None,
      },
      "sampler": self.sampler,
      "num_inference_steps": self.num_inference_steps,
      "observation_keys": self.spec.keys(),
      "max_batch": self.max_batch,
      "batch_sizes": list(self.batch_sizes),
      "max_message_bytes": self.max_message_bytes,
      "seed": self.seed,
    }

  # ----------------------------------------------------------------------------- compute
  def sample_rows(
    self, rows: list[dict[str, np.ndarray]], keys: list[tuple[int, int]]
  ) -> tuple[np.ndarray, int]:
    """Action chunks (len(rows), Ha, 7) float32 for observation rows (no batch axis) and their
    (stream, index) key pairs, as one padded batch; returns (chunks, padded batch size)."""
    n = len(rows)
    size = next(s for s in self.batch_sizes if s >= n)
    rows = rows + [rows[0]] * (size - n)
    keys = list(keys) + [keys[0]] * (size - n)
    batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    actions = self._sample(self.params, batch, np.asarray(keys, np.uint32))
    return np.asarray(actions, np.float32)[:n], size

  def warmup(self) -> None:
    """Compiles the program of every batch size (and the text encoder's smallest)."""
    fake = self.policy.fake_obs(1)
    row = {k: v[0] for k, v in fake.items() if k in self.policy.obs_keys}
    for size in self.batch_sizes:
      self.sample_rows([row] * size, [(0, 0)] * size)
    if self.encoder is not None:
      self.embed("pick up the object")

  def embed(self, text: str, key: str = "prompt") -> tuple[np.ndarray, float]:
    """(embedding (D,) float32, milliseconds spent; 0 when cached) of the text sent under ``key``.
    Thread-safe; BadRequest naming the key when the encoder cannot embed the text."""
    with self._text_lock:
      cached = self._text_cache.get(text)
      if cached is not None:
        return cached, 0.0
      start = time.perf_counter()
      try:
        vector = np.asarray(self.encoder.embed([text]), np.float32)[0]
      except Exception as err:  # noqa: BLE001 (a bad request or client must not stop the server)
        raise BadRequest(
          f"observation[{key!r}]: the text encoder cannot embed {text[:60]!r}: {err}"
        ) from None
      if vector.shape != (self.spec.text_dim,) or not np.all(np.isfinite(vector)):
        raise BadRequest(
          f"observation[{key!r}]: the text encoder gave {_describe(vector)} (finite float32 "
          f"({self.spec.text_dim},) expected) for {text[:60]!r}"
        )
      self._text_cache[text] = vector
      return vector, (time.perf_counter() - start) * 1e3

  # ----------------------------------------------------------------------------- serving
  async def run(self, host: str, port: int, ready: Callable[[int], None] | None = None, stop=None) -> None:
    """Serves until ``stop`` (an asyncio.Event) is set, or forever; ``ready(port)`` once bound."""
    from websockets.asyncio import server as ws_server  # pylint: disable=import-outside-toplevel

    batcher = _Batcher(self)
    task = asyncio.ensure_future(batcher.loop())
    try:
      async with ws_server.serve(
        functools.partial(self._handle, batcher),
        host,
        port,
        max_size=self.max_message_bytes,
        compression=None,  # images: deflate costs time and gains little
        ping_interval=self.keepalive_interval_s,
        ping_timeout=self.keepalive_timeout_s,
      ) as server:
        bound = next(s.getsockname()[1] for s in server.sockets)
        if ready is not None:
          ready(bound)
        await (stop.wait() if stop is not None else asyncio.get_running_loop().create_future())
    finally:
      task.cancel()
      batcher.close()

  async def _handle(self, batcher: _Batcher, connection) -> None:
    from websockets.exceptions import ConnectionClosed  # pylint: disable=import-outside-toplevel

    stream = next(self._connections)
    history = _History(int(self.config.model.obs_horizon))
    index = 0
    pending: asyncio.Future | None = None
    batcher.connections += 1
    try:
      await connection.send(wire.packb(self.metadata))
      async for message in connection:
        received = time.perf_counter()
        if isinstance(message, str):
          await connection.send(
            "request: expected one binary msgpack frame (openpi-client's packb), got a text frame"
          )
          continue
        try:
          frame = self.spec.parse(_decode(message))
          embedding, embed_ms = frame.embedding, 0.0
          if frame.infer and embedding is None:
            embedding, embed_ms = await asyncio.to_thread(self.embed, frame.text, frame.text_key)
        except BadRequest as err:
          await connection.send(str(err))
          continue
        history.push(frame)
        prepare_ms = (time.perf_counter() - received) * 1e3 - embed_ms
        if not frame.infer:
          timing = {"prepare_ms": prepare_ms, "server_ms": (time.perf_counter() - received) * 1e3}
          await connection.send(wire.packb({"observed": True, "server_timing": timing}))
          continue
        key = (0, frame.seed) if frame.seed is not None else (stream, index)
        index += 1
        pending = asyncio.get_running_loop().create_future()
        batcher.submit(
          _Pending(history.observation(embedding, self.spec.depth), *key, pending, time.perf_counter())
        )
        try:
          actions, timing = await pending
        except Exception as err:  # noqa: BLE001 (a bad request or client must not stop the server)
          await connection.send(f"internal error while sampling actions: {type(err).__name__}: {err}")
          continue
        finally:
          pending = None
        timing.update(
          embed_ms=embed_ms, prepare_ms=prepare_ms, server_ms=(time.perf_counter() - received) * 1e3
        )
        reply = {"actions": actions, "request_key": list(key), "server_timing": timing}
        await connection.send(wire.packb(reply))
    except ConnectionClosed:
      pass  # the client went away; its request (if any) is dropped by the batcher
    finally:
      batcher.connections -= 1
      if pending is not None:
        pending.cancel()


def _decode(message: bytes) -> Any:
  try:
    return wire.unpackb(message)
  except Exception as err:  # noqa: BLE001 (a bad request or client must not stop the server)
    raise BadRequest(
      f"request: not a msgpack message in openpi-client's format ({type(err).__name__}: {err})"
    ) from None


class _Batcher:
  """Collects requests of all connections into batches (module docstring) on one worker thread."""

  def __init__(self, server: PolicyServer):
    self.server = server
    self.pending: collections.deque[_Pending] = collections.deque()
    self.wakeup = asyncio.Event()
    self.connections = 0  # open connections: when each has a request waiting, none is waited for
    # One worker: batches run one after another, while the event loop keeps receiving.
    self.executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vdp-serve-batch")

  def submit(self, item: _Pending) -> None:
    self.pending.append(item)
    self.wakeup.set()

  def close(self) -> None:
    self.executor.shutdown(wait=True, cancel_futures=True)

  async def _collect(self) -> list[_Pending]:
    while not self.pending:
      self.wakeup.clear()
      await self.wakeup.wait()
    deadline = time.perf_counter() + self.server.max_wait_ms / 1e3
    while len(self.pending) < min(self.server.max_batch, max(self.connections, 1)):
      remaining = deadline - time.perf_counter()
      if remaining <= 0:
        break
      self.wakeup.clear()
      try:
        await asyncio.wait_for(self.wakeup.wait(), remaining)
      except TimeoutError:
        break
    items = [self.pending.popleft() for _ in range(min(self.server.max_batch, len(self.pending)))]
    return [item for item in items if not item.future.done()]  # done: the client went away

  async def loop(self) -> None:
    loop = asyncio.get_running_loop()
    while True:
      items = await self._collect()
      if not items:
        continue
      start = time.perf_counter()
      try:
        actions, size = await loop.run_in_executor(
          self.executor, self.server.sample_rows, [i.row for i in items], [(i.stream, i.index) for i in items]
        )
      except Exception as err:  # noqa: BLE001 (a bad request or client must not stop the server)
        for item in items:
          if not item.future.done():
            item.future.set_exception(err)
        continue
      infer_ms = (time.perf_counter() - start) * 1e3
      for item, chunk in zip(items, actions):
        if not item.future.done():
          timing = {
            "queue_ms": (start - item.enqueued) * 1e3,
            "infer_ms": infer_ms,
            "batch_size": len(items),
            "padded_batch_size": size,
          }
          item.future.set_result((chunk, timing))


def _text_encoder(spec: Any):
  if spec is None or spec == "none":
    return None
  if not isinstance(spec, (str, os.PathLike)):
    return spec
  from vdp_jax.data import text  # pylint: disable=import-outside-toplevel

  return text.TextEncoder.from_directory(None if spec == "default" else spec)


class ServerThread:
  """A PolicyServer's event loop in a daemon thread (tests, benchmarks, notebooks).

  with ServerThread(server, port=0) as thread:   # port 0: a free port, then thread.port
    ...
  """

  def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
    self.server, self.host, self.port = server, host, port
    self._ready = threading.Event()
    self._loop: asyncio.AbstractEventLoop | None = None
    self._stop: asyncio.Event | None = None
    self._error: BaseException | None = None
    self._thread: threading.Thread | None = None

  def start(self, timeout_s: float = 60.0) -> ServerThread:
    def bound(port):
      self.port = port
      self._ready.set()

    async def main():
      self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
      await self.server.run(self.host, self.port, ready=bound, stop=self._stop)

    def target():
      try:
        asyncio.run(main())
      except BaseException as err:  # noqa: BLE001 (start() raises it in the caller)
        self._error = err
        self._ready.set()

    self._ready.clear()
    self._thread = threading.Thread(target=target, name="vdp-serve", daemon=True)
    self._thread.start()
    if not self._ready.wait(timeout_s) or self._error is not None:
      raise RuntimeError(f"{PROG}: the server did not start on {self.host}:{self.port}: {self._error!r}")
    return self

  def stop(self, timeout_s: float = 30.0) -> None:
    if self._loop is not None and self._thread is not None and self._thread.is_alive():
      self._loop.call_soon_threadsafe(self._stop.set)
      self._thread.join(timeout_s)

  def __enter__(self) -> Self:
    return self.start()

  def __exit__(self, *exc) -> None:
    self.stop()


# ----------------------------------------------------------------------------- command line
def define_flags(flag_values) -> None:
  from absl import flags  # pylint: disable=import-outside-toplevel

  fv = {"flag_values": flag_values}
  flags.DEFINE_string("checkpoint", None, "<workdir>/checkpoints (or one step's directory inside it)", **fv)
  flags.DEFINE_integer("step", None, "checkpoint step (default: the latest)", **fv)
  flags.DEFINE_string("host", "127.0.0.1", "address to listen on (0.0.0.0: every interface)", **fv)
  flags.DEFINE_integer("port", 8000, "port to listen on (0: a free one, printed)", **fv)
  flags.DEFINE_enum(
    "sampler", None, ["ddpm", "ddim"], "sampler (default: the checkpoint's config.eval.sampler)", **fv
  )
  flags.DEFINE_integer(
    "num_inference_steps", None, "sampling steps (default: config.eval.num_inference_steps)", **fv
  )
  flags.DEFINE_integer("max_batch", 8, "most requests sampled in one batch", **fv)
  flags.DEFINE_float("max_wait_ms", 5.0, "longest a request waits for others to batch with", **fv)
  flags.DEFINE_enum(
    "pad", "pow2", list(PAD_MODES), "pad a batch to the next power of two, or to max_batch", **fv
  )
  flags.DEFINE_integer("seed", 0, "server seed of the sampling noise (module docstring)", **fv)
  flags.DEFINE_list(
    "cameras", None, "camera names in the policy's order (default: config.data.cameras)", **fv
  )
  flags.DEFINE_string(
    "text_encoder", "default", "'default' (bundled MiniLM), 'none' (embeddings only) or a directory", **fv
  )
  flags.DEFINE_integer("max_message_bytes", None, "websocket message limit (default: 4 frames + 1 MiB)", **fv)
  flags.DEFINE_float(
    "keepalive_timeout_s", 300.0, "close a connection whose keepalive pong is this late (module docstring)", **fv
  )
  flags.DEFINE_boolean("warmup", True, "compile every batch size before listening", **fv)


def run(args: types.SimpleNamespace) -> int:
  """Loads the checkpoint, compiles, and serves until interrupted."""
  if not args.checkpoint:
    cli.usage_error(PROG, "--checkpoint is required (<workdir>/checkpoints)")
  from vdp_jax import checkpoint  # pylint: disable=import-outside-toplevel

  try:
    policy, params, config = checkpoint.load_policy(args.checkpoint, step=args.step)
  except (FileNotFoundError, ValueError) as err:
    cli.usage_error(PROG, f"--checkpoint {args.checkpoint}: {_one_line(err)}")
  try:
    server = PolicyServer(
      policy,
      params,
      config,
      sampler=args.sampler,
      num_inference_steps=args.num_inference_steps,
      max_batch=args.max_batch,
      max_wait_ms=args.max_wait_ms,
      pad=args.pad,
      seed=args.seed,
      cameras=args.cameras,
      text_encoder=args.text_encoder,
      max_message_bytes=args.max_message_bytes,
      keepalive_timeout_s=args.keepalive_timeout_s,
    )
  except (FileNotFoundError, ValueError) as err:
    cli.usage_error(PROG, _one_line(err))
  if args.warmup:
    server.warmup()

  def ready(port):
    meta = server.metadata
    print(
      f"{PROG}: serving {meta['method']} from {args.checkpoint} on ws://{args.host}:{port} "
      f"(cameras {meta['cameras']}, image {tuple(meta['image_size'])}, {server.sampler} "
      f"{server.num_inference_steps} steps, batch sizes {list(server.batch_sizes)})",
      flush=True,
    )

  async def main():
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
      loop.add_signal_handler(sig, stop.set)
    await server.run(args.host, args.port, ready=ready, stop=stop)

  asyncio.run(main())
  return 0


def _one_line(err: Exception) -> str:
  return " ".join(str(err).split())


def main(argv=None) -> int:
  return run(cli.parse(define_flags, argv, prog=PROG, doc=__doc__))


if __name__ == "__main__":
  cli.run_app(define_flags, run, prog=PROG, doc=__doc__)
