"""Quaternion / axis-angle helpers (MuJoCo quaternion order w, x, y, z), pure jnp.

Used for the 7-D action's delta axis-angle and the 8-D state's eef axis-angle
(the action / state conventions of vdp_jax.envs.base).
"""

from __future__ import annotations

import jax.numpy as jnp


def quat_mul(a, b):
  """Hamilton product a * b of (..., 4) quaternions."""
  aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
  bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
  return jnp.stack(
    [
      aw * bw - ax * bx - ay * by - az * bz,
      aw * bx + ax * bw + ay * bz - az * by,
      aw * by - ax * bz + ay * bw + az * bx,
      aw * bz + ax * by - ay * bx + az * bw,
    ],
    axis=-1,
  )


def axis_angle_to_quat(aa):
  """(..., 3) rotation vector -> (..., 4) unit quaternion; smooth at zero."""
  angle = jnp.linalg.norm(aa, axis=-1, keepdims=True)
  half = 0.5 * angle
  # sin(x/2)/x -> 1/2 at 0; the where keeps gradients finite.
  safe = jnp.where(angle > 1e-8, angle, 1.0)
  scale = jnp.where(angle > 1e-8, jnp.sin(half) / safe, 0.5 - angle**2 / 48.0)
  return jnp.concatenate([jnp.cos(half), aa * scale], axis=-1)


def quat_to_axis_angle(q):
  """(..., 4) quaternion -> (..., 3) rotation vector with angle in [0, pi]."""
  q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
  q = jnp.where(q[..., :1] < 0, -q, q)  # the shorter of the two equivalent rotations
  vec = q[..., 1:]
  sin_half = jnp.linalg.norm(vec, axis=-1, keepdims=True)
  angle = 2.0 * jnp.arctan2(sin_half, q[..., :1])
  safe = jnp.where(sin_half > 1e-8, sin_half, 1.0)
  scale = jnp.where(sin_half > 1e-8, angle / safe, 2.0)
  return vec * scale


def yaw_quat(yaw):
  """Rotation about world z by ``yaw`` (...,) -> (..., 4)."""
  half = 0.5 * jnp.asarray(yaw)
  zeros = jnp.zeros_like(half)
  return jnp.stack([jnp.cos(half), zeros, zeros, jnp.sin(half)], axis=-1)


def quat_to_mat(q):
  """(..., 4) unit quaternion -> (..., 3, 3) rotation matrix."""
  w, x, y, z = jnp.moveaxis(q, -1, 0)
  return jnp.stack(
    [
      jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
      jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
      jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ],
    -2,
  )


def quat_yaw(q):
  """Yaw (rotation about z) of (..., 4) quaternions, in (-pi, pi]."""
  w, x, y, z = jnp.moveaxis(q, -1, 0)
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def rotation_angle(rot):
  """(...,) rotation angle in [0, pi] (rad) of (..., 3, 3) rotation matrices.

  atan2 of sin (half the norm of the skew part's axis vector) and cos ((trace - 1) / 2): exact to
  float32 rounding at every angle, where arccos of the trace alone loses small angles (a degree's
  cosine differs from 1 by 1.5e-4)."""
  axis = jnp.stack(
    [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]], -1
  )
  cos = (jnp.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0
  return jnp.arctan2(jnp.linalg.norm(axis, axis=-1) / 2.0, cos)


def vector_angle(a, b):
  """(...,) angle in [0, pi] (rad) between (..., 3) vectors, by atan2 of |a x b| and a . b (exact
  at small angles, unlike arccos of the normalised dot product)."""
  return jnp.arctan2(jnp.linalg.norm(jnp.cross(a, b), axis=-1), jnp.sum(a * b, axis=-1))
