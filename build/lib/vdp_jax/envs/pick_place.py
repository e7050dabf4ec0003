"""Shared scripted pick-and-place expert for grasping tasks (place sphere, stack, insert).

The expert's motion targets are computed from the commanded TCP pose; its grasp predicates
(object between the fingers, fingers closed on it) from the measured state. So when a chunk is
planned by iterating it with the state held still (``TabletopEnv.expert_chunk``), a grasped
object stays "grasped" and the commanded pose carries on lifting / transporting it.
"""

from __future__ import annotations

import jax.numpy as jnp

from vdp_jax.envs import base, rotations


def pick_place_action(
  env: base.TabletopEnv,
  pos,
  quat,
  tcp,
  obj_pos,
  obj_yaw,
  place_pos,
  place_yaw,
  fingers,
  grasp_width: float,
  released,
  travel_z: float = 0.12,
  release_z: float | None = None,
  grasp_z: float | None = None,
  place_tol: float = 0.004,
  slow_z: float = 0.03,
  yaw_ref=None,
):
  """7-D action for one pick-and-place step.

  Args:
    env: the task env (for its step limits).
    pos, quat: commanded TCP pose.
    tcp: (3,) measured TCP position.
    obj_pos: (3,) measured object centre; obj_yaw: its yaw (the grasp aligns with it).
    place_pos: (3,) where the object centre must end; place_yaw: its yaw there.
    fingers: (2,) measured finger qpos.
    grasp_width: finger qpos when closed on the object (half its width across the fingers).
    released: bool, the object is already placed (then retreat upwards with the gripper open).
    travel_z: TCP height for transport.
    release_z: TCP height at which to open (default: the place height).
    grasp_z: TCP height for the grasp (default: the object centre).
    place_tol: xy tolerance before descending onto the place pose.
    slow_z: below this height above the target, descend at half speed.
    yaw_ref: hand yaw the grasp should be close to (default: the current one); a square
      object can be taken at any multiple of 90 degrees.
  """
  cfg = env.config
  grasp_z = obj_pos[2] if grasp_z is None else grasp_z
  release_z = place_pos[2] if release_z is None else release_z
  # Measured predicates.
  closed_on = jnp.all(fingers < grasp_width + 0.004) & jnp.all(fingers > grasp_width - 0.012)
  yaw_pick = _nearest_symmetric_yaw(obj_yaw, rotations.quat_yaw(quat) if yaw_ref is None else yaw_ref)
  # Targets.
  above_obj = jnp.concatenate([obj_pos[:2], jnp.array([travel_z])])
  at_obj = jnp.concatenate([obj_pos[:2], jnp.array([grasp_z])])
  above_place = jnp.concatenate([place_pos[:2], jnp.array([travel_z])])
  at_place = jnp.concatenate([place_pos[:2], jnp.array([release_z])])
  xy_at_obj = jnp.linalg.norm(pos[:2] - obj_pos[:2]) < place_tol
  xy_at_place = jnp.linalg.norm(pos[:2] - place_pos[:2]) < place_tol
  low = pos[2] < travel_z - 0.01
  tcp_at_grasp = jnp.abs(pos[2] - grasp_z) < 0.004
  # Grasped (measured): fingers closed on an object that sits between them.
  holding = closed_on & (jnp.linalg.norm(obj_pos - tcp) < 0.02)

  def go(target, yaw, grip, speed=1.0):
    return base.step_toward(pos, quat, target, yaw, grip, cfg.max_pos_step * speed, cfg.max_rot_step)

  retreat = go(jnp.concatenate([pos[:2], jnp.array([travel_z])]), rotations.quat_yaw(quat), -1.0)
  # Carrying: lift, travel, descend (slowly near the goal), open at the place pose.
  near_place_z = pos[2] < release_z + slow_z
  carry = jnp.where(
    xy_at_place,
    jnp.where(
      jnp.abs(pos[2] - release_z) < 0.003,
      go(at_place, place_yaw, -1.0),
      go(at_place, place_yaw, 1.0, jnp.where(near_place_z, 0.5, 1.0)),
    ),
    jnp.where(
      low & ~xy_at_place & (jnp.linalg.norm(pos[:2] - place_pos[:2]) > 0.02),
      go(jnp.concatenate([pos[:2], jnp.array([travel_z])]), place_yaw, 1.0),
      go(above_place, place_yaw, 1.0),
    ),
  )
  # Approaching: above the object, descend open, close when at the grasp height.
  approach = jnp.where(
    xy_at_obj,
    jnp.where(
      tcp_at_grasp,
      go(at_obj, yaw_pick, 1.0),
      go(at_obj, yaw_pick, -1.0, jnp.where(pos[2] < grasp_z + slow_z, 0.5, 1.0)),
    ),
    jnp.where(
      low & (jnp.linalg.norm(pos[:2] - obj_pos[:2]) > 0.02),
      go(jnp.concatenate([pos[:2], jnp.array([travel_z])]), yaw_pick, -1.0),
      go(above_obj, yaw_pick, -1.0),
    ),
  )
  return jnp.where(released, retreat, jnp.where(holding, carry, approach))


def _nearest_symmetric_yaw(obj_yaw, hand_yaw):
  """Grasp yaw equivalent to ``obj_yaw`` under the 90-degree symmetry of a square object,
  closest to the hand's current yaw (so the hand never turns more than 45 degrees)."""
  diff = obj_yaw - hand_yaw
  diff = diff - (jnp.pi / 2) * jnp.round(diff / (jnp.pi / 2))
  return hand_yaw + diff
