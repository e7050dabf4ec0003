"""A tiny LIBERO HDF5 file in the exact layout of LIBERO's scripts/create_dataset.py, with a
bright red marker drawn at the true projection of the end effector in both cameras.

Camera maths here is written independently of vdp_jax.convert (quaternions are applied with
Hamilton products, poses composed by hand) so that the converter is checked against it.
"""

from __future__ import annotations

import json

import numpy as np

from vdp_jax import geometry

# LIBERO's documented camera facts: agentview fovy 45, orientation quat, per-scene position;
# eye-in-hand fovy 75 at eef x offset.
AGENTVIEW_QUAT = (0.638, 0.3048, 0.3048, 0.638)
SCENE_POS = {
  "table": (0.6586, 0.0, 1.6104),
  "floor": (0.8966, 0.0, 0.65),
  "living_room": (0.6066, 0.0, 0.96),
  "study": (0.4586, 0.0, 1.6104),
}
OFFSET = np.array([[0, -1, 0, 0.05], [1, 0, 0, 0], [0, 0, 1, -0.097], [0, 0, 0, 1]], float)
RED = np.array([255, 0, 0], np.uint8)


def _hamilton(a, b):
  w1, x1, y1, z1 = a
  w2, x2, y2, z2 = b
  return np.array(
    [
      w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
      w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ]
  )


def rotate(quat_wxyz, vector):
  q = np.asarray(quat_wxyz, float) / np.linalg.norm(quat_wxyz)
  conj = q * np.array([1, -1, -1, -1])
  return _hamilton(_hamilton(q, np.concatenate([[0.0], vector])), conj)[1:]


def agentview_world_to_opencv(scene: str) -> np.ndarray:
  """World -> agentview camera, OpenCV axes: x right = MuJoCo cam x, y down = -y, z fwd = -z."""
  axes = np.stack([rotate(AGENTVIEW_QUAT, e) for e in np.eye(3)])  # rows: cam x, y, z in world
  rotation = np.stack([axes[0], -axes[1], -axes[2]])
  out = np.eye(4)
  out[:3, :3] = rotation
  out[:3, 3] = -rotation @ np.asarray(SCENE_POS[scene])
  return out


def rodrigues(axis_angle):
  angle = np.linalg.norm(axis_angle)
  if angle < 1e-12:
    return np.eye(3)
  k = np.asarray(axis_angle) / angle
  cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
  return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def wrist_world_to_opencv(eef_pos, eef_axis_angle) -> np.ndarray:
  world_eef = np.eye(4)
  world_eef[:3, :3] = rodrigues(eef_axis_angle)
  world_eef[:3, 3] = eef_pos
  return np.linalg.inv(world_eef @ OFFSET)


def fovy_K(fovy, hw):
  f = 0.5 * hw[0] / np.tan(np.radians(fovy) / 2)
  return np.array([[f, 0, hw[1] / 2], [0, f, hw[0] / 2], [0, 0, 1.0]])


def project(point, K, E):
  cam = E[:3, :3] @ point + E[:3, 3]
  return (K @ cam)[:2] / cam[2]


def draw_marker(image, uv):
  """3x3 red square around the pixel containing uv (pixel-centre convention)."""
  col, row = int(np.floor(uv[0])), int(np.floor(uv[1]))
  image[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2] = RED


def scene_xml(scene: str = "table") -> str:
  """A LIBERO-like scene MJCF: fixed cameras in the world, the Panda hand with robosuite's
  eye-in-hand camera and the grip site in the gripper body."""
  pos = " ".join(str(v) for v in SCENE_POS[scene])
  quat = " ".join(str(v) for v in AGENTVIEW_QUAT)
  return f"""<mujoco model="base">
  <compiler angle="radian" meshdir="meshes/"/>
  <worldbody>
    <camera mode="fixed" name="frontview" pos="1.6 0 1.45" quat="0.56 0.43 0.43 0.56"/>
    <camera mode="fixed" name="birdview" pos="-0.2 0 3.0" quat="0.7071 0 0 0.7071"/>
    <camera mode="fixed" name="agentview" pos="{pos}" quat="{quat}"/>
    <body name="robot0_base" pos="-0.66 0 0.912">
      <body name="robot0_link0" pos="0 0 0">
        <body name="robot0_link1" pos="0 0 0.333">
          <joint name="robot0_joint1" pos="0 0 0" axis="0 0 1"/>
          <body name="robot0_link7" pos="0.088 0 0" quat="0.707107 0.707107 0 0">
            <joint name="robot0_joint7" pos="0 0 0" axis="0 0 1"/>
            <body name="robot0_right_hand" pos="0 0 0.1065" quat="0.924 0 0 -0.383">
              <camera mode="fixed" name="robot0_eye_in_hand" pos="0.05 0 0" quat="0 0.707108 0.707108 0" fovy="75"/>
              <body name="gripper0_right_gripper" pos="0 0 0" quat="0.707107 0 0 -0.707107">
                <site name="gripper0_ft_frame" pos="0 0 0" size="0.01"/>
                <site name="gripper0_grip_site" pos="0 0 0.097" size="0.01"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def make_demo(num_steps=10, hw=(32, 32), scene="table", seed=0, noop_steps=(), success=True):
  rng = np.random.default_rng(seed)
  T = num_steps
  ee_pos = np.linspace([-0.05, 0.08, 1.00], [0.05, 0.12, 1.06], T) + rng.normal(0, 0.002, (T, 3))
  # Hand pointing down (180 degrees about x) with a small wobble.
  ee_ori = np.array([np.pi, 0.0, 0.0]) + rng.normal(0, 0.05, (T, 3))
  gripper = np.where(np.arange(T) < T // 2, -1.0, 1.0)
  fingers = np.where(gripper[:, None] > 0, [0.001, -0.001], [0.039, -0.039])
  actions = np.concatenate([rng.uniform(-0.5, 0.5, (T, 6)), gripper[:, None]], 1)
  for t in noop_steps:
    actions[t, :6] = 0.0
    actions[t, 6] = actions[t - 1, 6] if t > 0 else actions[t, 6]
  K_agent, K_wrist = fovy_K(45.0, hw), fovy_K(75.0, hw)
  E_agent = agentview_world_to_opencv(scene)
  agent = rng.integers(0, 60, (T,) + tuple(hw) + (3,)).astype(np.uint8)
  wrist = rng.integers(0, 60, (T,) + tuple(hw) + (3,)).astype(np.uint8)
  for t in range(T):
    draw_marker(agent[t], project(ee_pos[t], K_agent, E_agent))
    draw_marker(wrist[t], project(ee_pos[t], K_wrist, wrist_world_to_opencv(ee_pos[t], ee_ori[t])))
  dones = np.zeros(T, np.uint8)
  rewards = np.zeros(T, np.uint8)
  if success:
    dones[-1] = rewards[-1] = 1
  return {
    "actions": actions,
    "ee_pos": ee_pos,
    "ee_ori": ee_ori,
    "gripper_states": fingers,
    "agentview_upright": agent,
    "wrist_upright": wrist,
    "dones": dones,
    "rewards": rewards,
    "scene": scene,
  }


def write_libero_hdf5(path, demos, instruction="put the bowl on the plate"):
  import h5py

  with h5py.File(path, "w") as f:
    grp = f.create_group("data")
    grp.attrs["env_name"] = "Libero_Tabletop_Manipulation"
    grp.attrs["problem_info"] = json.dumps(
      {
        "problem_name": "libero_tabletop_manipulation",
        "domain_name": "robosuite",
        "language_instruction": instruction,
      }
    )
    grp.attrs["macros_image_convention"] = "opengl"
    grp.attrs["bddl_file_name"] = "libero/bddl_files/libero_spatial/put_the_bowl_on_the_plate.bddl"
    grp.attrs["bddl_file_content"] = "(define (problem LIBERO_Tabletop_Manipulation))"
    grp.attrs["env_args"] = json.dumps(
      {
        "type": 1,
        "env_name": "Libero_Tabletop_Manipulation",
        "env_kwargs": {"camera_heights": 128, "camera_widths": 128},
      }
    )
    total = 0
    for i, demo in enumerate(demos):
      T = len(demo["actions"])
      ep = grp.create_group(f"demo_{i}")
      obs = ep.create_group("obs")
      obs.create_dataset("gripper_states", data=demo["gripper_states"])
      obs.create_dataset("joint_states", data=np.zeros((T, 7)))
      obs.create_dataset("ee_states", data=np.concatenate([demo["ee_pos"], demo["ee_ori"]], 1))
      obs.create_dataset("ee_pos", data=demo["ee_pos"])
      obs.create_dataset("ee_ori", data=demo["ee_ori"])
      # robosuite OpenGL convention: stored upside down.
      obs.create_dataset("agentview_rgb", data=demo["agentview_upright"][:, ::-1])
      obs.create_dataset("eye_in_hand_rgb", data=demo["wrist_upright"][:, ::-1])
      ep.create_dataset("actions", data=demo["actions"])
      ep.create_dataset("states", data=np.zeros((T, 20)))
      ep.create_dataset("robot_states", data=np.zeros((T, 9)))
      ep.create_dataset("rewards", data=demo["rewards"])
      ep.create_dataset("dones", data=demo["dones"])
      ep.attrs["num_samples"] = T
      ep.attrs["model_file"] = scene_xml(demo["scene"])
      ep.attrs["init_state"] = np.zeros(20)
      total += T
    grp.attrs["num_demos"] = len(demos)
    grp.attrs["total"] = total


def _marker_hit(image, uv):
  col, row = int(np.floor(uv[0])), int(np.floor(uv[1]))
  pixel = image[row, col].astype(int)
  return pixel[0] > 180 and pixel[1] < 90 and pixel[2] < 90


def assert_eef_on_markers(episode, cameras):
  obs = episode["steps"]["observation"]
  for t in range(len(episode["steps"]["action"])):
    for cam in cameras:
      image = obs[f"image_{cam}"][t]
      uv, _, valid = geometry.project(
        obs["state"][t, :3], obs[f"intrinsics_{cam}"][t], obs[f"extrinsics_{cam}"][t], image.shape[:2]
      )
      assert bool(valid), (cam, t)
      uv = np.asarray(uv)
      assert _marker_hit(image, uv), (cam, t, uv)
      # The test discriminates flips: the mirrored positions hold no marker.
      height, width = image.shape[:2]
      assert not _marker_hit(image, (uv[0], height - uv[1])) or abs(uv[1] - height / 2) < 2, (cam, t)
