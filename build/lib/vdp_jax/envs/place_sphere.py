"""``place_sphere``: pick up a ball and drop it into a bin (ManiSkill PlaceSphere, Sec. IV).

Physical friction grasp (box fingers on a 4 cm sphere). The bin is a static square of four
walls (a mocap body moved at reset) with a visual floor.

Reset distribution (world, metres, plus any perturbation):
  * TCP at (0.40, 0, 0.15) +- (0.03, 0.03, 0.02), gripper open, pointing down.
  * side s = +-1; sphere (radius 2 cm) at x in [0.42, 0.54], y = s * [0.04, 0.14];
    bin (9 cm inner square, 4 cm walls) at x in [0.45, 0.58], y = -s * [0.08, 0.15].
Success: sphere centre inside the bin's inner square (2 mm margin), resting on the floor
(z < 3 cm).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vdp_jax.envs import base, pick_place, scene

RADIUS = 0.02
BIN_INNER = 0.045  # half side of the inner square
WALL_HALF_T = 0.005
WALL_HALF_H = 0.02


class PlaceSphere(base.TabletopEnv):
  name = "place_sphere"
  instruction = "place the sphere into the bin"
  paraphrases = (
    "put the sphere into the bin",
    "place the ball into the box",
    "pick up the ball and drop it in the container",
    "there is a bin on the table: place the sphere into the bin",
  )
  default_episode_length = 80

  def contact_xml(self):
    return "\n    ".join(
      f'<exclude body1="{b}" body2="bin"/>' for b in ("hand", "finger_left", "finger_right")
    )

  def objects_xml(self):
    obj = (
      f'contype="{scene.BIT_OBJECT}" conaffinity="{scene.BIT_TABLE | scene.BIT_GRIPPER | scene.BIT_OBJECT}"'
    )
    c = BIN_INNER + WALL_HALF_T
    long = BIN_INNER + 2 * WALL_HALF_T
    walls = "\n      ".join(
      f'<geom name="bin_wall{i}" type="box" size="{sx} {sy} {WALL_HALF_H}" pos="{px} {py} {WALL_HALF_H}" '
      f'material="bin" contype="{scene.BIT_OBJECT}" conaffinity="{scene.BIT_OBJECT}"/>'
      for i, (sx, sy, px, py) in enumerate(
        [
          (WALL_HALF_T, long, c, 0),
          (WALL_HALF_T, long, -c, 0),
          (BIN_INNER, WALL_HALF_T, 0, c),
          (BIN_INNER, WALL_HALF_T, 0, -c),
        ]
      )
    )
    xml = f"""
    <body name="bin" mocap="true" pos="0.5 -0.12 0">
      {walls}
      <geom name="bin_floor" type="box" size="{BIN_INNER} {BIN_INNER} 0.0006" pos="0 0 0.0006"
            material="bin_floor" contype="0" conaffinity="0"/>
    </body>
    <body name="sphere" pos="0.48 0.1 {RADIUS}">
      <freejoint name="sphere"/>
      <geom name="sphere" type="sphere" size="{RADIUS}" material="sphere" mass="0.05"
            friction="1.2 0.01 0.001" {obj}/>
    </body>"""
    return xml, {
      "sphere": (0.85, 0.2, 0.2, 1.0),
      "bin": (0.3, 0.6, 0.35, 1.0),
      "bin_floor": (0.45, 0.75, 0.5, 1.0),
    }

  def _ids(self):
    m = self.mj_model
    return (m.jnt_qposadr[m.joint("sphere").id], int(m.body_mocapid[m.body("bin").id]), m.body("sphere").id)

  def home(self):
    return (0.40, 0.0, 0.15)

  def init_tcp(self, rng):
    noise = jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0) * jnp.array([0.03, 0.03, 0.02])
    return jnp.asarray(self.home(), jnp.float32) + noise

  def sample_layout(self, rng, data, offset, tcp_pos):
    adr, bin_mocap, _ = self._ids()
    k_side, k_s, k_b = jax.random.split(rng, 3)
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    s = jax.random.uniform(k_s, (2,), minval=jnp.array([0.42, 0.04]), maxval=jnp.array([0.54, 0.14]))
    b = jax.random.uniform(k_b, (2,), minval=jnp.array([0.45, 0.08]), maxval=jnp.array([0.58, 0.15]))
    sphere = jnp.array([s[0], side * s[1]]) + offset
    bin_xy = jnp.array([b[0], -side * b[1]]) + offset
    qpos = data.qpos.at[adr : adr + 3].set(jnp.concatenate([sphere, jnp.array([RADIUS])]))
    bin_pos = jnp.concatenate([bin_xy, jnp.zeros(1)])
    data = data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[bin_mocap].set(bin_pos))
    return data, {"bin_pos": bin_pos}, -jnp.ones(())

  def _inside(self, data, info):
    p = data.xpos[self._ids()[2]]
    rel = p[:2] - info["bin_pos"][:2]
    return jnp.all(jnp.abs(rel) < BIN_INNER - RADIUS + 0.002) & (p[2] < 0.03)

  focus_point_names = ("tcp", "sphere", "bin")

  def focus_points(self, data, info):
    return self._tcp_and(data, data.xpos[self._ids()[2]], info["bin_pos"])

  subgoal_names = ("sphere_lifted", "sphere_over_bin")

  def subgoals(self, data, info):
    """The sphere's lowest point 2 cm above the table; its centre inside the bin's inner square
    (at any height: carried over the bin, before it is dropped in)."""
    p = data.xpos[self._ids()[2]]
    over = jnp.all(jnp.abs(p[:2] - info["bin_pos"][:2]) < BIN_INNER)
    return jnp.stack([p[2] - RADIUS > 0.02, over])

  def success(self, data, info):
    return self._inside(data, info)

  def expert_phase(self, pos, quat, data, info):
    return jnp.zeros((), jnp.int32)  # the pick-and-place expert infers its phase itself

  def expert_action(self, pos, quat, grip, phase, data, info):
    p = data.xpos[self._ids()[2]]
    place = info["bin_pos"] + jnp.array([0.0, 0.0, RADIUS])
    action = pick_place.pick_place_action(
      self,
      pos,
      quat,
      data.site_xpos[self.eef_site],
      p,
      jnp.zeros(()),
      place,
      jnp.zeros(()),
      data.qpos[self.finger_qadr],
      RADIUS,
      self._inside(data, info),
      travel_z=0.12,
      release_z=0.075,
    )
    return action, phase
