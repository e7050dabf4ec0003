"""The robosuite / LIBERO client (clients/libero) in its own environment, made by its install script:
its observation matches the LIBERO converter's and lands the end effector on the gripper, its
actions move the Panda as the schema says, and it runs episodes against vdp_jax.serve."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vdp_jax import geometry
from vdp_jax.convert import libero

REPO = pathlib.Path(__file__).resolve().parents[1]
INSTALL = REPO / "clients" / "libero" / "install.sh"
CAMERAS = ("agentview", "wrist")


@pytest.fixture(scope="module")
def client_python() -> str:
  """The client environment's python; the test fails (never skips) when it cannot be made."""
  proc = subprocess.run(["bash", str(INSTALL)], capture_output=True, text=True, timeout=1800, check=False)
  if proc.returncode != 0:
    pytest.fail(f"{INSTALL} failed (exit {proc.returncode}); its stderr ends:\n{proc.stderr[-3000:]}")
  return proc.stdout.strip().splitlines()[-1]


def run_client(python: str, code: str, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
  env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
  for key in ("PYTHONPATH", "JAX_PLATFORMS", "VIRTUAL_ENV"):
    env.pop(key, None)
  return subprocess.run(
    [python, "-c", textwrap.dedent(code), *args],
    capture_output=True,
    text=True,
    timeout=timeout,
    env=env,
    check=False,
  )


def last_json(proc: subprocess.CompletedProcess):
  assert proc.returncode == 0, f"client process failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}"
  return json.loads(proc.stdout.strip().splitlines()[-1])


OBSERVATION = """
import json, sys
import numpy as np, robosuite
from vdp_libero_client import observation, rollout
size = int(sys.argv[1])
env = rollout.make_robosuite_env("Lift", (128, 128), ["agentview", "robot0_eye_in_hand"])
np.random.seed(0)
obs = env.reset()
model = env.sim.model
gripper_geoms = [i for i in range(model.ngeom) if (model.geom_id2name(i) or "").startswith("gripper0_")]
out = {"xml": env.sim.model.get_xml(), "poses": []}
rng = np.random.default_rng(0)
for pose in range(4):
  # Moves the arm elsewhere with the fingers closed: open, the grip site lies in the gap between them.
  for _ in range(8):
    obs, _, _, _ = env.step(np.concatenate([rng.uniform(-1.0, 1.0, 3), np.zeros(3), [1.0]]))
  frame = observation.build_frame(obs, env.sim, ["agentview", "wrist"], (size, size))
  seg = env.sim.render(width=128, height=128, camera_name="agentview", segmentation=True)[::-1]
  geom_ids = np.where(seg[..., 0] == 5, seg[..., 1], -1)  # mjOBJ_GEOM = 5
  site = env.sim.data.site_xpos[model.site_name2id("gripper0_grip_site")]
  cams = {c: [a.tolist() if hasattr(a, "tolist") else a for a in observation.camera_pose(env.sim, c)]
          for c in ("agentview", "robot0_eye_in_hand")}
  out["poses"].append({
    "frame": {k: v.tolist() for k, v in frame.items()},
    "eef_pos": obs["robot0_eef_pos"].tolist(), "eef_quat": obs["robot0_eef_quat"].tolist(),
    "site": site.tolist(), "gripper_mask": np.isin(geom_ids, gripper_geoms).tolist(),
    "cameras": cams,
  })
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def observed(client_python):
  return last_json(run_client(client_python, OBSERVATION, "64"))


def test_observation_matches_the_converter(observed):
  """K, E and state equal what vdp_jax.convert.libero makes of the same scene: K from fovy at the
  rendered size then resized, agentview E from the scene XML, wrist E from the end-effector pose
  and the XML's hand -> camera offset, state with the quat as axis-angle."""
  cams = libero.scene_cameras(observed["xml"], "robosuite Lift")
  for pose in observed["poses"]:
    frame = {k: np.asarray(v) for k, v in pose["frame"].items()}
    for name, fovy in (("agentview", cams["agentview_fovy"]), ("wrist", cams["eye_in_hand_fovy"])):
      K = geometry.resize_intrinsics(geometry.fovy_intrinsics(fovy, (128, 128)), (128, 128), (64, 64))
      np.testing.assert_allclose(frame[f"intrinsics_{name}"], K, rtol=1e-6)
      assert frame[f"image_{name}"].shape == (64, 64, 3)
    np.testing.assert_allclose(frame["extrinsics_agentview"], cams["agentview_extrinsics"], atol=1e-5)
    position, rotation, _ = pose["cameras"]["agentview"]
    np.testing.assert_allclose(
      frame["extrinsics_agentview"], geometry.mujoco_camera_extrinsics(position, rotation), atol=1e-5
    )
    state = frame["state"]
    np.testing.assert_allclose(state[:3], pose["eef_pos"], atol=1e-6)
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(
      Rotation.from_rotvec(state[3:6]).as_matrix(),
      Rotation.from_quat(pose["eef_quat"]).as_matrix(),
      atol=1e-5,
    )
    wrist = libero.eye_in_hand_extrinsics(state[None, :3], state[None, 3:6], cams["eye_in_hand_offset"])[0]
    np.testing.assert_allclose(frame["extrinsics_wrist"], wrist, atol=1e-4)


def test_end_effector_projects_onto_the_gripper(observed):
  """The eef, projected with the frame's agentview K/E, lands on the projected grip site and on
  gripper pixels of the rendered segmentation (the converters' marker test, live)."""
  for pose in observed["poses"]:
    frame = {k: np.asarray(v) for k, v in pose["frame"].items()}
    K128 = geometry.resize_intrinsics(frame["intrinsics_agentview"], (64, 64), (128, 128))
    E = frame["extrinsics_agentview"]
    camera = np.asarray(pose["eef_pos"]) @ E[:3, :3].T + E[:3, 3]
    assert camera[2] > 0.1  # in front of the camera
    uvw = camera @ K128.T
    u, v = uvw[:2] / uvw[2]
    site = np.asarray(pose["site"]) @ E[:3, :3].T + E[:3, 3]
    site_uv = (site @ K128.T)[:2] / (site @ K128.T)[2]
    assert np.hypot(u - site_uv[0], v - site_uv[1]) < 0.5
    assert 0 <= u < 128 and 0 <= v < 128
    mask = np.asarray(pose["gripper_mask"])
    rows, cols = np.nonzero(mask)
    nearest = np.hypot(cols + 0.5 - u, rows + 0.5 - v).min()  # pixel centres at +0.5
    assert nearest < 2.0, f"eef pixel ({u:.1f}, {v:.1f}): nearest gripper pixel {nearest:.1f} px away"
    row, col = int(v), int(u)
    window = mask[max(0, row - 2) : row + 3, max(0, col - 2) : col + 3]
    assert window.mean() > 0.4, (
      f"eef pixel ({u:.1f}, {v:.1f}): gripper in {window.mean():.0%} of the 5x5 around it"
    )
    # A point 10 cm to the side of the eef is off the gripper: the check can fail.
    side = (np.asarray(pose["eef_pos"]) + [0.0, 0.1, 0.0]) @ E[:3, :3].T + E[:3, 3]
    su, sv = (side @ K128.T)[:2] / (side @ K128.T)[2]
    assert np.hypot(cols + 0.5 - su, rows + 0.5 - sv).min() > 2.0


ACTIONS = """
import json
import numpy as np
from vdp_libero_client import rollout
env = rollout.make_robosuite_env("Lift", (32, 32), ["agentview"])
np.random.seed(0)
obs = env.reset()
for _ in range(10):
  obs, _, _, _ = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
out = {"start": obs["robot0_eef_pos"].tolist(), "fingers_open": obs["robot0_gripper_qpos"].tolist()}
meta = {"gripper": {"open": -1.0, "close": 1.0}}
for _ in range(10):
  obs, _, _, _ = env.step(rollout.to_env_action(np.array([0.5, 0, 0, 0, 0, 0, -1.0]), meta))
out["moved"] = obs["robot0_eef_pos"].tolist()
for _ in range(15):
  obs, _, _, _ = env.step(rollout.to_env_action(np.array([0, 0, 0, 0, 0, 0, 1.0]), meta))
out["fingers_closed"] = obs["robot0_gripper_qpos"].tolist()
print(json.dumps(out))
"""


def test_action_semantics(client_python):
  """+x moves the end effector +x in the world; the schema's close value (+1) closes the fingers."""
  out = last_json(run_client(client_python, ACTIONS))
  delta = np.subtract(out["moved"], out["start"])
  assert delta[0] > 0.03 and abs(delta[1]) < 0.3 * delta[0] and abs(delta[2]) < 0.3 * delta[0], delta
  opened, closed = np.asarray(out["fingers_open"]), np.asarray(out["fingers_closed"])
  assert opened[0] - opened[1] > 0.05  # finger joints: +q and -q when open
  assert closed[0] - closed[1] < opened[0] - opened[1] - 0.02, (opened, closed)


def test_suite_without_libero_says_what_is_missing(client_python, tmp_path):
  """No LIBERO here: exit 2, one line naming the package and how to install it, nothing written."""
  out = tmp_path / "out"
  proc = run_client(
    client_python,
    "import sys; from vdp_libero_client.__main__ import main; sys.exit(main())",
    "--suite=libero_spatial",
    f"--out={out}",
    "--port=1",
  )
  assert proc.returncode == 2, proc.stderr
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and "libero" in lines[0] and "pip install" in lines[0] and "assets" in lines[0], (
    lines
  )
  assert not out.exists()


def make_checkpoint(directory: pathlib.Path) -> pathlib.Path:
  """A checkpoint trained for two steps on converter-made LIBERO-layout data: LIBERO HDF5 demos
  (tests/data/libero_fixture.py) -> `vdp_jax.convert libero` -> `vdp_jax.train` with
  configs/libero.py's smoke variant and both LIBERO cameras. Returns its checkpoints directory."""
  from libero_fixture import make_demo, write_libero_hdf5

  from vdp_jax.convert import __main__ as convert_cli

  hdf5 = directory / "put_the_bowl_on_the_plate_demo.hdf5"
  directory.mkdir(parents=True)
  write_libero_hdf5(hdf5, [make_demo(seed=seed, num_steps=12) for seed in range(3)])
  rlds_dir = directory / "rlds"
  # The default frozen text encoder, so that the server embeds the client's prompt the same way.
  assert convert_cli.main(["libero", f"--src={hdf5}", f"--dst={rlds_dir}", "--no_progress"]) == 0
  workdir = directory / "run"
  train = subprocess.run(
    [
      sys.executable,
      "-m",
      "vdp_jax.train",
      f"--config={REPO / 'configs' / 'libero.py'}:spatial,runlocal",
      f"--workdir={workdir}",
      f"--config.data.paths=('{rlds_dir}',)",
      f"--config.data.cameras={CAMERAS!r}",
      f"--config.model.num_cameras={len(CAMERAS)}",
      "--config.total_steps=2",
      "--config.checkpoint.every=2",
      "--config.data.num_workers=0",
    ],
    capture_output=True,
    text=True,
    timeout=600,
    check=False,
    env={**os.environ, "JAX_PLATFORMS": "cpu"},
  )
  assert train.returncode == 0, train.stderr[-4000:]
  assert json.loads(train.stdout.strip().splitlines()[-1])["step"] == 2
  return workdir / "checkpoints"


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def test_robosuite_episodes_through_the_server(client_python, tmp_path):
  """A checkpoint trained on converted LIBERO data serves two Lift episodes in two env processes
  through one vdp_jax.serve; the report is complete."""
  directory = make_checkpoint(tmp_path / "trained")
  port = free_port()
  server = subprocess.Popen(
    [
      sys.executable,
      "-m",
      "vdp_jax.serve",
      f"--checkpoint={directory}",
      f"--port={port}",
      "--num_inference_steps=2",
      "--max_batch=2",
    ],
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
  )
  out = tmp_path / "eval"
  try:
    proc = run_client(
      client_python,
      "import sys; from vdp_libero_client.__main__ import main; sys.exit(main())",
      "--robosuite_env=Lift",
      "--episodes=2",
      "--num_envs=2",
      "--max_steps=12",
      "--settle_steps=2",
      "--render_size=64",
      f"--port={port}",
      f"--out={out}",
      "--videos=1",
      "--connect_timeout_s=150",
      timeout=300,
    )
  finally:
    server.terminate()
    log = server.communicate(timeout=30)[0]
  assert proc.returncode == 0, (
    f"client:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}\nserver:\n{log[-3000:]}"
  )
  report = json.loads((out / "Lift.json").read_text())
  assert report["episodes"] == 2 and len(report["success"]) == 2 and report["seeds"] == [0, 1]
  lo, hi = report["success_ci95"]
  assert 0.0 <= lo <= report["success_rate"] <= hi <= 1.0 and report["ci_method"] == "wilson"
  assert report["policy"] == "volumedp" and report["server"]["cameras"] == list(CAMERAS)
  assert report["per_task"]["Lift"]["episodes"] == 2
  for episode in report["episode_results"]:
    assert 1 <= episode["length"] <= 12 and episode["chunks"] >= 1 and episode["server_ms_mean"] > 0
  videos = [e["video"] for e in report["episode_results"] if e["video"]]
  assert len(videos) == 1 and (out / videos[0]).stat().st_size > 0
  assert "Lift" in (out / "table.md").read_text()
  assert not list(out.rglob("*.tmp*"))
