"""Joint-space motion planning for the simulated arm with OMPL (RRTConnect), against ground-truth obstacles,
and execution of joint paths under PyBullet position control (straight Cartesian moves come from
gacgn_sim_eval.kinematics.ArmKinematics.straight_line).

A held object is carried along in the planner's collision checks: it keeps its pose relative to
the gripper base while the arm moves.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from gacgn.core.transforms import pose_from_pq, pq_from_pose
from gacgn_sim_eval.recording import step
from gacgn_sim_eval.robot import Robot

ou.setLogLevel(ou.LOG_ERROR)


class CollisionWorld:
    """Ground-truth collision checks of arm configurations (teleporting the arm, then restoring it)."""

    def __init__(self, robot: Robot, obstacles: list[int], held: int | None = None, margin: float = 0.0) -> None:
        self.robot, self.obstacles, self.held, self.margin = robot, obstacles, held, margin
        self.T_base_held = None
        if held is not None:
            pos, quat = p.getBasePositionAndOrientation(held, physicsClientId=robot.client)
            self.T_base_held = np.linalg.inv(robot.base_pose()) @ pose_from_pq(pos, quat)

    def free(self, q: np.ndarray) -> bool:
        c, r = self.robot.client, self.robot
        for j, v in zip(r.arm, q, strict=True):
            p.resetJointState(r.body, j, float(v), physicsClientId=c)
        bodies = [r.body]
        if self.held is not None:
            pos, quat = pq_from_pose(r.base_pose() @ self.T_base_held)
            p.resetBasePositionAndOrientation(self.held, pos, quat, physicsClientId=c)
            bodies.append(self.held)
        for body in bodies:
            for other in self.obstacles:
                if other == body:
                    continue
                if p.getClosestPoints(body, other, distance=self.margin, physicsClientId=c):
                    return False
        return True


def plan_joint_path(world: CollisionWorld, q_start: np.ndarray, q_goal: np.ndarray, time_limit: float = 3.0, resolution: float = 0.05) -> list[np.ndarray] | None:
    """A collision-free joint path (list of (7,) arrays) from q_start to q_goal, or None."""
    robot = world.robot
    saved = robot.arm_q()
    held_pose = p.getBasePositionAndOrientation(world.held, physicsClientId=robot.client) if world.held is not None else None
    try:
        if not (world.free(q_start) and world.free(q_goal)):
            return None
        space = ob.RealVectorStateSpace(len(q_start))
        bounds = ob.RealVectorBounds(len(q_start))
        for i, (lo, hi) in enumerate(zip(robot.lower, robot.upper, strict=True)):
            bounds.setLow(i, float(lo))
            bounds.setHigh(i, float(hi))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        n = len(q_start)
        setup.setStateValidityChecker(lambda s: world.free(np.array([s[i] for i in range(n)])))
        setup.getSpaceInformation().setStateValidityCheckingResolution(resolution)
        start, goal = space.allocState(), space.allocState()
        for i in range(n):
            start[i], goal[i] = float(q_start[i]), float(q_goal[i])
        setup.setStartAndGoalStates(start, goal)
        setup.setPlanner(og.RRTConnect(setup.getSpaceInformation()))
        if not setup.solve(time_limit) or not setup.haveExactSolutionPath():
            return None
        setup.simplifySolution(1.0)
        path = setup.getSolutionPath()
        path.interpolate(max(10, int(np.ceil(np.abs(q_goal - q_start).max() / 0.05))))
        return [np.array([s[i] for i in range(n)]) for s in path.getStates()]
    finally:
        robot.set_arm(saved)
        if held_pose is not None:
            p.resetBasePositionAndOrientation(world.held, *held_pose, physicsClientId=robot.client)


def follow(robot: Robot, path: list[np.ndarray], steps_per_waypoint: int = 12, settle_steps: int = 60) -> None:
    """Drive the arm through the waypoints under position control, stepping the physics."""
    c = robot.client
    for q in path:
        robot.command_arm(q)
        step(c, steps_per_waypoint)
    step(c, settle_steps)
