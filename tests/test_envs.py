"""Tests of the MJX tabletop envs: jit reset/step, shapes, no NaN, expert success, camera
matrices (projection of a known world point onto the rendered image) and the renderer against
independent references (MuJoCo's C ``mj_ray`` per pixel and, where an OpenGL context exists,
MuJoCo's own ``mujoco.Renderer``).

JIT compiles of MJX on CPU are slow, so each task compiles one batched reset and one batched
expert rollout (small images, batch 2) in a module-scoped fixture that all tests reuse.
"""

import dataclasses
import os
import re

# MuJoCo picks its OpenGL backend at import; headless machines have EGL (Mesa) if any.
os.environ.setdefault("MUJOCO_GL", "egl")

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# The simulation extra (pyproject [sim]: mujoco, mujoco-mjx, brax) is part of the test install:
# a missing package must fail here, not skip.
import mujoco  # noqa: E402
import mujoco.mjx  # noqa: E402, F401
import brax.envs  # noqa: E402, F401

from vdp_jax import collect, envs  # noqa: E402
from vdp_jax.envs import perturb, render, rotations  # noqa: E402

HW = (32, 32)
BATCH = 2
SEED = 3
# Less XLA optimisation: MJX programs compile ~25% faster on CPU, run a little slower.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


class Rollout:
  """One task's compiled batched expert rollout (``collect.make_rollout``), run once per module.

  The same compiled function serves the collection round trip (same batch size and keys).
  """

  def __init__(self, name):
    self.env = envs.make(name, image_hw=HW, depth=True)
    self.rollout = collect.make_rollout(self.env, compiler_options=FAST_COMPILE)
    self.keys = collect.batch_keys(SEED, 0, BATCH)
    self.obs, self.actions, self.success, self.nan, self.state0, self.subgoals = self.rollout(self.keys)
    self.states = self.obs["state"]


@pytest.fixture(scope="module", params=envs.TASKS)
def run(request):
  return Rollout(request.param)


def test_reset_shapes_and_finite(run):
  env, obs = run.env, run.state0.obs
  assert obs["state"].shape == (BATCH, 8) and obs["state"].dtype == jnp.float32
  for cam in env.camera_names:
    assert obs[f"image_{cam}"].shape == (BATCH, *HW, 3) and obs[f"image_{cam}"].dtype == jnp.uint8
    assert obs[f"depth_{cam}"].shape == (BATCH, *HW)
    assert obs[f"intrinsics_{cam}"].shape == (BATCH, 3, 3)
    assert obs[f"extrinsics_{cam}"].shape == (BATCH, 4, 4)
  for leaf in jax.tree.leaves(run.state0):
    if jnp.issubdtype(leaf.dtype, jnp.floating):
      assert bool(jnp.all(jnp.isfinite(leaf)))


def test_step_no_nan_and_state_layout(run):
  assert not bool(run.nan.any())
  states = np.asarray(run.states)
  assert states.shape == (run.env.episode_length, BATCH, 8) and np.isfinite(states).all()
  for key, value in run.obs.items():
    assert np.isfinite(np.asarray(value, np.float32)).all(), key
  # Finger qpos stays within its joint range; TCP within the workspace (+ weld lag).
  assert (states[..., 6:] > -1e-3).all() and (states[..., 6:] < envs.scene.FINGER_OPEN + 1e-3).all()
  lo, hi = envs.WORKSPACE
  assert (states[..., :3] > lo - 0.02).all() and (states[..., :3] < hi + 0.02).all()
  # The expert's actions respect the action bounds the env enforces.
  actions = np.asarray(run.actions)
  assert np.abs(actions[..., :3]).max() <= run.env.config.max_pos_step + 1e-6
  assert np.abs(actions[..., 6]).max() <= 1.0


def test_expert_solves_task(run):
  success = np.asarray(run.success).any(axis=0)
  assert success.all(), f"{run.env.name}: expert failed on seeds {np.nonzero(~success)[0]}"


def test_expert_passes_every_subgoal_and_none_hold_at_reset(run):
  """Each task's intermediate stages (env.subgoals): none holds in the reset layout, and the
  expert, which solves every episode, passes every stage on the way (so no predicate is
  unreachable or misnamed); a stage reached means a prefix of the task was done."""
  env = run.env
  assert len(env.subgoal_names) >= 2, f"{env.name}: expected intermediate stages"
  reset = np.asarray(run.state0.info["subgoals"])
  assert reset.shape == (BATCH, len(env.subgoal_names)) and not reset.any(), f"{env.name}: {reset}"
  reached = np.asarray(run.subgoals).any(axis=0)  # (B, K) over the episode
  missed = {env.subgoal_names[k] for _, k in zip(*np.nonzero(~reached))}
  assert reached.all(), f"{env.name}: the expert never reached {sorted(missed)}"
  # Every stage is reached no later than the first success (the stages lead up to it).
  first_success = np.asarray(run.success).argmax(axis=0)
  first_stage = np.asarray(run.subgoals).argmax(axis=0)  # (B, K)
  assert (first_stage <= first_success[:, None]).all(), f"{env.name}: {first_stage} vs {first_success}"


def test_focus_points_are_the_named_bodies(run):
  """env.focus_points (the token-focus diagnostic's points): the TCP first, then each name's
  MuJoCo body (a mocap body's commanded position) or, failing a body, geom or site, looked up by
  name."""
  env, data, info = run.env, run.state0.pipeline_state, run.state0.info
  points = np.asarray(jax.vmap(env.focus_points)(data, info))
  names = env.focus_point_names
  assert names[0] == "tcp" and len(names) >= 3 and points.shape == (BATCH, len(names), 3)
  np.testing.assert_allclose(points[:, 0], np.asarray(run.state0.obs["state"][:, :3]), atol=1e-6)
  model = env.mj_model
  for p, name in enumerate(names[1:], start=1):
    try:
      body = model.body(name).id
    except KeyError:
      try:
        expected = np.asarray(data.geom_xpos[:, model.geom(name).id])
      except KeyError:
        expected = np.asarray(data.site_xpos[:, model.site(name).id])
    else:
      mocap = int(model.body_mocapid[body])
      expected = np.asarray(data.mocap_pos[:, mocap] if mocap >= 0 else data.xpos[:, body])
    np.testing.assert_allclose(points[:, p], expected, atol=1e-6, err_msg=f"{env.name}: {name}")
  # The offsets vdp_jax/presets.py gives for tokens.aux_tool_offset.
  tool_ends = {"hook_cube": ("hook", (0.2, 0.04, 0.0)), "poke_cube": ("peg_tip", (0.119, 0.0, 0.0))}
  if env.name in tool_ends:
    from vdp_jax.models import tokens

    name, offset = tool_ends[env.name]
    tool = tokens.tool_point(run.state0.obs["state"], offset)
    np.testing.assert_allclose(np.asarray(tool), points[:, names.index(name)], atol=1e-6)


def test_state_axis_angle_matches_hand_quaternion(run):
  data = run.state0.pipeline_state
  quat = np.asarray(data.xquat[:, run.env.hand_body], np.float64)
  aa = np.asarray(run.state0.obs["state"][:, 3:6], np.float64)
  for q, v in zip(quat, aa):
    angle = np.linalg.norm(v)
    axis = v / angle if angle > 1e-9 else np.array([1.0, 0.0, 0.0])
    expect = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    assert min(np.abs(expect - q).max(), np.abs(expect + q).max()) < 1e-4
  # The first observation of the rollout is the reset observation.
  np.testing.assert_allclose(run.obs["state"][0], run.state0.obs["state"], atol=1e-6)


def test_step_rejects_wrong_action_shape(run):
  state = jax.tree.map(lambda x: x[0], run.state0)
  with pytest.raises(ValueError, match=r"action must have shape \(7,\)"):
    run.env.step(state, jnp.zeros(6))


def _first(tree):
  return jax.tree.map(lambda x: np.asarray(x[0]), tree)


def _project(K, E, p):
  cam = E[:3, :3] @ p + E[:3, 3]
  uv = (K @ cam)[:2] / cam[2]
  return uv, cam[2]


def test_camera_matrices_project_known_points(run):
  """World points on object surfaces land on pixels whose depth and colour match them."""
  env = run.env
  obs = _first(run.state0.obs)
  data = _first(run.state0.pipeline_state)
  K, E = obs["intrinsics_front"], obs["extrinsics_front"]
  # K follows MuJoCo's vertical fov with the principal point at the image centre.
  f = 0.5 * HW[0] / np.tan(np.radians(env.camera_specs[0].fovy) / 2)
  np.testing.assert_allclose(K, [[f, 0, HW[1] / 2], [0, f, HW[0] / 2], [0, 0, 1]], rtol=1e-6)
  # E maps the camera centre to the origin and the MuJoCo view axis (-z) to +z (OpenCV).
  cam_id = env.camera_ids[0]
  np.testing.assert_allclose(E[:3, :3] @ data.cam_xpos[cam_id] + E[:3, 3], 0, atol=1e-5)
  np.testing.assert_allclose(E[2, :3], -data.cam_xmat[cam_id].reshape(3, 3)[:, 2], atol=1e-5)
  np.testing.assert_allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-5)
  # The top face centre of every collidable box of the objects and the palm: visible surface
  # points from the front camera (flat visual markers may lie under objects: skipped).
  m = env.mj_model
  boxes = [
    g
    for g in range(m.ngeom)
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    and m.geom_contype[g] != 0
    and (env._object_geom_mask[g] or m.geom(g).name == "palm")
  ]
  exact = 0
  d_ref = _mj_data(env, run.state0)
  for g in boxes:
    rot = data.geom_xmat[g].reshape(3, 3)
    top = data.geom_xpos[g] + rot @ np.array([0.0, 0.0, m.geom_size[g][2]])
    uv, z = _project(K, E, top)
    col, row = int(np.floor(uv[0])), int(np.floor(uv[1]))
    assert 0 <= row < HW[0] and 0 <= col < HW[1], f"geom {m.geom(g).name} projects outside"
    # Exact check: the ray through that pixel's centre meets the face's plane at a camera
    # depth that the renderer must reproduce, provided that meeting point is on the face.
    ray_cam = np.array([(col + 0.5 - K[0, 2]) / K[0, 0], (row + 0.5 - K[1, 2]) / K[1, 1], 1.0])
    ray_world = E[:3, :3].T @ ray_cam  # unit camera z
    origin = -E[:3, :3].T @ E[:3, 3]
    normal = rot[:, 2]
    depth = normal @ (top - origin) / (normal @ ray_world)
    local = rot.T @ (origin + depth * ray_world - data.geom_xpos[g])
    assert abs(depth - z) < 0.05  # same surface neighbourhood as the projected point
    # Only where that face is the first surface on the ray (C mj_ray decides; a wrist link
    # can hide part of the palm, objects can hide each other).
    first = np.zeros(1, np.int32)
    mujoco.mj_ray(m, d_ref, origin, ray_world, np.array(render.RENDER_GROUPS, np.uint8), 1, -1, first)
    if np.all(np.abs(local[:2]) < m.geom_size[g][:2]) and first[0] == g:
      assert abs(obs["depth_front"][row, col] - depth) < 1e-3, m.geom(g).name
      rgb = obs["image_front"][row, col].astype(np.float64)
      base = np.asarray(run.state0.info["geom_rgb"][0, g])
      # Shading scales the base colour: the direction of the RGB vector is preserved.
      cos = rgb @ base / (np.linalg.norm(rgb) * np.linalg.norm(base) + 1e-9)
      assert cos > 0.97, (m.geom(g).name, rgb, base)
      exact += 1
  assert any(m.geom(g).name == "palm" for g in boxes) and len(boxes) >= 2 and exact >= 1


def _mj_data(env, state):
  data = _first(state.pipeline_state)
  d = mujoco.MjData(env.mj_model)
  d.qpos[:] = data.qpos
  d.mocap_pos[:] = data.mocap_pos
  d.mocap_quat[:] = data.mocap_quat
  mujoco.mj_forward(env.mj_model, d)
  return d


def test_renderer_depth_matches_mj_ray(run):
  """Per-pixel depth equals MuJoCo's C ``mj_ray`` along the same pixel-centre rays."""
  env = run.env
  obs = _first(run.state0.obs)
  d = _mj_data(env, run.state0)
  m = env.mj_model
  E = obs["extrinsics_front"].astype(np.float64)
  origin = -E[:3, :3].T @ E[:3, 3]
  rays = render.pixel_rays(obs["intrinsics_front"], HW).astype(np.float64) @ E[:3, :3]
  geomid = np.zeros(1, np.int32)
  ref = np.zeros(HW[0] * HW[1])
  for i, ray in enumerate(rays):
    dist = mujoco.mj_ray(m, d, origin, ray, np.array(render.RENDER_GROUPS, np.uint8), 1, -1, geomid)
    ref[i] = dist if dist >= 0 else 0.0  # ray has unit camera z: distance is depth
  ref = ref.reshape(HW)
  ours = obs["depth_front"]
  close = np.abs(ours - ref) < 2e-3
  assert close.mean() > 0.99, f"depth agrees on {close.mean():.3f} of pixels"


def test_renderer_matches_mujoco_renderer(run):
  """Same objects at the same pixels as MuJoCo's OpenGL renderer (depth and object colours)."""
  env = run.env
  obs = _first(run.state0.obs)
  d = _mj_data(env, run.state0)
  try:
    renderer = mujoco.Renderer(env.mj_model, HW[0], HW[1])
  except Exception as err:  # no OpenGL context on this machine: mj_ray test above covers it
    pytest.skip(f"mujoco.Renderer unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {err}")
  renderer.enable_depth_rendering()
  renderer.update_scene(d, camera="front")
  depth_gl = renderer.render().copy()
  renderer.disable_depth_rendering()
  renderer.enable_segmentation_rendering()
  renderer.update_scene(d, camera="front")
  seg = renderer.render()[..., 0].copy()
  renderer.close()
  ours = obs["depth_front"]
  hit = ours > 0
  agree = np.abs(ours - depth_gl) < 0.01
  assert agree[hit].mean() > 0.95, f"depth agrees on {agree[hit].mean():.3f} of hit pixels"
  # Pixels MuJoCo labels as an object geom have that geom's hue in our image.
  rgb = obs["image_front"].astype(np.float64)
  for g in np.nonzero(env._object_geom_mask)[0]:
    mask = seg == g
    if mask.sum() < 3:
      continue
    base = env.base_geom_rgb[g]
    cos = (rgb[mask] @ base) / (np.linalg.norm(rgb[mask], axis=-1) * np.linalg.norm(base) + 1e-9)
    assert np.mean(cos > 0.97) > 0.8, (env.mj_model.geom(g).name, np.mean(cos > 0.97))


# ---- cheap unit tests (no MJX compile) --------------------------------------------------------


def test_make_rejects_unknown_task_and_bad_config():
  with pytest.raises(ValueError, match="unknown task"):
    envs.make("no_such_task")
  with pytest.raises(ValueError, match="multiple of sim_dt"):
    envs.make("poke_cube", ctrl_dt=0.015, sim_dt=0.01)
  with pytest.raises(ValueError, match="unknown field"):
    envs.Perturbation.from_dict({"camera_zoom": 1.0})


def test_rotation_helpers_round_trip():
  rng = np.random.default_rng(0)
  aa = rng.normal(size=(20, 3)) * 0.8
  q = rotations.axis_angle_to_quat(jnp.asarray(aa))
  np.testing.assert_allclose(rotations.quat_to_axis_angle(q), aa, atol=1e-5)
  mats = np.asarray(rotations.quat_to_mat(q), np.float64)
  for v, mat in zip(aa, mats):
    ref = np.zeros(9)
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, v / np.linalg.norm(v), np.linalg.norm(v))
    mujoco.mju_quat2Mat(ref, quat)
    np.testing.assert_allclose(mat, ref.reshape(3, 3), atol=1e-5)


def test_rotation_angle_small_and_large():
  """Angles of float32 rotation matrices (MuJoCo's, from axis-angles of known norm) to 1e-6 rad from
  1e-3 rad to near pi; arccos of the trace alone is off by ~3e-4 rad at 1e-3 rad in float32."""
  rng = np.random.default_rng(1)
  angles = np.array([1e-3, 0.01, 0.087, 0.26, 1.0, 2.5, 3.1])
  mats = []
  for angle in angles:
    axis = rng.normal(size=3)
    quat, mat = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), angle)
    mujoco.mju_quat2Mat(mat, quat)
    mats.append(mat.reshape(3, 3))
  got = np.asarray(rotations.rotation_angle(jnp.asarray(np.stack(mats), jnp.float32)), np.float64)
  error = np.abs(got - angles)
  assert (error < 2e-6).all(), error
  # vector_angle: a vector perpendicular to the axis and its rotated copy are the angle apart.
  vectors = rng.normal(size=(len(angles), 3))
  # A vector along the rotation axis does not turn: take the part perpendicular to the axis.
  axes = np.stack([np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) for m in mats])
  axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
  perp = vectors - np.sum(vectors * axes, -1, keepdims=True) * axes
  turned = np.einsum("nij,nj->ni", np.stack(mats), perp)
  got = np.asarray(rotations.vector_angle(jnp.asarray(perp, jnp.float32), jnp.asarray(turned, jnp.float32)))
  error = np.abs(got - angles)
  assert (error < 2e-6).all(), error


def test_perturbations_are_rigid_and_zero_by_default():
  key = jax.random.PRNGKey(0)
  nominal = perturb.camera_deltas(key, perturb.Perturbation(), 2)
  np.testing.assert_allclose(nominal, np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-7)
  p = perturb.Perturbation(camera_pos=0.05, camera_rot=0.1)
  delta = np.asarray(perturb.camera_deltas(key, p, 2))
  for dlt in delta:
    np.testing.assert_allclose(dlt[:3, :3] @ dlt[:3, :3].T, np.eye(3), atol=1e-5)
    assert np.abs(dlt[:3, 3]).max() <= 0.05 and not np.allclose(dlt, np.eye(4))
  base = jnp.full((4, 3), 0.5)
  mask = jnp.array([False, True, True, False])
  cols = np.asarray(
    perturb.colors(
      key, perturb.Perturbation(object_color=0.2, table_rgb=(1, 0, 0)), base, mask, table_index=0
    )
  )
  np.testing.assert_allclose(cols[0], [1, 0, 0])
  np.testing.assert_allclose(cols[3], 0.5)
  assert not np.allclose(cols[1:3], 0.5)


def _embed(texts):
  # Deterministic stand-in for the frozen text encoder (the writer only needs (N, D) floats).
  return np.stack([np.frombuffer(t.encode().ljust(8, b"\0")[:8], np.uint8).astype(np.float32) for t in texts])


def test_collection_round_trip(run, tmp_path):
  """Expert episodes written with the RLDS writer read back unchanged (data pipeline reader)."""
  from vdp_jax.data import rlds  # pylint: disable=import-outside-toplevel

  env = run.env
  episodes = list(collect.collect(env, num_episodes=BATCH, batch_size=BATCH, seed=SEED, rollout=run.rollout))
  assert len(episodes) == BATCH
  for ep in episodes:
    steps = ep["steps"]
    num = steps["action"].shape[0]
    assert 3 < num <= env.episode_length
    for cam in env.camera_names:
      assert steps["observation"][f"image_{cam}"].shape == (num, *HW, 3)
      assert steps["observation"][f"extrinsics_{cam}"].shape == (num, 4, 4)
    assert steps["is_first"][0] and steps["is_last"][-1] and steps["reward"][-1] == 1.0
    assert steps["is_first"].sum() == 1 and steps["is_last"].sum() == 1
    # No-op steps were removed: every kept step moves or changes the gripper.
    moving = np.abs(steps["action"][1:, :6]).max(-1) > collect.NOOP_EPS
    grip = np.abs(np.diff(steps["action"][:, 6])) > collect.NOOP_EPS
    assert (moving | grip | (np.arange(1, num) == num - 1)).all()
  dst = tmp_path / "demos"
  rlds.write_episodes(episodes, dst, f"{env.name}_test", embed_fn=_embed)
  back = list(rlds.read_episodes(dst))
  assert len(back) == BATCH
  for ep, rd in zip(episodes, back):
    np.testing.assert_allclose(rd["steps"]["action"], ep["steps"]["action"], atol=1e-6)
    for key in ("state", "extrinsics_front", "intrinsics_front", "depth_front"):
      np.testing.assert_allclose(rd["steps"]["observation"][key], ep["steps"]["observation"][key], atol=1e-5)
    img_err = np.abs(
      rd["steps"]["observation"]["image_front"].astype(int)
      - ep["steps"]["observation"]["image_front"].astype(int)
    ).mean()
    assert img_err < 8.0  # JPEG
    assert rd["steps"]["language_instruction"] == env.instruction
    assert bool(rd["episode_metadata"]["success"])


def test_brax_training_wrappers_trace():
  """brax's episode / vmap / auto-reset wrappers apply to the env (traced, not compiled)."""
  from brax.envs.wrappers import training  # pylint: disable=import-outside-toplevel

  env = envs.make("poke_cube", image_hw=(8, 8))
  wrapped = training.wrap(env, episode_length=env.episode_length)
  keys = jax.random.split(jax.random.PRNGKey(0), 2)
  state = jax.eval_shape(wrapped.reset, keys)
  assert state.obs["image_front"].shape == (2, 8, 8, 3) and state.done.shape == (2,)
  nxt = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((2, 7), jnp.float32))
  assert nxt.obs["state"].shape == (2, 8) and nxt.info["truncation"].shape == (2,)
  assert env.action_size == 7 and env.observation_size["state"] == (8,)


def test_perturbation_parse_and_changed_fields():
  p = perturb.Perturbation.parse(
    " camera_rot=0.087, layout_shift=0.02:-0.01,stale_calibration=true,table_rgb=1:0:0"
  )
  assert p == perturb.Perturbation(
    camera_rot=0.087, layout_shift=(0.02, -0.01), stale_calibration=True, table_rgb=(1.0, 0.0, 0.0)
  )
  assert p.changed() == {
    "camera_rot": 0.087,
    "table_rgb": [1.0, 0.0, 0.0],
    "layout_shift": [0.02, -0.01],
    "stale_calibration": True,
  }
  assert perturb.Perturbation.parse("") == perturb.Perturbation() and perturb.Perturbation().changed() == {}
  for spec, message in (
    ("camera_tilt=0.1", "field one of"),
    ("camera_rot", "field one of"),
    ("camera_rot=0.1,camera_rot=0.2", "camera_rot given twice"),
    ("camera_rot=abc", "camera_rot='abc' is not a float"),
    ("stale_calibration=yes", "is not a bool"),
    ("layout_shift=0.1", "layout_shift takes 2 values"),
    ("image_noise=-0.1", "magnitudes must be >= 0"),
  ):
    with pytest.raises(ValueError, match=re.escape(message)):
      perturb.Perturbation.parse(spec)


def test_stale_calibration_moves_the_image_but_not_the_reported_pose():
  """A moved camera with stale calibration: the image is rendered from the moved camera, the
  observation's extrinsics are the unmoved camera's (with calibration, the moved one's)."""
  moved = perturb.Perturbation(camera_rot=0.1, camera_pos=0.03, stale_calibration=True)
  env = envs.make("poke_cube", image_hw=HW, perturbation=moved)
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  data, info = state.pipeline_state, state.info

  @jax.jit
  def views(data, info):
    nominal_info = {**info, "cam_delta": jnp.broadcast_to(jnp.eye(4), info["cam_delta"].shape)}
    return (
      env.camera_extrinsics(data, info),
      env.camera_extrinsics(data, info, perturbed=False),
      env.render(data, info)[0],
      env.render(data, nominal_info)[0],
    )

  true_pose, old_pose, moved_rgb, nominal_rgb = views(data, info)
  for c, cam in enumerate(env.camera_names):
    np.testing.assert_allclose(state.obs[f"extrinsics_{cam}"], old_pose[c], atol=1e-6)
    # The true pose is the old one moved by the sampled rigid offset (up to 3 cm, 0.1 rad).
    np.testing.assert_allclose(true_pose[c], info["cam_delta"][c] @ old_pose[c], atol=1e-5)
    assert 1e-3 < np.abs(np.asarray(true_pose[c] - old_pose[c])).max() < 0.2
    np.testing.assert_array_equal(state.obs[f"image_{cam}"], render.to_uint8(moved_rgb[c]))
    assert (
      np.abs(
        np.asarray(render.to_uint8(nominal_rgb[c]), int) - np.asarray(state.obs[f"image_{cam}"], int)
      ).mean()
      > 2
    )
  calibrated = envs.make(
    "poke_cube", image_hw=HW, perturbation=dataclasses.replace(moved, stale_calibration=False)
  )
  obs, _ = jax.jit(calibrated._observe)(data, info)
  for c, cam in enumerate(env.camera_names):
    np.testing.assert_allclose(obs[f"extrinsics_{cam}"], true_pose[c], atol=1e-6)
    np.testing.assert_array_equal(obs[f"image_{cam}"], state.obs[f"image_{cam}"])


def test_layout_shift_and_robot_init_move_the_reset_as_asked():
  """Same reset key, nominal against layout_shift + robot_init: the cube and its goal move by
  exactly the shift, the initial TCP by a nonzero offset within robot_init per axis."""
  key = jax.random.PRNGKey(7)

  def reset_points(perturbation):
    env = envs.make("poke_cube", render=False, perturbation=perturbation)
    state = jax.jit(env.reset)(key)
    points = dict(zip(env.focus_point_names, np.asarray(env.focus_points(state.pipeline_state, state.info))))
    return points, np.asarray(state.info["target_pos"])

  nominal, nominal_tcp = reset_points(perturb.Perturbation())
  moved, moved_tcp = reset_points(perturb.Perturbation(layout_shift=(0.02, -0.01), robot_init=0.03))
  for name in ("cube", "goal"):
    np.testing.assert_allclose(moved[name][:2] - nominal[name][:2], [0.02, -0.01], atol=1e-5)
  offset = moved_tcp - nominal_tcp
  assert np.abs(offset).max() <= 0.03 + 1e-6 and np.abs(offset).max() > 1e-3


def test_perturbation_draws_are_the_sizes_of_what_reset_drew():
  """perturbation_draws(key) against the reset from the same key, in float64 numpy: camera
  rotation angles from the eigenvalues of the offsets, shifts, light tilt and scale, colour
  changes, and the TCP and object offsets against the nominal reset from that key."""
  key = jax.random.PRNGKey(7)
  p = perturb.Perturbation(
    camera_rot=0.2, camera_pos=0.03, robot_init=0.03, light_dir=0.4, light_scale=0.3,
    object_color=0.2, table_color=0.3, layout_noise=0.03,
  )  # fmt: skip
  env = envs.make("poke_cube", render=False, perturbation=p)
  state = jax.jit(env.reset)(key)
  draws = jax.tree.map(np.asarray, jax.jit(env.perturbation_draws)(key))
  info = jax.tree.map(lambda x: np.asarray(x, np.float64), state.info)

  rotations_ = info["cam_delta"][:, :3, :3]
  angles = [np.abs(np.angle(np.linalg.eigvals(r))).max() for r in rotations_]
  np.testing.assert_allclose(draws["camera_rot_deg"], np.degrees(angles), atol=1e-3)
  assert 0.1 < max(angles) <= 0.2 * np.sqrt(3) + 1e-6
  np.testing.assert_allclose(
    draws["camera_shift_cm"], 100 * np.linalg.norm(info["cam_delta"][:, :3, 3], axis=-1), atol=1e-4
  )
  base_dir = np.asarray(env.base_light_dir, np.float64)
  cos = info["light_dir"] @ base_dir / np.linalg.norm(info["light_dir"]) / np.linalg.norm(base_dir)
  np.testing.assert_allclose(draws["light_tilt_deg"], np.degrees(np.arccos(cos)), atol=1e-2)
  np.testing.assert_allclose(draws["light_scale"], info["light_scale"], atol=1e-6)
  change = np.linalg.norm(info["geom_rgb"] - np.asarray(env.base_geom_rgb, np.float64), axis=-1)
  np.testing.assert_allclose(draws["table_color_shift"], change[env.table_geom], atol=1e-5)
  np.testing.assert_allclose(draws["object_color_shift"], change[env._object_geom_mask].max(), atol=1e-5)
  assert change[env._object_geom_mask].max() > 0.01 and change[env.table_geom] > 0.01

  nominal_env = envs.make("poke_cube", render=False)
  nominal = jax.jit(nominal_env.reset)(key)
  tcp_offset = np.asarray(state.info["target_pos"], np.float64) - np.asarray(nominal.info["target_pos"])
  np.testing.assert_allclose(draws["robot_init_cm"], 100 * np.linalg.norm(tcp_offset), atol=1e-3)
  points = lambda e, s: dict(
    zip(e.focus_point_names, np.asarray(e.focus_points(s.pipeline_state, s.info), np.float64))
  )  # noqa: E731
  moved_cube, nominal_cube = points(env, state)["cube"], points(nominal_env, nominal)["cube"]
  np.testing.assert_allclose(
    draws["layout_offset_cm"], 100 * np.linalg.norm(moved_cube[:2] - nominal_cube[:2]), atol=1e-3
  )
  assert draws["layout_offset_cm"] > 0.1

  # The nominal task draws nothing: zero sizes, scale 1.
  zero = jax.jit(nominal_env.perturbation_draws)(key)
  for name, value in zero.items():
    np.testing.assert_allclose(value, 1.0 if name == "light_scale" else 0.0, atol=1e-5, err_msg=name)


def test_recorded_draws_and_dose_pick_the_changed_fields():
  draws = {
    "camera_rot_deg": np.array([[1.0, 3.0], [2.0, 0.5]]),
    "camera_shift_cm": np.array([[0.1, 0.2], [0.3, 0.4]]),
    "light_scale": np.array([0.7, 1.2]),
    "light_tilt_deg": np.array([5.0, 6.0]),
    "table_color_shift": np.zeros(2),
  }
  camera = perturb.Perturbation(camera_rot=0.1, camera_pos=0.02, stale_calibration=True)
  assert perturb.recorded_draws(camera, draws) == {
    "camera_rot_deg": [[1.0, 3.0], [2.0, 0.5]],
    "camera_shift_cm": [[0.1, 0.2], [0.3, 0.4]],
  }
  assert perturb.recorded_draws(perturb.Perturbation(image_noise=0.1), draws) == {}
  name, _, dose = perturb.episode_dose(perturb.recorded_draws(camera, draws))
  assert name == "camera_rot_deg" and dose.tolist() == [1.0, 2.0]  # the front camera's (camera 0)
  name, _, dose = perturb.episode_dose(perturb.recorded_draws(perturb.Perturbation(light_scale=0.5), draws))
  assert name == "light_scale" and np.allclose(dose, [0.3, 0.2])
  assert perturb.episode_dose({}) is None
