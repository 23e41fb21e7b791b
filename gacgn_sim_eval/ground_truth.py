"""Ground-truth feasibility of grasps in the simulated scene, with PyBullet's exact collision queries.

A floating copy of the generated hand (sim_eval.robot.gripper_urdf) is placed at a gripper base
pose with the fingers at the grasp's opening; the pose is in collision when it penetrates the
table or any object by more than `tolerance`. At the goal, the target object is moved by
T_target first, and the hand is checked against everything but the target, and the moved target
against everything else (resting contact with the table, within tolerance, is allowed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from gacgn.core.gripper_urdf import gripper_urdf, load_urdf_text
from gacgn.core.grippers import GripperSpec
from gacgn.core.transforms import pose_from_pq, pq_from_pose

PARKED = [0.0, 0.0, -5.0]
"""Where the floating hand waits when not in use (under the table, touching nothing)."""


@dataclass
class Feasibility:
    """start / goal: the pose is collision-free; start_contacts / goal_contacts: the bodies hit."""

    start: bool
    goal: bool
    start_contacts: list[int]
    goal_contacts: list[int]


class GroundTruthChecker:
    """Exact collision checks of gripper poses in a PyBullet client holding `obstacles` (table + objects)."""

    def __init__(self, client: int, gripper: GripperSpec, tolerance: float = 0.001) -> None:
        self.client = client
        self.gripper = gripper
        self.tolerance = tolerance
        self.hand = load_urdf_text(gripper_urdf(gripper), client, basePosition=PARKED, useFixedBase=True)
        self.fingers = [1, 2]  # finger_left_joint, finger_right_joint (joint 0 is the fixed mount)

    def _place(self, T_world_base: np.ndarray, opening: float) -> None:
        pos, quat = pq_from_pose(T_world_base)
        p.resetBasePositionAndOrientation(self.hand, pos, quat, physicsClientId=self.client)
        q = 0.5 * float(np.clip(opening, self.gripper.min_width, self.gripper.max_width))
        for j in self.fingers:
            p.resetJointState(self.hand, j, q, physicsClientId=self.client)

    def _hits(self, body: int, others: list[int], tolerance: float) -> list[int]:
        hits = []
        for other in others:
            points = p.getClosestPoints(body, other, distance=0.0, physicsClientId=self.client)
            if any(pt[8] < -tolerance for pt in points):
                hits.append(other)
        return hits

    def check(
        self, T_world_base: np.ndarray, opening: float, obstacles: list[int], target: int, T_target: np.ndarray, resting_tolerance: float = 0.003
    ) -> Feasibility:
        """Start and goal feasibility of one grasp (base pose (4, 4), opening m) for the target body."""
        self._place(T_world_base, opening)
        start_hits = self._hits(self.hand, obstacles, self.tolerance)
        pos, quat = p.getBasePositionAndOrientation(target, physicsClientId=self.client)
        T_obj = pose_from_pq(pos, quat)
        gpos, gquat = pq_from_pose(T_target @ T_obj)
        p.resetBasePositionAndOrientation(target, gpos, gquat, physicsClientId=self.client)
        self._place(T_target @ T_world_base, opening)
        others = [o for o in obstacles if o != target]
        goal_hits = self._hits(self.hand, others, self.tolerance) + self._hits(target, others, resting_tolerance)
        p.resetBasePositionAndOrientation(target, pos, quat, physicsClientId=self.client)
        p.resetBasePositionAndOrientation(self.hand, PARKED, [0, 0, 0, 1], physicsClientId=self.client)
        return Feasibility(not start_hits, not goal_hits, start_hits, sorted(set(goal_hits)))
