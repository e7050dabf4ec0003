"""``insert_peg``: pick up a square peg and insert it into a tight hole (ManiSkill
PegInsertionSide, Sec. IV, here vertical).

The peg is a 2.4 cm square box, 8 cm tall, grasped physically near its top; the hole is a
2.9 cm square (2.5 mm clearance per side) formed by four 4 cm-high walls (a mocap body moved
at reset). Square shapes stand in for cylinders, which MJX cannot collide with boxes. Wrist
camera on by default.

Reset distribution (world, metres / radians, plus any perturbation):
  * TCP at (0.40, 0, 0.18) +- (0.03, 0.03, 0.02), gripper open.
  * side s = +-1; peg upright at x in [0.42, 0.52], y = s * [0.05, 0.13], yaw in +-0.4;
    hole at x in [0.48, 0.58], y = -s * [0.06, 0.13], yaw in +-0.4.
Success: peg axis within 5 mm (xy) of the hole centre and its bottom below 1.5 cm (inserted
more than 60% of the hole depth).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vdp_jax.envs import base, pick_place, rotations, scene

PEG_HALF = (0.012, 0.012, 0.04)
HOLE_HALF = 0.0145
WALL_T = 0.012  # wall half thickness
WALL_HALF_H = 0.02
GRASP_BELOW_TOP = 0.018  # TCP this far below the peg top when grasped


def _wrap_quarter(angle):
  return angle - (jnp.pi / 2) * jnp.round(angle / (jnp.pi / 2))


class InsertPeg(base.TabletopEnv):
  name = "insert_peg"
  instruction = "insert the peg into the hole"
  paraphrases = (
    "push the peg into the hole",
    "insert the stick into the square slot",
    "pick up the stick and put it into the slot",
    "the hole is in the block on the table: insert the peg into the hole",
  )
  default_episode_length = 70
  default_wrist_camera = True

  def contact_xml(self):
    return "\n    ".join(
      f'<exclude body1="{b}" body2="hole"/>' for b in ("hand", "finger_left", "finger_right")
    )

  def objects_xml(self):
    obj = (
      f'contype="{scene.BIT_OBJECT}" conaffinity="{scene.BIT_TABLE | scene.BIT_GRIPPER | scene.BIT_OBJECT}"'
    )
    c = HOLE_HALF + WALL_T
    long = HOLE_HALF + 2 * WALL_T
    walls = "\n      ".join(
      f'<geom name="hole_wall{i}" type="box" size="{sx} {sy} {WALL_HALF_H}" pos="{px} {py} {WALL_HALF_H}" '
      f'material="hole" contype="{scene.BIT_OBJECT}" conaffinity="{scene.BIT_OBJECT}" '
      f'friction="0.3 0.005 0.0001"/>'
      for i, (sx, sy, px, py) in enumerate(
        [(WALL_T, long, c, 0), (WALL_T, long, -c, 0), (HOLE_HALF, WALL_T, 0, c), (HOLE_HALF, WALL_T, 0, -c)]
      )
    )
    px, py, pz = PEG_HALF
    xml = f"""
    <body name="hole" mocap="true" pos="0.52 -0.1 0">
      {walls}
    </body>
    <body name="peg" pos="0.46 0.1 {pz}">
      <freejoint name="peg"/>
      <geom name="peg" type="box" size="{px} {py} {pz}" material="peg" mass="0.04"
            friction="1.2 0.01 0.001" {obj}/>
    </body>"""
    return xml, {"peg": (0.9, 0.55, 0.1, 1.0), "hole": (0.35, 0.35, 0.6, 1.0)}

  def _ids(self):
    m = self.mj_model
    return (m.jnt_qposadr[m.joint("peg").id], int(m.body_mocapid[m.body("hole").id]), m.body("peg").id)

  def home(self):
    return (0.40, 0.0, 0.18)

  def init_tcp(self, rng):
    noise = jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0) * jnp.array([0.03, 0.03, 0.02])
    return jnp.asarray(self.home(), jnp.float32) + noise

  def sample_layout(self, rng, data, offset, tcp_pos):
    adr, hole_mocap, _ = self._ids()
    k_side, k_p, k_h, k_py, k_hy = jax.random.split(rng, 5)
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    p = jax.random.uniform(k_p, (2,), minval=jnp.array([0.42, 0.05]), maxval=jnp.array([0.52, 0.13]))
    h = jax.random.uniform(k_h, (2,), minval=jnp.array([0.48, 0.06]), maxval=jnp.array([0.58, 0.13]))
    peg = jnp.array([p[0], side * p[1]]) + offset
    hole = jnp.concatenate([jnp.array([h[0], -side * h[1]]) + offset, jnp.zeros(1)])
    peg_yaw = jax.random.uniform(k_py, (), minval=-0.4, maxval=0.4)
    hole_yaw = jax.random.uniform(k_hy, (), minval=-0.4, maxval=0.4)
    qpos = data.qpos.at[adr : adr + 3].set(jnp.concatenate([peg, jnp.array([PEG_HALF[2]])]))
    qpos = qpos.at[adr + 3 : adr + 7].set(rotations.yaw_quat(peg_yaw))
    data = data.replace(
      qpos=qpos,
      mocap_pos=data.mocap_pos.at[hole_mocap].set(hole),
      mocap_quat=data.mocap_quat.at[hole_mocap].set(rotations.yaw_quat(hole_yaw)),
    )
    return data, {"hole_pos": hole, "hole_yaw": hole_yaw}, -jnp.ones(())

  def _inserted(self, data, info):
    peg = data.xpos[self._ids()[2]]
    centred = jnp.linalg.norm(peg[:2] - info["hole_pos"][:2]) < 0.005
    return centred & (peg[2] - PEG_HALF[2] < 0.015)

  focus_point_names = ("tcp", "peg", "hole")

  def focus_points(self, data, info):
    return self._tcp_and(data, data.xpos[self._ids()[2]], info["hole_pos"])

  subgoal_names = ("peg_lifted", "peg_over_hole", "peg_inserted")

  def subgoals(self, data, info):
    """The peg's bottom 2 cm above the table; its axis within 1 cm of the hole's (at any
    height); inserted (the success test)."""
    peg = data.xpos[self._ids()[2]]
    over = jnp.linalg.norm(peg[:2] - info["hole_pos"][:2]) < 0.01
    return jnp.stack([peg[2] - PEG_HALF[2] > 0.02, over, self._inserted(data, info)])

  def success(self, data, info):
    return self._inserted(data, info)

  def expert_phase(self, pos, quat, data, info):
    return jnp.zeros((), jnp.int32)  # the pick-and-place expert infers its phase itself

  def expert_action(self, pos, quat, grip, phase, data, info):
    peg_body = self._ids()[2]
    peg = data.xpos[peg_body]
    peg_yaw = rotations.quat_yaw(data.xquat[peg_body])
    hand_yaw = rotations.quat_yaw(data.xquat[self.hand_body])
    # Turn the hand so the grasped peg's faces line up with the hole's walls.
    place_yaw = hand_yaw + _wrap_quarter(info["hole_yaw"] - peg_yaw)
    grasp_z = peg[2] + PEG_HALF[2] - GRASP_BELOW_TOP
    # Hold the TCP where it grasped: release with the peg bottom on the table.
    release_z = PEG_HALF[2] * 2 - GRASP_BELOW_TOP + 0.002
    place = jnp.concatenate([info["hole_pos"][:2], jnp.array([PEG_HALF[2]])])
    # The measured TCP-to-peg offset keeps "holding" true while the peg hangs below the TCP.
    tcp = data.site_xpos[self.eef_site]
    grasp_offset = jnp.array([0.0, 0.0, PEG_HALF[2] - GRASP_BELOW_TOP])
    action = pick_place.pick_place_action(
      self,
      pos,
      quat,
      tcp - grasp_offset,
      peg,
      peg_yaw,
      place,
      place_yaw,
      data.qpos[self.finger_qadr],
      PEG_HALF[1],
      self._inserted(data, info),
      travel_z=0.16,
      release_z=release_z,
      grasp_z=grasp_z,
      place_tol=0.002,
      slow_z=0.06,
    )
    return action, phase
