"""Tabletop MJCF scene built in code: table, floating Panda-style gripper, lights, cameras.

The scene hosts the five task families of the paper's simulation benchmark (Sec. IV, ManiSkill
table: poke cube, place sphere, hook cube, stack pyramid, insert peg). Only geoms that both
MJX collision and ``mjx.ray`` support are used (plane, sphere, capsule, box): MJX has no
cylinder-box collision and ``mjx.ray`` has no cylinder. Every rendered geom has a material,
since ``mjx.ray`` filters on ``mat_rgba`` and the MuJoCo renderer colours from it.

Frames and units (metres, radians):
  * world: z up, the table top is the plane z = 0, the robot faces +x.
  * hand (end effector): a free body welded to a mocap target. Its frame is the tool centre
    point (TCP) between the fingertips, with identity orientation when the gripper points
    straight down, so the 8-D state's axis-angle is near zero in normal use (no +-pi wrap).
    The fingers slide along the hand's y axis; each finger's qpos is its distance from the
    TCP plane (0 closed, ``FINGER_OPEN`` fully open).
  * cameras: MuJoCo cameras look along their -z with y up; ``render.camera_matrices`` turns
    them into OpenCV world -> camera extrinsics.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

# Finger travel (each side) and the pad geometry; Panda's hand opens 8 cm in total.
FINGER_OPEN = 0.04
FINGER_HALF = (0.008, 0.006, 0.022)  # half extents (x, y, z) of a finger box
PALM_HALF = (0.02, 0.07, 0.012)
# The TCP sits 1.1 cm above the fingertips, so an object centred on it is between the pads and
# a 1.2 cm-radius peg held at the TCP can rest on the table without the fingers touching it.
FINGER_TIP_BELOW_TCP = 0.011
FINGER_Z = FINGER_HALF[2] - FINGER_TIP_BELOW_TCP  # finger box centre height above the TCP
PALM_Z = FINGER_Z + FINGER_HALF[2] + PALM_HALF[2]  # palm centre height above the TCP
TABLE_HALF = (0.5, 0.5)

# Collision bit masks: keep the pair list short (MJX cost grows with every candidate pair).
BIT_TABLE = 1
BIT_GRIPPER = 2
BIT_OBJECT = 4


@dataclasses.dataclass(frozen=True)
class CameraSpec:
  """A camera fixed in the world (``lookat`` given) or attached to the hand (``wrist``).

  Attributes:
    name: MJCF camera name; also the ``<cam>`` suffix of the observation keys.
    pos: camera centre, world frame for fixed cameras, hand frame for wrist cameras.
    lookat: world point at the image centre (fixed cameras) or hand-frame point (wrist).
    fovy: vertical field of view in degrees (MuJoCo's convention; K follows from it).
    up: world (or hand) direction that appears upward in the image.
    wrist: attach to the hand body instead of the world.
  """

  name: str
  pos: tuple[float, float, float]
  lookat: tuple[float, float, float]
  fovy: float = 45.0
  up: tuple[float, float, float] = (0.0, 0.0, 1.0)
  wrist: bool = False

  def xyaxes(self) -> np.ndarray:
    """MuJoCo ``xyaxes`` (camera x right, y up, looking along -z) for this pose, shape (6,)."""
    forward = np.asarray(self.lookat, np.float64) - np.asarray(self.pos, np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(self.up, np.float64))
    if np.linalg.norm(right) < 1e-9:
      raise ValueError(f"camera {self.name!r}: 'up' {self.up} is parallel to the view direction")
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.concatenate([right, up])


# Third-person camera in front of the table, looking back at the robot's workspace.
FRONT_CAMERA = CameraSpec("front", pos=(0.88, 0.0, 0.42), lookat=(0.48, 0.0, 0.0), fovy=50.0)
# Wrist camera behind the palm, looking down past the fingers (hand frame).
WRIST_CAMERA = CameraSpec(
  "wrist", pos=(-0.09, 0.0, 0.10), lookat=(0.05, 0.0, -0.05), fovy=70.0, up=(1.0, 0.0, 0.0), wrist=True
)


def _fmt(values: Sequence[float]) -> str:
  return " ".join(f"{float(v):.6g}" for v in values)


def camera_xml(cam: CameraSpec) -> str:
  return (
    f'<camera name="{cam.name}" pos="{_fmt(cam.pos)}" xyaxes="{_fmt(cam.xyaxes())}" fovy="{cam.fovy:.6g}"/>'
  )


def gripper_xml(home: Sequence[float], wrist_cameras: Sequence[CameraSpec] = (), tool_xml: str = "") -> str:
  """The free hand (palm + two sliding fingers, optional rigid tool), its mocap target."""
  fx, fy, fz = FINGER_HALF
  px, py, pz = PALM_HALF
  cams = "\n      ".join(camera_xml(c) for c in wrist_cameras)
  grip = f'contype="{BIT_GRIPPER}" conaffinity="{BIT_OBJECT}"'
  return f"""
    <body name="hand_target" mocap="true" pos="{_fmt(home)}"/>
    <body name="hand" pos="{_fmt(home)}" gravcomp="1">
      <freejoint name="hand_free"/>
      <site name="eef" pos="0 0 0" size="0.004" rgba="1 0 0 0" group="4"/>
      <geom name="palm" type="box" size="{px} {py} {pz}" pos="0 0 {PALM_Z}" material="gripper"
            mass="0.5" {grip}/>
      <geom name="wrist_link" type="capsule" size="0.025 0.03" pos="0 0 {PALM_Z + pz + 0.03}"
            material="gripper_dark" mass="0.1" contype="0" conaffinity="0"/>
      {cams}
      {tool_xml}
      <body name="finger_left" pos="0 0 {FINGER_Z}" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" damping="2"
               armature="0.01"/>
        <geom name="finger_left" type="box" size="{fx} {fy} {fz}" pos="0 {fy} 0" material="finger"
              mass="0.05" friction="1.5 0.01 0.001" {grip}/>
      </body>
      <body name="finger_right" pos="0 0 {FINGER_Z}" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" damping="2"
               armature="0.01"/>
        <geom name="finger_right" type="box" size="{fx} {fy} {fz}" pos="0 {-fy} 0" material="finger"
              mass="0.05" friction="1.5 0.01 0.001" {grip}/>
      </body>
    </body>"""


BASE_MATERIALS = {
  "table": (0.62, 0.50, 0.38, 1.0),
  "gripper": (0.85, 0.85, 0.88, 1.0),
  "gripper_dark": (0.25, 0.25, 0.28, 1.0),
  "finger": (0.15, 0.15, 0.17, 1.0),
}


def build_xml(
  objects_xml: str,
  materials: dict[str, tuple[float, float, float, float]],
  cameras: Sequence[CameraSpec],
  home: Sequence[float] = (0.45, 0.0, 0.2),
  timestep: float = 0.005,
  iterations: int = 4,
  ls_iterations: int = 6,
  light_dir: Sequence[float] = (-0.35, 0.25, -1.0),
  tool_xml: str = "",
  contact_xml: str = "",
) -> str:
  """MJCF text of the tabletop scene with the task's objects.

  Args:
    objects_xml: worldbody children of the task (bodies, mocap markers).
    materials: task materials by name -> rgba, added to the base ones.
    cameras: fixed and wrist cameras (``CameraSpec.wrist`` picks the parent).
    home: initial TCP position (world).
    timestep: physics step (s); the env runs ``substeps`` of these per control step.
    iterations, ls_iterations: solver iterations; few suffice for these light contacts and
      each costs time in MJX.
    light_dir: direction of the directional key light (also the renderer's light).
    tool_xml: geoms rigidly attached to the hand (a tool held in a perfect grasp).
    contact_xml: children of <contact> (excludes that prune collision pairs).

  Returns:
    The MJCF string.
  """
  all_materials = {**BASE_MATERIALS, **materials}
  mats = "\n    ".join(
    f'<material name="{k}" rgba="{_fmt(v)}" specular="0.1" shininess="0.1"/>'
    for k, v in all_materials.items()
  )
  fixed = "\n    ".join(camera_xml(c) for c in cameras if not c.wrist)
  wrist = [c for c in cameras if c.wrist]
  d = np.asarray(light_dir, np.float64)
  d = d / np.linalg.norm(d)
  return f"""<mujoco model="vdp_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" iterations="{iterations}" ls_iterations="{ls_iterations}"
          integrator="Euler" cone="pyramidal" impratio="10">
    <flag eulerdamp="disable"/>
  </option>
  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0 0 0" specular="0 0 0"/>
    <quality shadowsize="0"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001" condim="3"/>
  </default>
  <asset>
    {mats}
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0 0 2" dir="{_fmt(d)}" diffuse="0.7 0.7 0.7"
           specular="0 0 0" castshadow="false"/>
    <!-- priority: the table's low friction governs every object-table contact -->
    <geom name="table" type="plane" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.01" pos="0.45 0 0"
          material="table" contype="{BIT_TABLE}" conaffinity="{BIT_OBJECT}" friction="0.3 0.005 0.0001"
          priority="1"/>
    {fixed}
    {gripper_xml(home, wrist, tool_xml)}
    {objects_xml}
  </worldbody>
  <contact>
    {contact_xml}
  </contact>
  <equality>
    <weld name="hand_weld" body1="hand" body2="hand_target" solref="0.02 1" solimp="0.95 0.99 0.001"/>
  </equality>
  <actuator>
    <!-- kv damps the fingers so closing does not slap (and eject) a light object -->
    <position name="finger_left" joint="finger_left" kp="300" kv="8" forcerange="-15 15"
              ctrlrange="0 {FINGER_OPEN}"/>
    <position name="finger_right" joint="finger_right" kp="300" kv="8" forcerange="-15 15"
              ctrlrange="0 {FINGER_OPEN}"/>
  </actuator>
</mujoco>"""
