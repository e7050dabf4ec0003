"""``stack_pyramid``: build a pyramid of three cubes (ManiSkill StackPyramid, Sec. IV).

Cube B is placed beside cube A (touching, along A's y axis), then cube C on top of both.
Physical friction grasps. Wrist camera on by default.

Reset distribution (world, metres / radians, plus any perturbation): three 4 cm cubes around
slots A (0.52, -0.08), B (0.42, 0.04), C (0.54, 0.13), each +- 0.02 in x and y, yaw in +-0.3;
TCP at (0.40, 0, 0.16) +- (0.03, 0.03, 0.02), gripper open.
Success: B within 8 mm (xy) of its spot beside A and both on the table; C within 1.2 cm (xy) of
the A-B midpoint at the second layer (z in [5, 7] cm); the gripper open.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vdp_jax.envs import base, pick_place, rotations, scene

HALF = 0.02
GAP = 0.0045  # B's centre is 2 * HALF + GAP from A's
SLOTS = ((0.52, -0.08), (0.42, 0.04), (0.54, 0.13))
NAMES = ("cube_a", "cube_b", "cube_c")


def _wrap_quarter(angle):
  return angle - (jnp.pi / 2) * jnp.round(angle / (jnp.pi / 2))


class StackPyramid(base.TabletopEnv):
  name = "stack_pyramid"
  instruction = "stack the three cubes into a pyramid"
  paraphrases = (
    "pile the three cubes into a pyramid",
    "stack the three blocks into a triangle",
    "set two blocks side by side and the third block on top of them",
    "there are three cubes on the table: stack the three cubes into a pyramid",
  )
  default_episode_length = 100
  default_wrist_camera = True

  def contact_xml(self):
    return "\n    ".join(f'<exclude body1="hand" body2="{c}"/>' for c in NAMES)

  def objects_xml(self):
    obj = (
      f'contype="{scene.BIT_OBJECT}" conaffinity="{scene.BIT_TABLE | scene.BIT_GRIPPER | scene.BIT_OBJECT}"'
    )
    xml = "".join(
      f"""
    <body name="{n}" pos="{x} {y} {HALF}">
      <freejoint name="{n}"/>
      <geom name="{n}" type="box" size="{HALF} {HALF} {HALF}" material="{n}" mass="0.05"
            friction="1.0 0.01 0.001" {obj}/>
    </body>"""
      for n, (x, y) in zip(NAMES, SLOTS)
    )
    return xml, {
      "cube_a": (0.85, 0.2, 0.2, 1.0),
      "cube_b": (0.2, 0.7, 0.25, 1.0),
      "cube_c": (0.2, 0.35, 0.85, 1.0),
    }

  def _bodies(self):
    return [self.mj_model.body(n).id for n in NAMES]

  def home(self):
    return (0.40, 0.0, 0.16)

  def init_tcp(self, rng):
    noise = jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0) * jnp.array([0.03, 0.03, 0.02])
    return jnp.asarray(self.home(), jnp.float32) + noise

  def sample_layout(self, rng, data, offset, tcp_pos):
    m = self.mj_model
    k_xy, k_yaw = jax.random.split(rng)
    xy = jnp.asarray(SLOTS) + jax.random.uniform(k_xy, (3, 2), minval=-0.02, maxval=0.02) + offset
    yaw = jax.random.uniform(k_yaw, (3,), minval=-0.3, maxval=0.3)
    qpos = data.qpos
    for i, n in enumerate(NAMES):
      adr = m.jnt_qposadr[m.joint(n).id]
      qpos = qpos.at[adr : adr + 3].set(jnp.concatenate([xy[i], jnp.array([HALF])]))
      qpos = qpos.at[adr + 3 : adr + 7].set(rotations.yaw_quat(yaw[i]))
    return data.replace(qpos=qpos), {}, -jnp.ones(())

  def _targets(self, data):
    a, b, c = (data.xpos[i] for i in self._bodies())
    yaw_a = rotations.quat_yaw(data.xquat[self._bodies()[0]])
    side = rotations.quat_to_mat(rotations.yaw_quat(yaw_a))[:, 1]
    spot_b = a + side * (2 * HALF + GAP)
    spot_b = spot_b.at[2].set(HALF)
    top = 0.5 * (a + b)
    top = top.at[2].set(3 * HALF)
    return a, b, c, yaw_a, spot_b, top

  def _placed(self, data):
    a, b, c, _, spot_b, top = self._targets(data)
    b_ok = (jnp.linalg.norm(b[:2] - spot_b[:2]) < 0.008) & (b[2] < HALF + 0.005) & (a[2] < HALF + 0.005)
    c_ok = (jnp.linalg.norm(c[:2] - top[:2]) < 0.012) & (c[2] > 2.5 * HALF) & (c[2] < 3.5 * HALF)
    return b_ok, c_ok

  focus_point_names = ("tcp", "cube_a", "cube_b", "cube_c")

  def focus_points(self, data, info):
    return self._tcp_and(data, *(data.xpos[i] for i in self._bodies()))

  subgoal_names = ("b_lifted", "b_placed", "c_lifted", "c_placed")

  def subgoals(self, data, info):
    """Cube B's bottom 2 cm above the table, B beside A (``_placed``), the same for C, and C on
    top of both (success also needs the gripper open)."""
    _, b, c = (data.xpos[i] for i in self._bodies())
    b_ok, c_ok = self._placed(data)
    return jnp.stack([b[2] - HALF > 0.02, b_ok, c[2] - HALF > 0.02, c_ok])

  def success(self, data, info):
    b_ok, c_ok = self._placed(data)
    open_ = jnp.all(data.qpos[self.finger_qadr] > HALF + 0.004)
    return b_ok & c_ok & open_

  def expert_phase(self, pos, quat, data, info):
    return jnp.zeros((), jnp.int32)  # the pick-and-place expert infers its phase itself

  def expert_action(self, pos, quat, grip, phase, data, info):
    a, b, c, yaw_a, spot_b, top = self._targets(data)
    bodies = self._bodies()
    b_ok, c_ok = self._placed(data)
    hand_yaw = rotations.quat_yaw(data.xquat[self.hand_body])
    obj = jnp.where(b_ok, c, b)
    obj_yaw = rotations.quat_yaw(jnp.where(b_ok, data.xquat[bodies[2]], data.xquat[bodies[1]]))
    place = jnp.where(b_ok, top, spot_b)
    # B goes beside A: its fingers must not end up between the two, so the finger axis (hand
    # y) must be perpendicular to A's y axis; B is taken at such a yaw already.
    perpendicular = yaw_a + jnp.pi / 2
    perpendicular = jnp.where(jnp.cos(perpendicular - hand_yaw) < 0, perpendicular - jnp.pi, perpendicular)
    place_yaw = hand_yaw + _wrap_quarter(yaw_a - obj_yaw)
    release_z = place[2] + 0.003
    action = pick_place.pick_place_action(
      self,
      pos,
      quat,
      data.site_xpos[self.eef_site],
      obj,
      obj_yaw,
      place,
      place_yaw,
      data.qpos[self.finger_qadr],
      HALF,
      jnp.where(b_ok, c_ok, False),
      travel_z=0.13,
      release_z=release_z,
      place_tol=0.002,
      slow_z=0.04,
      yaw_ref=jnp.where(b_ok, hand_yaw, perpendicular),
    )
    return action, phase
