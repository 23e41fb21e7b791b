"""Ask a running GACGN server for grasps on a box, for two grippers, and check a pose for collision.

Run a server first (`make serve`), then: python examples/python_client.py
Needs only the client package: pip install ./client
"""

import os

import numpy as np
from gacgn_client import GraspPlannerClient

target = os.environ.get("GACGN_TARGET", "localhost:50051")

# A camera 0.7 m from a 12 x 5 x 5 cm box on a table, looking at it from above and in front.
camera_position = np.array([0.45, -0.35, 0.45])
forward = -camera_position / np.linalg.norm(camera_position)
right = np.cross(forward, [0.0, 0.0, 1.0])
right /= np.linalg.norm(right)
T_world_camera = np.eye(4)
T_world_camera[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])  # x right, y down, z forward
T_world_camera[:3, 3] = camera_position

# The world-frame cloud a depth camera would return: the box faces turned to the camera, and the table.
rng = np.random.default_rng(0)
half = np.array([0.06, 0.025, 0.025])
centre = np.array([0.0, 0.0, 0.025])
faces = []
for axis in range(3):
    for sign in (-1.0, 1.0):
        normal = np.zeros(3)
        normal[axis] = sign
        if normal @ (camera_position - (centre + sign * half[axis] * normal)) <= 0:
            continue  # the camera cannot see this face
        face = centre + rng.uniform(-half, half, (1500, 3))
        face[:, axis] = centre[axis] + sign * half[axis]
        faces.append(face)
box = np.concatenate(faces)
table = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.0], (12000, 3))
table = table[(np.abs(table[:, 0]) > half[0]) | (np.abs(table[:, 1]) > half[1])]
points_world = np.concatenate([box, table]).astype(np.float32)
mask = np.arange(len(points_world)) < len(box)  # the box is the target

# Move the box 20 cm along y after grasping it.
T_target = np.eye(4)
T_target[:3, 3] = (0.0, 0.2, 0.0)

with GraspPlannerClient(target, timeout=30.0) as client:
    for gripper in ("panda", "robotiq_2f_140"):
        grasps = client.propose_grasps(
            points_world, mask, T_target, gripper, camera_pose=T_world_camera, points_in_world=True, max_grasps=10
        )
        print(f"{gripper}: {len(grasps)} grasps, widest {grasps.widths.max(initial=0):.3f} m, "
              f"{grasps.timings_ms['candidates']:.0f} ms sampling, rejected {grasps.rejected}")
        if len(grasps):
            T_world_base = grasps.base_poses[0]  # send this pose to the arm; open to grasps.opening_widths[0]
            # Every returned grasp checked again in one call, each at its own opening.
            check = client.check_collision(
                points_world, grasps.base_poses, gripper, camera_pose=T_world_camera, points_in_world=True,
                openings=grasps.opening_widths,
            )
            print(f"  best grasp: score {grasps.scores[0]:.2f}, width {grasps.widths[0]:.3f} m, "
                  f"in collision: {bool(check.in_collision[0])}; {int((~check.in_collision).sum())} of {len(check.in_collision)} "
                  "free at their openings")

# The same task for a Franka Panda standing 45 cm behind the box (its base link, z up, at x = -0.45 m in the
# world frame), the Panda Hand on its flange as Franka mounts it (the preset's default). Only grasps this arm can
# execute come back -- pre-grasp, grasp, lift, and the place at the goal -- each with the arm's joint positions.
T_world_robot = np.eye(4)
T_world_robot[:3, 3] = (-0.45, 0.0, 0.0)
with GraspPlannerClient(target, timeout=30.0) as client:
    grasps = client.propose_grasps(
        points_world, mask, T_target, "panda", camera_pose=T_world_camera, points_in_world=True, max_grasps=10,
        robot={"preset": "panda", "T_world_robot": T_world_robot},
    )
    print(f"panda on a Panda arm: {len(grasps)} reachable grasps, {grasps.timings_ms.get('reach', 0.0):.0f} ms reach check, "
          f"unreachable at start {grasps.rejected['unreachable_start']}, at goal {grasps.rejected['unreachable_goal']}")
    if len(grasps):
        q = np.round(grasps.grasp_joint_positions[0], 2)  # rad, in grasps.joint_names order: seed the arm's planner with it
        print(f"  best grasp: flipped {bool(grasps.flipped[0])}, joints at grasp {q.tolist()}")

# A tool changer carries several grippers: ask once which of them fits this box and this move. One network pass
# serves all three; each gripper gets its own ranked, checked grasps, and the server names the best one.
with GraspPlannerClient(target, timeout=30.0) as client:
    choice = client.best_gripper(
        points_world, mask, ["panda", "panda_large", "robotiq_2f_140"], T_target, camera_pose=T_world_camera,
        points_in_world=True, max_grasps=10,
    )
    for plan in choice.plans:
        print(f"  {plan.gripper_name}: {plan.grasps_found} grasps, best score {plan.best_score:.2f}")
    print(f"best gripper: {choice.name}" + (f", its best grasp {choice.grasps.widths[0]:.3f} m wide" if choice.grasps else ""))
