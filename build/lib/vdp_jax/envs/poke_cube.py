"""``poke_cube``: push a cube into a goal square with a peg held by the gripper.

Mirrors ManiSkill's PokeCube from the paper's simulation table (Sec. IV). Design choice
(documented): the episode starts with the peg already grasped, and the grasp is modelled as
perfect, i.e. the peg is a geom rigidly attached to the hand (between the fingers, along the
hand x axis). A friction grasp of a lifted peg creeps in MuJoCo's soft contact model and a
pinched peg can be ejected, which made the task depend on contact tuning rather than on the
policy; the rigid tool keeps it about pushing. The finger command still moves the fingers
(state and images) but cannot drop the peg.

Reset distribution (world, metres / radians; plus any perturbation):
  * TCP at (0.30, 0, 0.014) +- (0.03, 0.05, 0), gripper pointing down, yaw 0; the peg
    (14.4 cm capsule, radius 1.2 cm) is centred 4.7 cm ahead of the TCP, 2 mm above the table.
  * cube (4 cm) centre at x in [0.52, 0.60], y in [-0.08, 0.08], yaw in +-0.3.
  * goal square (6 cm, visual only) at the cube + d (cos a, sin a), d in [0.08, 0.12],
    a in +-0.35.
Success: cube centre within 2.5 cm (xy) of the goal centre and the cube resting on the table.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vdp_jax.envs import base, rotations, scene

CUBE_HALF = 0.02
PEG_RADIUS = 0.012
PEG_HALF_LEN = 0.06  # cylinder half length; the capsule is 2 * (0.06 + 0.012) = 14.4 cm long
PEG_GRASP_X = 0.047  # peg centre ahead of the TCP along the hand x axis
PEG_TIP_X = PEG_GRASP_X + PEG_HALF_LEN + PEG_RADIUS  # tip, hand frame
GOAL_HALF = 0.03
SUCCESS_RADIUS = 0.025
PUSH_Z = CUBE_HALF  # TCP (= peg axis) height: at the cube centre, so the push is horizontal
START_BACK = 0.05  # push start: peg tip this far behind the cube centre
HIGH_Z = 0.07  # travel height: the peg clears the cube


class PokeCube(base.TabletopEnv):
  name = "poke_cube"
  instruction = "push the cube to the goal region with the peg"
  paraphrases = (
    "shove the cube to the goal region with the peg",
    "push the block to the target area with the stick",
    "use the stick to move the block onto the target area",
    "the goal region is marked on the table: push the cube to the goal region with the peg",
  )
  default_episode_length = 60

  def tool_xml(self):
    return (
      f'<geom name="peg" type="capsule" size="{PEG_RADIUS} {PEG_HALF_LEN}" '
      f'pos="{PEG_GRASP_X} 0 0" euler="0 1.5707963 0" material="peg" mass="0.04" '
      f'friction="0.2 0.005 0.0001" '
      f'contype="{scene.BIT_GRIPPER}" conaffinity="{scene.BIT_OBJECT}"/>'
      # The peg's working end, for the token-focus diagnostic; group 5 and clear, so no
      # renderer draws it, and a site takes no part in the physics.
      f'<site name="peg_tip" pos="{PEG_TIP_X} 0 0" size="0.004" group="5" rgba="0 0 0 0"/>'
    )

  def contact_xml(self):
    # Only the peg pushes the cube; finger / palm vs cube box-box pairs cost MJX time.
    return "\n    ".join(f'<exclude body1="{b}" body2="cube"/>' for b in ("finger_left", "finger_right"))

  def objects_xml(self):
    obj = (
      f'contype="{scene.BIT_OBJECT}" conaffinity="{scene.BIT_TABLE | scene.BIT_GRIPPER | scene.BIT_OBJECT}"'
    )
    xml = f"""
    <body name="goal" mocap="true" pos="0.6 0 0">
      <geom name="goal" type="box" size="{GOAL_HALF} {GOAL_HALF} 0.0008" pos="0 0 0.0008"
            material="goal" contype="0" conaffinity="0"/>
    </body>
    <body name="cube" pos="0.55 0 {CUBE_HALF}">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" material="cube"
            mass="0.08" friction="0.2 0.005 0.0001" {obj}/>
    </body>"""
    materials = {
      "cube": (0.15, 0.35, 0.85, 1.0),
      "peg": (0.85, 0.45, 0.1, 1.0),
      "goal": (0.2, 0.75, 0.3, 1.0),
    }
    return xml, materials

  def _ids(self):
    m = self.mj_model
    return (m.jnt_qposadr[m.joint("cube").id], int(m.body_mocapid[m.body("goal").id]), m.body("cube").id)

  def home(self):
    return (0.30, 0.0, PUSH_Z)

  def init_tcp(self, rng):
    noise = jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0) * jnp.array([0.03, 0.05, 0.0])
    return jnp.asarray(self.home(), jnp.float32) + noise

  def sample_layout(self, rng, data, offset, tcp_pos):
    cube_adr, goal_mocap, _ = self._ids()
    k_xy, k_yaw, k_d, k_a = jax.random.split(rng, 4)
    cube_xy = (
      jax.random.uniform(k_xy, (2,), minval=jnp.array([0.52, -0.08]), maxval=jnp.array([0.60, 0.08])) + offset
    )
    cube_yaw = jax.random.uniform(k_yaw, (), minval=-0.3, maxval=0.3)
    dist = jax.random.uniform(k_d, (), minval=0.08, maxval=0.12)
    ang = jax.random.uniform(k_a, (), minval=-0.35, maxval=0.35)
    goal_xy = cube_xy + dist * jnp.array([jnp.cos(ang), jnp.sin(ang)])
    qpos = data.qpos
    qpos = qpos.at[cube_adr : cube_adr + 3].set(jnp.concatenate([cube_xy, jnp.array([CUBE_HALF])]))
    qpos = qpos.at[cube_adr + 3 : cube_adr + 7].set(rotations.yaw_quat(cube_yaw))
    # Fingers closed on the peg.
    qpos = qpos.at[self.finger_qadr].set(PEG_RADIUS)
    goal = jnp.concatenate([goal_xy, jnp.zeros(1)])
    data = data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[goal_mocap].set(goal))
    return data, {"goal_pos": goal, "cube_xy0": cube_xy}, jnp.ones(())

  focus_point_names = ("tcp", "peg_tip", "cube", "goal")

  def focus_points(self, data, info):
    """The TCP, the peg's tip (the tool's working end, PEG_TIP_X ahead of the TCP), the cube
    and the goal square."""
    tip = data.site_xpos[self.mj_model.site("peg_tip").id]
    return self._tcp_and(data, tip, data.xpos[self._ids()[2]], info["goal_pos"])

  subgoal_names = ("cube_pushed_2cm", "cube_halfway")

  def subgoals(self, data, info):
    """The push's progress: the cube 2 cm closer to the goal than at reset, then at most half
    its initial distance from it (success: within SUCCESS_RADIUS)."""
    goal_xy = info["goal_pos"][:2]
    start = jnp.linalg.norm(info["cube_xy0"] - goal_xy)
    now = jnp.linalg.norm(data.xpos[self._ids()[2]][:2] - goal_xy)
    return jnp.stack([start - now >= 0.02, now <= 0.5 * start])

  def success(self, data, info):
    cube = data.xpos[self._ids()[2]]
    near = jnp.linalg.norm(cube[:2] - info["goal_pos"][:2]) < SUCCESS_RADIUS
    return near & (cube[2] < CUBE_HALF + 0.01)

  # ---- expert: 0 = travel above the push start, 1 = descend, 2 = push to the goal ----------

  def _geometry(self, data, info):
    cube_xy = data.xpos[self._ids()[2]][:2]
    goal_xy = info["goal_pos"][:2]
    delta = goal_xy - cube_xy
    direction = delta / jnp.maximum(jnp.linalg.norm(delta), 1e-6)
    yaw = jnp.arctan2(direction[1], direction[0])
    start_tip = cube_xy - direction * START_BACK
    # Aim slightly past the contact point so the cube centre ends inside the goal.
    end_tip = goal_xy - direction * (CUBE_HALF - 0.004)
    return cube_xy, direction, yaw, start_tip, end_tip

  @staticmethod
  def _tcp_for_tip(tip_xy, yaw, z):
    return jnp.concatenate([tip_xy - PEG_TIP_X * jnp.array([jnp.cos(yaw), jnp.sin(yaw)]), jnp.array([z])])

  def expert_phase(self, pos, quat, data, info):
    cube_xy, direction, yaw, start_tip, _ = self._geometry(data, info)
    tip = pos + rotations.quat_to_mat(quat) @ jnp.array([PEG_TIP_X, 0.0, 0.0])
    rel = tip[:2] - cube_xy
    along = rel @ direction
    across = jnp.abs(rel[0] * direction[1] - rel[1] * direction[0])
    yaw_err = jnp.abs(jnp.sin(rotations.quat_yaw(quat) - yaw))
    # The commanded pose leads the measured one by up to ~1 cm while pushing, hence along < 0.
    # Near the cube (pushing) the lane is wider: the cube turns a little under a point push
    # and the expert steers back onto the line rather than starting over.
    pushing = along > -0.04
    in_lane = (
      (along < 0.0)
      & (along > -0.09)
      & (jnp.abs(pos[2] - PUSH_Z) < 0.005)
      & (across < jnp.where(pushing, 0.016, 0.008))
      & (yaw_err < jnp.where(pushing, 0.2, 0.05))
    )
    above_start = (jnp.linalg.norm(tip[:2] - start_tip) < 0.004) & (yaw_err < 0.02)
    return jnp.where(in_lane, 2, jnp.where(above_start, 1, 0)).astype(jnp.int32)

  def expert_action(self, pos, quat, grip, phase, data, info):
    cfg = self.config
    _, _, yaw, start_tip, end_tip = self._geometry(data, info)
    above = self._tcp_for_tip(start_tip, yaw, HIGH_Z)
    # Rise before travelling so the peg never sweeps through the cube.
    far = jnp.linalg.norm(pos[:2] - above[:2]) > 0.004
    rise = jnp.concatenate([pos[:2], jnp.array([HIGH_Z])])
    travel = jnp.where(far & (pos[2] < HIGH_Z - 0.003), rise, above)
    goal = jnp.select(
      [phase == 0, phase == 1],
      [travel, self._tcp_for_tip(start_tip, yaw, PUSH_Z)],
      self._tcp_for_tip(end_tip, yaw, PUSH_Z),
    )
    # Push slowly: a fast push makes the cube slide past the goal or spin off the peg.
    step = cfg.max_pos_step * jnp.where(phase == 2, 0.5, 1.0)
    action = base.step_toward(pos, quat, goal, yaw, 1.0, step, cfg.max_rot_step)
    yaw_err = jnp.abs(jnp.sin(rotations.quat_yaw(quat) + action[5] - yaw))
    reached = (jnp.linalg.norm(pos + action[:3] - goal) < 1e-3) & (yaw_err < 0.02)
    advance = reached & (phase < 2) & ~((phase == 0) & far)
    return action, jnp.where(advance, phase + 1, phase).astype(jnp.int32)
