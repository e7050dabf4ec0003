"""vdp_jax.serve: the wire format (against openpi-client's own, in its own venv), batching, error
replies, disconnects, oversize messages, reconnection; one tiny server shared by the module."""

import json
import pathlib
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import policy_reference
import pytest
from websockets.sync import client as ws_client

from vdp_jax import checkpoint, presets, serve, serve_client, wire
from vdp_jax.data import schema
from vdp_jax.models import make_policy

REPO = pathlib.Path(__file__).resolve().parents[1]
CAMERA = "front"
NORM_STATS = {
  "action": {"min": [-0.05] * 6 + [-1.0], "max": [0.05] * 6 + [1.0]},
  "state": {"min": [-0.5] * 8, "max": [0.5] * 8},
}
PROMPT = "put the cube on the plate"


def make_checkpoint(directory: pathlib.Path) -> pathlib.Path:
  """A tiny VolumeDP checkpoint (random parameters, no training) with one camera named 'front'."""
  config = presets.train_config("tiny")
  config.data.cameras = (CAMERA,)
  policy = make_policy(config.model)
  params = policy_reference.params_for(policy)
  ckpt = checkpoint.Checkpointer(directory, keep_best=0, async_save=False)
  ckpt.save(1, {"step": jnp.int32(1), "params": params, "ema_params": params}, config, NORM_STATS)
  ckpt.close()
  return directory


def frame(policy, draw: int, **extra) -> dict:
  """One wire frame (RLDS step keys) drawn like Policy.fake_obs(seed=draw)."""
  obs = policy.fake_obs(1, draw)
  out = {
    f"image_{CAMERA}": obs[schema.IMAGES][0, 0, 0],
    f"intrinsics_{CAMERA}": obs[schema.INTRINSICS][0, 0, 0],
    f"extrinsics_{CAMERA}": obs[schema.EXTRINSICS][0, 0, 0],
    "state": obs[schema.STATE][0, 0],
  }
  out.update(extra)
  return out


def stacked(frames: list[dict], embedding: np.ndarray) -> dict:
  """The batch-1 policy observation of frames (oldest first), as the MJX evaluator stacks them."""
  return {
    schema.IMAGES: np.stack([f[f"image_{CAMERA}"] for f in frames])[None, :, None],
    schema.INTRINSICS: np.stack([f[f"intrinsics_{CAMERA}"] for f in frames])[None, :, None],
    schema.EXTRINSICS: np.stack([f[f"extrinsics_{CAMERA}"] for f in frames])[None, :, None],
    schema.STATE: np.stack([f["state"] for f in frames])[None],
    schema.LANGUAGE_EMBEDDING: np.asarray(embedding, np.float32)[None],
  }


@pytest.fixture(scope="module")
def served(tmp_path_factory):
  directory = make_checkpoint(tmp_path_factory.mktemp("serve") / "checkpoints")
  policy, params, config = checkpoint.load_policy(directory)
  # One compiled program (pad="max"); a wait long enough that concurrent test clients meet.
  server = serve.PolicyServer(
    policy, params, config, sampler="ddim", num_inference_steps=3, max_batch=4, max_wait_ms=30, pad="max"
  )
  server.warmup()
  with serve.ServerThread(server) as thread:
    yield server, thread, directory


def reference(server, frames, stream, index, embedding=None):
  """The in-process chunk (Ha, 7) of the same observation and key."""
  if embedding is None:
    embedding = server.embed(PROMPT)[0]
  obs = jax.tree.map(jnp.asarray, stacked(frames, embedding))
  key = serve.request_key(server.seed, stream, index)
  out = server.policy.sample_actions(
    server.params, obs, key, num_steps=server.num_inference_steps, sampler=server.sampler
  )
  return np.asarray(out)[0]


def test_wire_round_trip_and_format():
  """Arrays travel as openpi-client's {__ndarray__, data, dtype, shape} maps; decoded arrays are
  read-only; object arrays are refused."""
  obs = {
    "a": np.arange(6, dtype=np.float32).reshape(2, 3),
    "b": np.uint8(7),
    "s": "text",
    "n": [1, 2.5, None],
  }
  data = wire.packb(obs)
  back = wire.unpackb(data)
  np.testing.assert_array_equal(back["a"], obs["a"])
  assert back["a"].dtype == np.float32 and not back["a"].flags.writeable
  assert (
    back["b"] == 7 and back["b"].dtype == np.uint8 and back["s"] == "text" and back["n"] == [1, 2.5, None]
  )
  import msgpack

  raw = msgpack.unpackb(data)
  assert raw["a"] == {b"__ndarray__": True, b"data": obs["a"].tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
  with pytest.raises(ValueError, match="unsupported dtype object"):
    wire.packb({"x": np.array([None], dtype=object)})


def test_metadata_describes_the_policy(served):
  server, thread, _ = served
  with serve_client.Client(port=thread.port) as client:
    meta = client.metadata
  assert meta == server.metadata
  assert meta["method"] == "volumedp" and meta["cameras"] == [CAMERA] and meta["image_size"] == [32, 32]
  assert meta["obs_horizon"] == 2 and meta["requires_intrinsics"] and meta["requires_extrinsics"]
  assert meta["state_dim"] == 8 and sum(n for _, n in meta["state_layout"]) == 8
  assert meta["action_dim"] == 7 and meta["gripper"] == {"open": -1.0, "close": 1.0}
  assert meta["action_horizon"] == 8 and meta["execute"] == 8 and meta["sampler"] == "ddim"
  assert meta["instruction"]["text_dim"] == 384 and meta["instruction"]["text_embedded_on_server"]
  assert meta["observation_keys"][f"image_{CAMERA}"] == "uint8 (32, 32, 3)"
  assert meta["batch_sizes"] == [4]


def test_history_observe_only_seed_and_text_match_in_process(served):
  """The first frame fills the history; infer=False frames enter it; a seed fixes the noise; text
  and its embedding give the same chunk; each equals policy.sample_actions in process."""
  server, thread, _ = served
  policy = server.policy
  a, b, c = (frame(policy, s) for s in (1, 2, 3))
  with serve_client.Client(port=thread.port) as client:
    first = client.infer({**a, "prompt": PROMPT, "is_first": True})
    stream, index = first["request_key"]
    assert stream >= 1 and index == 0  # connection number, request number
    np.testing.assert_allclose(first["actions"], reference(server, [a, a], stream, index), atol=1e-5)
    assert client.infer({**b, "infer": False})["observed"]
    reply = client.infer({**c, "prompt": PROMPT, "seed": 11})
    np.testing.assert_allclose(reply["actions"], reference(server, [b, c], 0, 11), atol=1e-5)
    assert reply["server_timing"]["embed_ms"] == 0.0  # cached
    embedding = server.embed(PROMPT)[0]
    again = client.infer({**c, "language_embedding": embedding, "seed": 11, "is_first": True})
    np.testing.assert_allclose(again["actions"], reference(server, [c, c], 0, 11), atol=1e-5)
    assert again["actions"].shape == (8, 7) and again["actions"].dtype == np.float32


def test_concurrent_clients_are_batched(served):
  server, thread, _ = served
  clients = [serve_client.Client(port=thread.port) for _ in range(4)]
  barrier = threading.Barrier(len(clients))
  timings = []

  def work(i, client):
    barrier.wait()
    for step in range(3):
      reply = client.infer({**frame(server.policy, i), "prompt": PROMPT, "is_first": step == 0, "seed": i})
      assert reply["actions"].shape == (8, 7) and np.all(np.isfinite(reply["actions"]))
      timings.append(reply["server_timing"])

  threads = [threading.Thread(target=work, args=(i, c)) for i, c in enumerate(clients)]
  for t in threads:
    t.start()
  for t in threads:
    t.join(60)
  for c in clients:
    c.close()
  assert len(timings) == 12
  assert max(t["batch_size"] for t in timings) > 1
  assert all(t["padded_batch_size"] == 4 and t["infer_ms"] > 0 and t["queue_ms"] >= 0 for t in timings)


def bad_cases(policy):
  good = frame(policy, 5, prompt=PROMPT)
  wrong_size = np.zeros((16, 16, 3), np.uint8)
  nan_state = good["state"].copy()
  nan_state[3] = np.nan
  without = lambda key: {k: v for k, v in good.items() if k != key}
  return [
    (without(f"intrinsics_{CAMERA}"), [f"missing key 'intrinsics_{CAMERA}'", "float32 (3, 3)"]),
    (without(f"extrinsics_{CAMERA}"), [f"missing key 'extrinsics_{CAMERA}'", "float32 (4, 4)"]),
    (
      {**good, f"image_{CAMERA}": wrong_size},
      [f"'image_{CAMERA}'", "uint8 (32, 32, 3)", "got shape (16, 16, 3) dtype uint8"],
    ),
    (
      {**good, f"image_{CAMERA}": good[f"image_{CAMERA}"].astype(np.float32)},
      [f"'image_{CAMERA}'", "uint8 (32, 32, 3)", "dtype float32"],
    ),
    ({**good, "state": nan_state}, ["'state'", "finite float32 (8,)", "nan at index [3]"]),
    ({**good, "state": good["state"][:7]}, ["'state'", "float32 (8,)", "got shape (7,)"]),
    (
      {**good, "image_left": good[f"image_{CAMERA}"]},
      ["'image_left'", "unknown camera 'left'", f"['{CAMERA}']"],
    ),
    (without("state"), ["missing key 'state'"]),
    (
      {**good, "observation/state": good["state"]},
      ["'observation/state'", "without the 'observation/' prefix"],
    ),
    ({**good, "prompt": ""}, ["'prompt'", "non-empty instruction str", "got ''"]),
    ({**good, "prompt": 3}, ["'prompt'", "expected str", "got int 3"]),
    (without("prompt"), ["missing the instruction", "'prompt'", "'language_embedding' float32 (384,)"]),
    (
      {**without("prompt"), "language_embedding": np.zeros(16, np.float32)},
      ["'language_embedding'", "float32 (384,)", "got shape (16,)"],
    ),
    ({**good, "language_embedding": np.zeros(384, np.float32)}, ["more than one instruction key"]),
    (
      {**good, f"intrinsics_{CAMERA}": good[f"intrinsics_{CAMERA}"].T.copy()},
      [f"'intrinsics_{CAMERA}'", "last row"],
    ),
    ({**good, "is_first": "yes"}, ["'is_first'", "expected bool", "got str 'yes'"]),
    ({**good, "seed": -1}, ["'seed'", "[0, 2^32)"]),
    ({**good, "speed": 1}, ["'speed'", "unknown key"]),
  ]


def test_bad_input_gets_an_error_reply_and_the_connection_stays_open(served):
  server, thread, _ = served
  with serve_client.Client(port=thread.port) as client:
    for request, expected in bad_cases(server.policy):
      with pytest.raises(serve_client.ServerError) as err:
        client.infer(request)
      for text in expected:
        assert text in str(err.value), (text, str(err.value))
    with pytest.raises(serve_client.ServerError, match="not a msgpack message"):
      client._round_trip(b"\xc1")  # pylint: disable=protected-access
    with pytest.raises(serve_client.ServerError, match="expected one binary msgpack frame"):
      client._round_trip("text")  # pylint: disable=protected-access
    reply = client.infer(frame(server.policy, 5, prompt=PROMPT))
    assert reply["actions"].shape == (8, 7)
    assert client.reconnects == 0


def test_disconnect_mid_request_does_not_break_the_batcher(served):
  server, thread, _ = served
  for _ in range(3):
    with ws_client.connect(f"ws://127.0.0.1:{thread.port}", compression=None, max_size=None) as conn:
      conn.recv()
      conn.send(wire.packb(frame(server.policy, 6, prompt=PROMPT)))
    # closed before the reply
  with serve_client.Client(port=thread.port) as client:
    assert client.infer(frame(server.policy, 6, prompt=PROMPT))["actions"].shape == (8, 7)


def test_oversize_message_is_refused_with_a_close_reason(served):
  server, thread, _ = served
  from websockets.exceptions import ConnectionClosed

  with ws_client.connect(f"ws://127.0.0.1:{thread.port}", compression=None, max_size=None) as conn:
    conn.recv()
    conn.send(b"\0" * (server.max_message_bytes + 1))
    with pytest.raises(ConnectionClosed) as err:
      conn.recv()
  close = err.value.rcvd
  assert close.code == 1009 and f"exceeds limit of {server.max_message_bytes} bytes" in close.reason
  with serve_client.Client(port=thread.port) as client:  # the server still serves
    assert client.infer(frame(server.policy, 6, prompt=PROMPT))["actions"].shape == (8, 7)


def stalled_request(port: int, policy, stall_s: float):
  """Connects, then blocks its own event loop for ``stall_s`` (no pong can go out, as in a
  client holding the GIL while it builds a scene), then asks for one chunk; returns the reply."""
  import asyncio  # pylint: disable=import-outside-toplevel

  from websockets.asyncio import client as ws_async  # pylint: disable=import-outside-toplevel

  async def go():
    async with ws_async.connect(
      f"ws://127.0.0.1:{port}", compression=None, max_size=None, ping_interval=None
    ) as conn:
      await conn.recv()
      time.sleep(stall_s)
      await conn.send(wire.packb(frame(policy, 8, prompt=PROMPT)))
      return wire.unpackb(await conn.recv())

  return asyncio.run(go())


def test_keepalive_tolerates_a_stalled_client_within_its_timeout(served):
  """Pings every 0.1 s: a client stalled for 1 s is kept with a 10 s pong timeout and answered,
  and dropped with code 1011 with a 0.3 s one."""
  import copy  # pylint: disable=import-outside-toplevel

  from websockets.exceptions import ConnectionClosed  # pylint: disable=import-outside-toplevel

  server, _, _ = served
  patient = copy.copy(server)
  patient.keepalive_interval_s, patient.keepalive_timeout_s = 0.1, 10.0
  with serve.ServerThread(patient) as thread:
    assert stalled_request(thread.port, server.policy, 1.0)["actions"].shape == (8, 7)
  strict = copy.copy(server)
  strict.keepalive_interval_s, strict.keepalive_timeout_s = 0.1, 0.3
  with serve.ServerThread(strict) as thread:
    with pytest.raises(ConnectionClosed) as err:
      stalled_request(thread.port, server.policy, 1.0)
  assert err.value.rcvd is not None and err.value.rcvd.code == 1011
  with pytest.raises(ValueError, match="keepalive"):
    serve.PolicyServer(server.policy, server.params, server.config, text_encoder=None, keepalive_timeout_s=0)


def test_client_reconnects_with_backoff_after_a_server_restart(served):
  server = served[0]
  first = serve.ServerThread(server).start()
  port = first.port
  client = serve_client.Client(port=port, timeout_s=20)
  assert client.infer(frame(server.policy, 7, prompt=PROMPT, seed=3))["actions"].shape == (8, 7)
  first.stop()
  restarted = {}

  def restart():
    time.sleep(0.5)  # the client meets refused connections meanwhile
    restarted["thread"] = serve.ServerThread(server, port=port).start()

  helper = threading.Thread(target=restart)
  helper.start()
  try:
    reply = client.infer(frame(server.policy, 7, prompt=PROMPT, seed=3))
    assert reply["actions"].shape == (8, 7) and client.reconnects == 1 and client.attempts > 1
  finally:
    helper.join()
    client.close()
    restarted["thread"].stop()
  with pytest.raises(ConnectionError, match="no policy server after"):
    serve_client.connect(f"ws://127.0.0.1:{port}", timeout_s=0.3)


def test_missing_or_wrong_checkpoint_exits_2_with_one_line(capsys):
  result = subprocess.run(
    [sys.executable, "-m", "vdp_jax.serve", "--checkpoint=/nonexistent/checkpoints"],
    check=False,
    capture_output=True,
    text=True,
    cwd=REPO,
    timeout=120,
  )
  assert result.returncode == 2, result.stderr
  assert result.stderr.strip() == (
    "vdp_jax.serve: bad command line: --checkpoint /nonexistent/checkpoints: checkpoint directory "
    "/nonexistent/checkpoints does not exist"
  )
  with pytest.raises(SystemExit) as exit_:
    serve.main([f"--checkpoint={REPO / 'docs'}"])  # a directory, not a checkpoint
  assert exit_.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "no checkpoint in" in err


def test_text_encoder_width_must_match(served):
  server = served[0]

  class Narrow:
    dim = 16

  with pytest.raises(ValueError, match="embeds to 16 dimensions.*text_dim is 384"):
    serve.PolicyServer(server.policy, server.params, server.config, text_encoder=Narrow())


def test_openpi_client_runs_unchanged(served, tmp_path):
  """openpi-client 0.1.2 (its own venv, numpy < 2): metadata, two episodes through
  WebsocketClientPolicy and ActionChunkBroker, an error reply as RuntimeError naming the key, the
  same bytes from its msgpack_numpy as from vdp_jax.wire, and the in-process chunk for a seed."""
  server, thread, _ = served
  made = subprocess.run(
    ["bash", str(REPO / "clients" / "openpi_compat.sh")],
    check=False,
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert made.returncode == 0, made.stderr[-2000:]
  python = made.stdout.strip().splitlines()[-1]
  frames = [frame(server.policy, s) for s in range(4)]
  np.savez(tmp_path / "frames.npz", **{f"{i}/{k}": v for i, f in enumerate(frames) for k, v in f.items()})
  script = tmp_path / "client.py"
  script.write_text(OPENPI_SCRIPT)
  run = subprocess.run(
    [python, str(script), str(thread.port), str(tmp_path)],
    check=False,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
  out = json.loads((tmp_path / "out.json").read_text())
  assert out["metadata"] == json.loads(json.dumps(server.metadata))
  assert (
    "image_front" in out["error"]
    and "uint8 (32, 32, 3)" in out["error"]
    and out["error"].startswith("Error in inference server")
  )
  their_bytes = (tmp_path / "packed.bin").read_bytes()
  ours = wire.packb(dict(frames[0], prompt=PROMPT))
  assert their_bytes == ours
  result = np.load(tmp_path / "actions.npz")
  chunks = result["chunks"]  # (2 episodes, 3 steps, Ha, 7) from WebsocketClientPolicy.infer
  assert chunks.shape == (2, 3, 8, 7) and np.all(np.isfinite(chunks))
  # The broker asks at steps 0 and execute (8), sending only those frames (seed 50 + step).
  rows, f = result["broker"], frames
  assert rows.shape == (10, 7)
  np.testing.assert_allclose(rows[:8], reference(server, [f[0], f[0]], 0, 50), atol=1e-5)
  np.testing.assert_allclose(rows[8:], reference(server, [f[0], f[8 % 4]], 0, 58)[:2], atol=1e-5)
  np.testing.assert_allclose(result["seeded"], reference(server, [f[0], f[0]], 0, 99), atol=1e-5)


OPENPI_SCRIPT = r"""
import json, sys
import numpy as np
from openpi_client import action_chunk_broker, msgpack_numpy, websocket_client_policy

port, out = int(sys.argv[1]), sys.argv[2]
data = np.load(f"{out}/frames.npz")
frames = [{k.split("/", 1)[1]: data[k] for k in data.files if k.startswith(f"{i}/")} for i in range(4)]
prompt = "put the cube on the plate"
with open(f"{out}/packed.bin", "wb") as f:
  f.write(msgpack_numpy.packb(dict(frames[0], prompt=prompt)))
policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
meta = policy.get_server_metadata()
chunks = []
for episode in range(2):
  per_episode = []
  for step in range(3):
    obs = dict(frames[step + episode], prompt=prompt, is_first=step == 0, seed=10 * episode + step)
    reply = policy.infer(obs)
    assert reply["actions"].shape == (meta["action_horizon"], 7), reply["actions"].shape
    assert isinstance(reply["server_timing"]["infer_ms"], float)
    per_episode.append(reply["actions"])
  chunks.append(per_episode)
broker = action_chunk_broker.ActionChunkBroker(policy, meta["execute"])
broker_rows = []
for step in range(meta["execute"] + 2):
  obs = dict(frames[step % 4], prompt=prompt, is_first=step == 0, seed=50 + step)
  broker_rows.append(broker.infer(obs)["actions"])
  assert broker_rows[-1].shape == (7,)
bad = dict(frames[0], prompt=prompt, image_front=np.zeros((8, 8, 3), np.uint8))
try:
  policy.infer(bad)
  error = None
except RuntimeError as err:
  error = str(err)
seeded = policy.infer(dict(frames[0], prompt=prompt, is_first=True, seed=99))["actions"]
np.savez(f"{out}/actions.npz", chunks=np.array(chunks), broker=np.array(broker_rows), seeded=seeded)
with open(f"{out}/out.json", "w") as f:
  json.dump({"metadata": meta, "error": error}, f)
"""
