"""A motion-planning solution for PokeCube-v1, in the style of ManiSkill's own Panda solutions
(``mani_skill.examples.motionplanning.panda.solutions``; mani-skill 3.0.1 ships none for this task).

The scene: a peg (0.24 x 0.05 x 0.05 m) lies along the world x axis; the cube (4 cm, yaw within
+-30 degrees) lies 0.1 m beyond the peg's head (+x end), the goal 0.1 m beyond the cube in +x.
Success: the cube's centre within 5 cm of the goal (xy) with the robot static.

The plan: grasp the peg from above behind its middle (closing across it, as ManiSkill's grasps
from the oriented bounding box), lift it 1.5 cm off the table, turn it about z by the cube's yaw
so that the head meets the cube's face flat, bring the head 2 cm behind that face, push 0.12 m
along +x (the 2 cm gap, then the cube's 0.1 m to the goal), and hold still. Each move is
mplib's screw motion, as in ManiSkill's solutions.
"""

from __future__ import annotations

import numpy as np


def cube_yaw(quat_wxyz: np.ndarray) -> float:
  """The cube's rotation about z, folded into [-pi/4, pi/4) (a cube looks the same every 90 deg)."""
  w, x, y, z = (float(v) for v in quat_wxyz)
  yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
  return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def solve(env, seed=None, debug=False, vis=False):
  """Runs the plan in ``env`` (control mode pd_joint_pos) from ``env.reset(seed=seed)``; returns
  the last step's (obs, reward, terminated, truncated, info), or -1 when a motion cannot be
  planned (ManiSkill's solutions' convention)."""
  import sapien  # pylint: disable=import-outside-toplevel
  from mani_skill.examples.motionplanning.base_motionplanner.utils import (  # pylint: disable=import-outside-toplevel
    compute_grasp_info_by_obb,
    get_actor_obb,
  )
  from mani_skill.examples.motionplanning.panda.motionplanner import (  # pylint: disable=import-outside-toplevel
    PandaArmMotionPlanningSolver,
  )
  from transforms3d.euler import euler2quat  # pylint: disable=import-outside-toplevel

  env.reset(seed=seed)
  assert env.unwrapped.control_mode in ("pd_joint_pos", "pd_joint_pos_vel"), env.unwrapped.control_mode
  planner = PandaArmMotionPlanningSolver(
    env,
    debug=debug,
    vis=vis,
    base_pose=env.unwrapped.agent.robot.pose,
    visualize_target_grasp_pose=vis,
    print_env_info=False,
  )
  base = env.unwrapped
  finger_length = 0.025

  # Grasp: from above, closing across the peg, 5 cm behind its middle (the head stays free).
  obb = get_actor_obb(base.peg)
  approaching = np.array([0.0, 0.0, -1.0])
  target_closing = base.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
  grasp_info = compute_grasp_info_by_obb(obb, approaching=approaching, target_closing=target_closing, depth=finger_length)
  peg_axis = base.peg.pose.to_transformation_matrix()[0, :3, 0].cpu().numpy()
  center = grasp_info["center"] - 0.05 * peg_axis
  grasp_pose = base.agent.build_grasp_pose(approaching, grasp_info["closing"], center)

  if planner.move_to_pose_with_screw(grasp_pose * sapien.Pose([0, 0, -0.05])) == -1:
    return -1
  if planner.move_to_pose_with_screw(grasp_pose) == -1:
    return -1
  planner.close_gripper()
  lift_pose = sapien.Pose([0, 0, 0.015]) * grasp_pose
  if planner.move_to_pose_with_screw(lift_pose) == -1:
    return -1

  # The peg as held: where the tcp must be for a wanted peg pose.
  peg_pose = base.peg.pose.sp
  peg_from_tcp = peg_pose.inv() * base.agent.tcp.pose.sp
  cube = base.cube.pose.sp
  yaw = cube_yaw(cube.q)
  rotation = sapien.Pose(q=euler2quat(0, 0, yaw))
  head_offset = base.peg_half_length
  # Head 2 cm behind the cube's face (in the cube's frame), the peg turned by the cube's yaw.
  head_target = cube.p + rotation.to_transformation_matrix()[:3, :3] @ np.array(
    [-(base.cube_half_size + 0.02), 0.0, 0.0]
  )
  peg_target_p = head_target - rotation.to_transformation_matrix()[:3, :3] @ np.array([head_offset, 0.0, 0.0])
  peg_target = sapien.Pose(np.array([peg_target_p[0], peg_target_p[1], peg_pose.p[2]]), (rotation * sapien.Pose(q=peg_pose.q)).q)
  pre_push = peg_target * peg_from_tcp
  above = sapien.Pose([0, 0, 0.04]) * pre_push
  if planner.move_to_pose_with_screw(above) == -1:
    return -1
  if planner.move_to_pose_with_screw(pre_push) == -1:
    return -1
  push = sapien.Pose([0.02 + 0.1, 0, 0]) * pre_push
  if planner.move_to_pose_with_screw(push) == -1:
    return -1
  result = planner.close_gripper(t=8)  # holds the arm still: success needs a static robot
  planner.close()
  return result
