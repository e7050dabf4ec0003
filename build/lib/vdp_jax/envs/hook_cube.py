"""``hook_cube``: pull a far cube closer with an L-shaped hook held by the gripper (ManiSkill
PullCubeTool, Sec. IV).

As in ``poke_cube``, the tool starts grasped and the grasp is modelled as perfect: the L
(a 22 cm handle along the hand x axis and an 8 cm hook along +y at its end, capsules) is rigidly
attached to the hand. Wrist camera on by default.

Reset distribution (world, metres / radians, plus any perturbation):
  * TCP at (0.32, 0, 0.10) +- (0.03, 0.04, 0.02), yaw 0.
  * cube (4 cm) at x in [0.64, 0.70], y in [-0.10, 0.10], yaw in +-0.3.
  * goal strip (visual) x in [0.40, 0.50] at the cube's y.
Success: cube centre x < 0.50 (pulled at least 14 cm closer to the robot), resting on the table
(as in PullCubeTool, only the distance to the robot counts, not the lateral position).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vdp_jax.envs import base, rotations, scene

CUBE_HALF = 0.02
TOOL_R = 0.01
HANDLE_HALF = 0.11  # handle capsule half length (along hand x, starting just behind the TCP)
HANDLE_X = 0.09  # handle centre ahead of the TCP
HOOK_HALF = 0.04  # hook capsule half length (along hand y)
HOOK_X = HANDLE_X + HANDLE_HALF  # hook axis, hand x
GOAL_X = 0.50
WORK_Z = CUBE_HALF  # TCP height while pulling: tool axis at the cube centre
HIGH_Z = 0.08


class HookCube(base.TabletopEnv):
  name = "hook_cube"
  instruction = "pull the cube closer using the hook"
  paraphrases = (
    "drag the cube closer using the hook",
    "pull the block closer using the L-shaped tool",
    "use the tool to bring the block toward the robot",
    "the cube is out of reach: pull the cube closer using the hook",
  )
  default_episode_length = 80
  default_wrist_camera = True

  def tool_xml(self):
    grip = f'contype="{scene.BIT_GRIPPER}" conaffinity="{scene.BIT_OBJECT}" friction="0.2 0.005 0.0001"'
    return (
      f'<geom name="handle" type="capsule" size="{TOOL_R} {HANDLE_HALF}" pos="{HANDLE_X} 0 0" '
      f'euler="0 1.5707963 0" material="tool" mass="0.03" {grip}/>\n      '
      f'<geom name="hook" type="capsule" size="{TOOL_R} {HOOK_HALF}" pos="{HOOK_X} {HOOK_HALF} 0" '
      f'euler="1.5707963 0 0" material="tool" mass="0.01" {grip}/>'
    )

  def contact_xml(self):
    return "\n    ".join(f'<exclude body1="{b}" body2="cube"/>' for b in ("finger_left", "finger_right"))

  def objects_xml(self):
    obj = (
      f'contype="{scene.BIT_OBJECT}" conaffinity="{scene.BIT_TABLE | scene.BIT_GRIPPER | scene.BIT_OBJECT}"'
    )
    xml = f"""
    <body name="goal" mocap="true" pos="{GOAL_X - 0.05} 0 0">
      <geom name="goal" type="box" size="0.05 0.05 0.0008" pos="0 0 0.0008" material="goal"
            contype="0" conaffinity="0"/>
    </body>
    <body name="cube" pos="0.66 0 {CUBE_HALF}">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" material="cube"
            mass="0.08" friction="0.2 0.005 0.0001" {obj}/>
    </body>"""
    return xml, {
      "cube": (0.15, 0.35, 0.85, 1.0),
      "tool": (0.55, 0.2, 0.7, 1.0),
      "goal": (0.2, 0.75, 0.3, 1.0),
    }

  def _ids(self):
    m = self.mj_model
    return (m.jnt_qposadr[m.joint("cube").id], int(m.body_mocapid[m.body("goal").id]), m.body("cube").id)

  def home(self):
    return (0.32, 0.0, 0.10)

  def init_tcp(self, rng):
    noise = jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0) * jnp.array([0.03, 0.04, 0.02])
    return jnp.asarray(self.home(), jnp.float32) + noise

  def sample_layout(self, rng, data, offset, tcp_pos):
    adr, goal_mocap, _ = self._ids()
    k_xy, k_yaw = jax.random.split(rng)
    cube = (
      jax.random.uniform(k_xy, (2,), minval=jnp.array([0.64, -0.10]), maxval=jnp.array([0.70, 0.10])) + offset
    )
    yaw = jax.random.uniform(k_yaw, (), minval=-0.3, maxval=0.3)
    qpos = data.qpos.at[adr : adr + 3].set(jnp.concatenate([cube, jnp.array([CUBE_HALF])]))
    qpos = qpos.at[adr + 3 : adr + 7].set(rotations.yaw_quat(yaw))
    goal = jnp.array([GOAL_X - 0.05 + offset[0], cube[1], 0.0])
    data = data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[goal_mocap].set(goal))
    return data, {"goal_pos": goal, "cube_y0": cube[1], "cube_x0": cube[0]}, jnp.ones(())

  focus_point_names = ("tcp", "hook", "cube", "goal")

  def focus_points(self, data, info):
    """The TCP, the hook segment's centre (the tool's working end, 0.2 m ahead of the TCP), the
    cube and the goal square."""
    hook = data.geom_xpos[self.mj_model.geom("hook").id]
    return self._tcp_and(data, hook, data.xpos[self._ids()[2]], info["goal_pos"])

  subgoal_names = ("hook_behind_cube", "cube_pulled_2cm", "cube_halfway")

  def subgoals(self, data, info):
    """The pull's stages: the hook segment past the cube's centre (on the far side from the
    robot), across it and below its top; the cube 2 cm closer than at reset; the cube at least
    half way from its start to the success line (x < goal x + 5 cm)."""
    cube = data.xpos[self._ids()[2]]
    hook = data.geom_xpos[self.mj_model.geom("hook").id]  # centre of the hook capsule
    behind = (
      (hook[0] > cube[0]) & (jnp.abs(hook[1] - cube[1]) < HOOK_HALF + CUBE_HALF) & (hook[2] < 2 * CUBE_HALF)
    )
    line_x = info["goal_pos"][0] + 0.05
    return jnp.stack([behind, info["cube_x0"] - cube[0] >= 0.02, cube[0] <= 0.5 * (info["cube_x0"] + line_x)])

  def success(self, data, info):
    cube = data.xpos[self._ids()[2]]
    return (cube[0] < info["goal_pos"][0] + 0.05) & (cube[2] < CUBE_HALF + 0.01)

  # ---- expert: 0 = rise / travel so the hook is beyond the cube, 1 = lower, 2 = pull -------

  def _targets(self, data, info):
    cube = data.xpos[self._ids()[2]]
    # Hook just beyond the cube's far side, the hook segment across the cube.
    tcp_xy = jnp.array([cube[0] + CUBE_HALF * 1.45 + TOOL_R + 0.008 - HOOK_X, cube[1] - 0.8 * HOOK_HALF])
    beyond_high = jnp.concatenate([tcp_xy, jnp.array([HIGH_Z])])
    beyond_low = jnp.concatenate([tcp_xy, jnp.array([WORK_Z])])
    pulled = jnp.array([info["goal_pos"][0] - 0.02 - HOOK_X, cube[1] - HOOK_HALF, WORK_Z])
    return cube, beyond_high, beyond_low, pulled

  def expert_phase(self, pos, quat, data, info):
    cube, _, beyond_low, _ = self._targets(data, info)
    hook_x = pos[0] + HOOK_X
    lateral = jnp.abs(pos[1] - beyond_low[1]) < 0.015
    behind = hook_x > cube[0] + CUBE_HALF * 0.5  # hook past the cube centre (pulling or set)
    low = jnp.abs(pos[2] - WORK_Z) < 0.005
    yaw_ok = jnp.abs(jnp.sin(rotations.quat_yaw(quat))) < 0.03
    pulling = lateral & behind & low & yaw_ok
    above = (jnp.linalg.norm(pos[:2] - beyond_low[:2]) < 0.004) & yaw_ok
    return jnp.where(pulling, 2, jnp.where(above, 1, 0)).astype(jnp.int32)

  def expert_action(self, pos, quat, grip, phase, data, info):
    cfg = self.config
    _, beyond_high, beyond_low, pulled = self._targets(data, info)
    far = jnp.linalg.norm(pos[:2] - beyond_high[:2]) > 0.004
    rise = jnp.concatenate([pos[:2], jnp.array([HIGH_Z])])
    travel = jnp.where(far & (pos[2] < HIGH_Z - 0.003), rise, beyond_high)
    goal = jnp.select([phase == 0, phase == 1], [travel, beyond_low], pulled)
    step = cfg.max_pos_step * jnp.where(phase == 2, 0.5, 1.0)
    action = base.step_toward(pos, quat, goal, 0.0, 1.0, step, cfg.max_rot_step)
    reached = (jnp.linalg.norm(pos + action[:3] - goal) < 1e-3) & (
      jnp.abs(jnp.sin(rotations.quat_yaw(quat) + action[5])) < 0.02
    )
    advance = reached & (phase < 2) & ~((phase == 0) & far)
    return action, jnp.where(advance, phase + 1, phase).astype(jnp.int32)
