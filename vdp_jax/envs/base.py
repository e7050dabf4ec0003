"""Brax-style MJX tabletop environment: pure ``reset(rng)`` / ``step(state, action)``.

The environment produces the observations and consumes the actions of the policy of Sec. III
under these conventions:
  * action (7,): delta TCP position (3, metres, each axis clipped to ``max_pos_step``), delta
    axis-angle rotation in the world frame (3, radians, norm clipped to ``max_rot_step``),
    gripper command in [-1, 1] (-1 open, +1 close; values between set a proportional finger
    target, so a position-controlled gripper interpolates).
  * state (8,): TCP position (3), TCP orientation as axis-angle (3; identity = gripper pointing
    down, see ``scene``), finger joint positions (2, metres).
  * per camera ``<cam>``: ``image_<cam>`` uint8 (H, W, 3), optional ``depth_<cam>`` float32
    (H, W), ``intrinsics_<cam>`` float32 (3, 3), ``extrinsics_<cam>`` float32 (4, 4) world ->
    camera (OpenCV), exactly the matrices the image was rendered with.

Deltas move a commanded pose (a mocap body) which the free hand follows through a weld; the
mocap target is interpolated over the physics substeps (``lax.scan`` of ``mjx.step``) so a
grasp does not see a jump (the finger target likewise). The env speaks ``brax.envs.Env`` and its ``State`` so brax's
``VmapWrapper`` / ``EpisodeWrapper`` / ``AutoResetWrapper`` apply; ``done`` is set on success
or non-finite physics (``info['nan']`` stays set so an evaluator can report it as an error).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs import base as brax_base
from mujoco import mjx

from vdp_jax import geometry, workspaces
from vdp_jax.envs import perturb, render, rotations, scene

State = brax_base.State


def _reset_keys(rng: jax.Array) -> jax.Array:
  """(8,) keys of one reset: TCP, robot-init noise, layout, layout offset, cameras, light, colours,
  the episode's own. One function so that ``reset`` and ``perturbation_draws`` cannot drift apart."""
  return jax.random.split(rng, 8)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Options shared by all tasks.

  Attributes:
    image_hw: rendered (H, W); 128x128 default, 256x256 for the paper setting.
    render: render images at every control step (False: state-only, for fast expert checks).
    depth: also return ``depth_<cam>`` (GT-depth ablation).
    wrist_camera: add the wrist camera; None uses the task's default.
    ctrl_dt: control period (s).
    sim_dt: physics step (s); ``ctrl_dt / sim_dt`` substeps per control step.
    max_pos_step: per-axis clip of the delta position (m per control step).
    max_rot_step: norm clip of the delta rotation (rad per control step).
    episode_length: max control steps; None uses the task's default.
    perturbation: robustness perturbations (all zero = nominal).
    solver_iterations, ls_iterations: MJX Newton solver iterations (few suffice for these
      light contacts with the Euler integrator; each costs time).
  """

  image_hw: tuple[int, int] = (128, 128)
  render: bool = True
  depth: bool = False
  wrist_camera: bool | None = None
  ctrl_dt: float = 0.05
  sim_dt: float = 0.01
  max_pos_step: float = 0.02
  max_rot_step: float = 0.15
  episode_length: int | None = None
  perturbation: perturb.Perturbation = perturb.Perturbation()
  solver_iterations: int = 4
  ls_iterations: int = 6


# Reachable TCP box (world, m): keeps the gripper above the table and inside the camera view.
WORKSPACE = np.array(workspaces.MJX_TCP_BOX, np.float32)


class TabletopEnv(brax_base.Env, abc.ABC):
  """Base of all tabletop tasks; a task supplies objects, reset layout, success and expert."""

  name: str = ""
  instruction: str = ""
  # Meaning-preserving rewrites of ``instruction`` for Perturbation.paraphrase, in the manner of
  # LIBERO-Plus's language dimension and LIBERO-Para's two axes: the action verb, the object
  # names, both (with another sentence structure), and the instruction behind a line of context.
  paraphrases: tuple[str, ...] = ()
  default_episode_length: int = 100
  default_wrist_camera: bool = False
  # (2, 3) world box that the policy's voxel volume covers (metadata volume_bounds).
  volume_bounds: workspaces.Bounds = workspaces.MJX_TABLETOP

  def __init__(self, config: EnvConfig = EnvConfig()):
    self.config = config
    substeps = config.ctrl_dt / config.sim_dt
    if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
      raise ValueError(
        f"EnvConfig: ctrl_dt ({config.ctrl_dt}) must be a positive multiple of sim_dt ({config.sim_dt})"
      )
    if len(config.image_hw) != 2 or min(config.image_hw) < 1:
      raise ValueError(f"EnvConfig.image_hw: expected (H, W) positive ints, got {config.image_hw}")
    if config.perturbation.paraphrase and not self.paraphrases:
      raise ValueError(
        f"{type(self).__name__}: Perturbation.paraphrase needs the task's rewrites of its instruction, "
        f"but {type(self).__name__}.paraphrases is empty"
      )
    self.substeps = int(round(substeps))
    self.episode_length = config.episode_length or self.default_episode_length
    wrist = self.default_wrist_camera if config.wrist_camera is None else config.wrist_camera
    self.camera_specs = (scene.FRONT_CAMERA,) + ((scene.WRIST_CAMERA,) if wrist else ())
    objects_xml, materials = self.objects_xml()
    self.xml = scene.build_xml(
      objects_xml,
      materials,
      self.camera_specs,
      home=self.home(),
      timestep=config.sim_dt,
      iterations=config.solver_iterations,
      ls_iterations=config.ls_iterations,
      tool_xml=self.tool_xml(),
      contact_xml=self.contact_xml(),
    )
    self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
    self.mjx_model = mjx.put_model(self.mj_model)
    m = self.mj_model
    self.camera_names = tuple(c.name for c in self.camera_specs)
    self.camera_ids = tuple(m.camera(n).id for n in self.camera_names)
    self.intrinsics = np.stack(
      [geometry.fovy_intrinsics(c.fovy, config.image_hw) for c in self.camera_specs]
    ).astype(np.float32)
    self._rays = [render.pixel_rays(k, config.image_hw) for k in self.intrinsics]
    self._geom_type = np.asarray(m.geom_type)
    self.base_geom_rgb = render.geom_colors(m)
    self.table_geom = m.geom("table").id
    robot_bodies = {m.body(n).id for n in ("hand", "finger_left", "finger_right")}
    self._object_geom_mask = np.array(
      [(int(b) not in robot_bodies) and g != self.table_geom for g, b in enumerate(m.geom_bodyid)]
    )
    self.base_light_dir = np.asarray(m.light("key").dir, np.float32)
    self.hand_body = m.body("hand").id
    self.hand_mocap = int(m.body_mocapid[m.body("hand_target").id])
    self.eef_site = m.site("eef").id
    self.finger_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ("finger_left", "finger_right")])
    self.hand_qadr = int(m.jnt_qposadr[m.joint("hand_free").id])
    self.hand_dadr = int(m.jnt_dofadr[m.joint("hand_free").id])

  # ---- task hooks -------------------------------------------------------------------------

  def home(self) -> Sequence[float]:
    """Nominal initial TCP position (world, m)."""
    return (0.45, 0.0, 0.20)

  def tool_xml(self) -> str:
    """Geoms rigidly attached to the hand (hand frame); none by default."""
    return ""

  def contact_xml(self) -> str:
    """``<exclude>`` elements pruning collision pairs the task never needs."""
    return ""

  @abc.abstractmethod
  def objects_xml(self) -> tuple[str, dict[str, tuple[float, float, float, float]]]:
    """Worldbody XML of the task's objects and their materials (name -> rgba)."""

  @abc.abstractmethod
  def sample_layout(
    self, rng: jax.Array, data: mjx.Data, offset: jax.Array, tcp_pos: jax.Array
  ) -> tuple[mjx.Data, dict[str, jax.Array], jax.Array]:
    """Places the objects (and optionally the fingers) for a new episode.

    Args:
      rng: episode key.
      data: data with the hand already at ``tcp_pos`` (identity orientation).
      offset: (2,) layout xy offset from the perturbation.
      tcp_pos: (3,) initial TCP position.

    Returns:
      (data with object qpos / mocap set, task info dict of arrays, gripper command ()).
    """

  @abc.abstractmethod
  def success(self, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
    """Bool () success test on the current physics state."""

  @abc.abstractmethod
  def expert_phase(self, pos: jax.Array, quat: jax.Array, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
    """Scripted expert: int32 () phase inferred from the commanded pose and the object state."""

  @abc.abstractmethod
  def expert_action(
    self,
    pos: jax.Array,
    quat: jax.Array,
    grip: jax.Array,
    phase: jax.Array,
    data: mjx.Data,
    info: dict[str, Any],
  ) -> tuple[jax.Array, jax.Array]:
    """Scripted expert: (7,) action and next phase from the commanded pose and phase.

    The expert works on the commanded pose (not the measured one) and moves through fixed
    waypoints, so a chunk can be planned by iterating it with the objects held still
    (``expert_chunk``) and stays valid when executed open loop.
    """

  # Ordered intermediate stages of the task, named for reports (``subgoals``).
  subgoal_names: tuple[str, ...] = ()

  def subgoals(self, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
    """(K,) bool, K = len(subgoal_names): which intermediate stages hold on the current state.

    Success says only whether the task ended well; when every policy scores 0 (a short training
    budget on a long-horizon task) these say how far each got. They are measured on the physics
    state (object poses, not the commanded pose), carried as ``info["subgoals"]``, and the
    evaluator reports the fraction of episodes that ever reached each. Not in the paper, which
    reports success only. Default: no stages.
    """
    del data, info
    return jnp.zeros((0,), bool)

  # Named world points the policy should attend to (``focus_points``), the TCP first.
  focus_point_names: tuple[str, ...] = ("tcp",)

  def focus_points(self, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
    """(P, 3) world positions of ``focus_point_names`` on the current state: the TCP and the
    task's objects and targets. The token-focus diagnostic (``vdp_jax.eval.token_focus``)
    measures how much spatial-token weight lies near each; not in the paper. Default: the TCP."""
    del info
    return data.site_xpos[self.eef_site][None]

  def _tcp_and(self, data: mjx.Data, *points: jax.Array) -> jax.Array:
    """(1 + len(points), 3): the TCP position followed by `points` (each (3,))."""
    return jnp.stack([data.site_xpos[self.eef_site], *(jnp.asarray(p, jnp.float32) for p in points)])

  def init_tcp(self, rng: jax.Array) -> jax.Array:
    """Initial TCP position (3,) of an episode; tasks may widen it."""
    return jnp.asarray(self.home(), jnp.float32)

  # ---- brax Env API -----------------------------------------------------------------------

  @property
  def observation_size(self):
    return {k: v.shape for k, v in jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.items()}

  @property
  def action_size(self) -> int:
    return 7

  @property
  def backend(self) -> str:
    return "mjx"

  def reset(self, rng: jax.Array) -> State:
    """New episode from ``rng`` (a PRNG key). Returns a brax ``State`` (unbatched)."""
    p = self.config.perturbation
    k_tcp, k_robot, k_layout, k_off, k_cam, k_light, k_col, k_next = _reset_keys(rng)
    tcp = self.init_tcp(k_tcp) + perturb.robot_init_offset(k_robot, p)
    tcp = jnp.clip(tcp, WORKSPACE[0], WORKSPACE[1])
    quat = jnp.array([1.0, 0.0, 0.0, 0.0])
    data = mjx.make_data(self.mjx_model)
    qpos = data.qpos.at[self.hand_qadr : self.hand_qadr + 3].set(tcp)
    qpos = qpos.at[self.hand_qadr + 3 : self.hand_qadr + 7].set(quat)
    qpos = qpos.at[self.finger_qadr].set(scene.FINGER_OPEN)
    data = data.replace(
      qpos=qpos,
      mocap_pos=data.mocap_pos.at[self.hand_mocap].set(tcp),
      mocap_quat=data.mocap_quat.at[self.hand_mocap].set(quat),
    )
    offset = perturb.layout_offset(k_off, p)
    data, task_info, grip = self.sample_layout(k_layout, data, offset, tcp)
    data = data.replace(ctrl=jnp.broadcast_to(self._finger_ctrl(grip), data.ctrl.shape))
    # Kinematics and camera poses suffice for the first observation; the first mjx.step
    # computes contacts. (A full mjx.forward here would compile collision a second time.)
    data = mjx.camlight(self.mjx_model, mjx.kinematics(self.mjx_model, data))
    light_dir, light_scale = perturb.light(k_light, p, jnp.asarray(self.base_light_dir))
    info = {
      "target_pos": tcp,
      "target_quat": quat,
      "grip": jnp.asarray(grip, jnp.float32),
      "step_count": jnp.zeros((), jnp.int32),
      "nan": jnp.zeros((), bool),
      "success": jnp.zeros((), bool),
      "rng": k_next,
      "cam_delta": perturb.camera_deltas(k_cam, p, len(self.camera_ids)),
      "light_dir": light_dir,
      "light_scale": light_scale,
      "geom_rgb": perturb.colors(
        k_col, p, jnp.asarray(self.base_geom_rgb), jnp.asarray(self._object_geom_mask), self.table_geom
      ),
      **task_info,
    }
    info["success"] = self.success(data, info)
    info["subgoals"] = self._checked_subgoals(data, info)
    obs, info = self._observe(data, info)
    zero = jnp.zeros(())
    return State(
      pipeline_state=data,
      obs=obs,
      reward=zero,
      done=jnp.zeros(()),
      metrics={"success": info["success"].astype(jnp.float32)},
      info=info,
    )

  def instruction_indices(self, num_episodes: int) -> np.ndarray:
    """(num_episodes,) int: the rewrite of ``paraphrases`` each episode is told under
    Perturbation.paraphrase (episode i: i mod K, so the rewrites share the episodes equally), -1
    (the task's own instruction) for every episode otherwise."""
    if not self.config.perturbation.paraphrase:
      return np.full(num_episodes, -1, np.int64)
    return np.arange(num_episodes) % len(self.paraphrases)

  def perturbation_draws(self, rng: jax.Array) -> dict[str, jax.Array]:
    """The sizes of the perturbation ``reset(rng)`` draws, from the same keys (no physics, no
    rendering), for robustness summaries that sort episodes by how much they were perturbed.

    Unbatched; returns camera_rot_deg and camera_shift_cm (Ncam,) (each camera's offset rotation
    angle and shift), robot_init_cm (before the clip to the workspace), light_tilt_deg (angle between the perturbed and the nominal key
    light direction), light_scale (intensity factor), table_color_shift and object_color_shift (RGB
    distance of the rendered colour from the nominal, after clipping; objects: the largest),
    layout_offset_cm (the objects' common xy offset), all () unless said. Zeros (scale 1) for the
    fields the perturbation leaves at nominal.
    """
    p = self.config.perturbation
    _, k_robot, _, k_off, k_cam, k_light, k_col, _ = _reset_keys(rng)
    delta = perturb.camera_deltas(k_cam, p, len(self.camera_ids))
    base_dir = jnp.asarray(self.base_light_dir)
    light_dir, light_scale = perturb.light(k_light, p, base_dir)
    base_rgb = jnp.asarray(self.base_geom_rgb)
    object_mask = jnp.asarray(self._object_geom_mask)
    color_shift = jnp.linalg.norm(
      perturb.colors(k_col, p, base_rgb, object_mask, self.table_geom) - base_rgb, axis=-1
    )
    return {
      "camera_rot_deg": jnp.degrees(rotations.rotation_angle(delta[:, :3, :3])),
      "camera_shift_cm": 100.0 * jnp.linalg.norm(delta[:, :3, 3], axis=-1),
      "robot_init_cm": 100.0 * jnp.linalg.norm(perturb.robot_init_offset(k_robot, p)),
      "light_tilt_deg": jnp.degrees(rotations.vector_angle(light_dir, base_dir)),
      "light_scale": light_scale,
      "table_color_shift": color_shift[self.table_geom],
      "object_color_shift": jnp.max(jnp.where(object_mask, color_shift, 0.0)),
      "layout_offset_cm": 100.0 * jnp.linalg.norm(perturb.layout_offset(k_off, p)),
    }

  def step(self, state: State, action: jax.Array) -> State:
    """One control step: (7,) action -> next State (unbatched; vmap or brax wrappers batch).

    Non-finite action entries are replaced by zeros so one bad episode cannot poison a batch;
    the evaluator checks the policy's output itself and reports it as an error.
    """
    if action.shape != (7,):
      raise ValueError(f"{type(self).__name__}.step: action must have shape (7,), got {action.shape}")
    cfg = self.config
    info = dict(state.info)
    action = jnp.where(jnp.isfinite(action), action, 0.0)
    dpos = jnp.clip(action[:3], -cfg.max_pos_step, cfg.max_pos_step)
    drot = action[3:6]
    angle = jnp.linalg.norm(drot)
    drot = drot * jnp.minimum(1.0, cfg.max_rot_step / jnp.maximum(angle, 1e-9))
    grip = jnp.clip(action[6], -1.0, 1.0)
    pos0, quat0 = info["target_pos"], info["target_quat"]
    pos1 = jnp.clip(pos0 + dpos, WORKSPACE[0], WORKSPACE[1])
    quat1 = rotations.quat_mul(rotations.axis_angle_to_quat(drot), quat0)
    quat1 = quat1 / jnp.linalg.norm(quat1)
    ctrl0 = self._finger_ctrl(info["grip"])
    ctrl1 = self._finger_ctrl(grip)
    ctrl_shape = state.pipeline_state.ctrl.shape

    def substep(data, frac):
      q = quat0 + frac * (quat1 - quat0)
      data = data.replace(
        mocap_pos=data.mocap_pos.at[self.hand_mocap].set(pos0 + frac * (pos1 - pos0)),
        mocap_quat=data.mocap_quat.at[self.hand_mocap].set(q / jnp.linalg.norm(q)),
        ctrl=jnp.broadcast_to(ctrl0 + frac * (ctrl1 - ctrl0), ctrl_shape),
      )
      return mjx.step(self.mjx_model, data), None

    fracs = (jnp.arange(self.substeps, dtype=jnp.float32) + 1.0) / self.substeps
    data, _ = jax.lax.scan(substep, state.pipeline_state, fracs)
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    # Keep the batch alive after a blow-up: freeze the last finite state, flag the episode.
    data = jax.tree.map(lambda new, old: jnp.where(finite, new, old), data, state.pipeline_state)
    info.update(
      target_pos=pos1,
      target_quat=quat1,
      grip=grip,
      step_count=info["step_count"] + 1,
      nan=info["nan"] | ~finite,
    )
    success = self.success(data, info) & ~info["nan"]
    info["success"] = success
    info["subgoals"] = self._checked_subgoals(data, info)
    obs, info = self._observe(data, info)
    done = (success | info["nan"]).astype(jnp.float32)
    return state.replace(
      pipeline_state=data,
      obs=obs,
      reward=success.astype(jnp.float32),
      done=done,
      metrics={"success": success.astype(jnp.float32)},
      info=info,
    )

  def _checked_subgoals(self, data, info):
    stages = jnp.asarray(self.subgoals(data, info))
    if stages.shape != (len(self.subgoal_names),) or stages.dtype != jnp.bool_:
      raise ValueError(
        f"{type(self).__name__}.subgoals: expected ({len(self.subgoal_names)},) bool for subgoal_names "
        f"{self.subgoal_names}, got {stages.shape} {stages.dtype}"
      )
    return stages

  # ---- observation --------------------------------------------------------------------------

  def _finger_ctrl(self, grip):
    return scene.FINGER_OPEN * 0.5 * (1.0 - jnp.asarray(grip, jnp.float32))

  def eef_state(self, data: mjx.Data) -> jax.Array:
    """(8,) TCP position, axis-angle, finger qpos."""
    quat = data.xquat[self.hand_body]
    return jnp.concatenate(
      [data.site_xpos[self.eef_site], rotations.quat_to_axis_angle(quat), data.qpos[self.finger_qadr]]
    ).astype(jnp.float32)

  def camera_extrinsics(self, data: mjx.Data, info: dict[str, Any], perturbed: bool = True) -> jax.Array:
    """(Ncam, 4, 4) world -> camera (OpenCV), with the perturbation offsets unless not `perturbed`."""
    ids = np.asarray(self.camera_ids)
    mats = geometry.mujoco_camera_extrinsics(data.cam_xpos[ids], data.cam_xmat[ids])
    return jnp.einsum("cij,cjk->cik", info["cam_delta"], mats) if perturbed else mats

  def render(self, data: mjx.Data, info: dict[str, Any]):
    """RGB float (Ncam, H, W, 3) in [0, 1], depth (Ncam, H, W), geom ids (Ncam, H, W)."""
    extr = self.camera_extrinsics(data, info)
    outs = [
      render.render_camera(
        self.mjx_model,
        data,
        extr[c],
        self._rays[c],
        self.config.image_hw,
        info["geom_rgb"],
        self._geom_type,
        info["light_dir"],
        ambient=0.35 * info["light_scale"],
        diffuse=0.65 * info["light_scale"],
      )
      for c in range(len(self.camera_ids))
    ]
    return tuple(jnp.stack(x) for x in zip(*outs))

  def _observe(self, data: mjx.Data, info: dict[str, Any]):
    obs = {"state": self.eef_state(data)}
    if not self.config.render:
      return obs, info
    rgb, depth, _ = self.render(data, info)
    noise_std = self.config.perturbation.image_noise
    if noise_std > 0:
      k_noise, k_next = jax.random.split(info["rng"])
      info = {**info, "rng": k_next}
      rgb = rgb + noise_std * jax.random.normal(k_noise, rgb.shape)
    # The pose the policy is told: the perturbed camera's, unless its calibration is stale.
    extr = self.camera_extrinsics(data, info, perturbed=not self.config.perturbation.stale_calibration)
    for c, name in enumerate(self.camera_names):
      obs[f"image_{name}"] = render.to_uint8(rgb[c])
      obs[f"intrinsics_{name}"] = jnp.asarray(self.intrinsics[c])
      obs[f"extrinsics_{name}"] = extr[c].astype(jnp.float32)
      if self.config.depth:
        obs[f"depth_{name}"] = depth[c]
    return obs, info

  # ---- expert -------------------------------------------------------------------------------

  def expert_policy(self, state: State) -> jax.Array:
    """Closed-loop scripted expert for one (unbatched) state: (7,) action."""
    return self.expert_chunk(state, 1)[0]

  def expert_chunk(self, state: State, horizon: int) -> jax.Array:
    """(horizon, 7) actions planned by iterating the expert on the commanded pose.

    The phase is inferred once from the current state, then advanced as the commanded pose
    reaches the expert's waypoints, with the objects assumed static over the chunk.
    """
    cfg = self.config
    data, info = state.pipeline_state, state.info
    phase0 = self.expert_phase(info["target_pos"], info["target_quat"], data, info)

    def body(carry, _):
      pos, quat, grip, phase = carry
      a, phase = self.expert_action(pos, quat, grip, phase, data, info)
      dpos = jnp.clip(a[:3], -cfg.max_pos_step, cfg.max_pos_step)
      pos = jnp.clip(pos + dpos, WORKSPACE[0], WORKSPACE[1])
      angle = jnp.linalg.norm(a[3:6])
      drot = a[3:6] * jnp.minimum(1.0, cfg.max_rot_step / jnp.maximum(angle, 1e-9))
      quat = rotations.quat_mul(rotations.axis_angle_to_quat(drot), quat)
      return (pos, quat / jnp.linalg.norm(quat), a[6], phase), a

    carry0 = (info["target_pos"], info["target_quat"], info["grip"], phase0)
    _, actions = jax.lax.scan(body, carry0, None, length=horizon)
    return actions


def step_toward(
  target_pos, target_quat, goal_pos, goal_yaw, grip, max_pos_step, max_rot_step, gain: float = 1.0
):
  """Expert primitive: a 7-D action moving the commanded pose toward (goal_pos, goal_yaw).

  Rotation is a pure yaw (world z) delta, so the gripper keeps pointing down.
  """
  # Scale the whole step (not per axis) so the TCP moves on the straight line to the goal.
  delta = gain * (goal_pos - target_pos)
  dpos = delta * jnp.minimum(1.0, max_pos_step / jnp.maximum(jnp.linalg.norm(delta), 1e-9))
  yaw_err = goal_yaw - rotations.quat_yaw(target_quat)
  yaw_err = jnp.arctan2(jnp.sin(yaw_err), jnp.cos(yaw_err))
  dyaw = jnp.clip(yaw_err, -max_rot_step, max_rot_step)
  return jnp.concatenate([dpos, jnp.array([0.0, 0.0]), dyaw[None], jnp.asarray(grip)[None]])
