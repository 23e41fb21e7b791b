"""The simulated robot: pybullet_data's Franka Panda arm with a parallel-jaw hand generated from a GripperSpec.

The hand is built in code from gacgn.core.grippers.PRESETS (or any GripperSpec), so the simulated and
the requested gripper never disagree: a palm box z in [0, palm_height] and two box fingers, their
inner faces at x = -q and x = +q (q = half the opening, one prismatic joint each), in the
gripper base frame of gacgn.core.grippers. The base frame sits on the arm's flange (panda_link8),
turned like the Panda hand (whose fingers close along the flange's y after its -45 degree turn),
so the Panda preset reproduces the real hand's closing axis.

World frame: z up, the table top at z = 0; the arm's base stands on the table at ROBOT_BASE.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from gacgn.core.gripper_urdf import FINGER_FORCE, FINGER_FRICTION, gripper_links, load_urdf_text
from gacgn.core.grippers import GripperSpec
from gacgn.core.transforms import pose_from_pq, pq_from_pose
from gacgn.data.objects import PYBULLET_DATA
from gacgn_sim_eval.kinematics import ArmKinematics
from gacgn_sim_eval.recording import step

ROBOT_BASE = np.array([-0.45, 0.0, 0.002])
"""Position of the arm's base, m: on the table, 2 mm up so that it never counts as touching it."""
HOME = np.array([0.0, -0.5, 0.0, -2.2, 0.0, 1.8, 0.785])
"""A joint configuration above the table (rad)."""
ARM_JOINTS = 7
FLANGE_TO_BASE_RPY = (0.0, 0.0, math.pi / 4)
"""Gripper base frame relative to panda_link8: the Panda hand's -45 degrees, plus 90 degrees so +x closes."""
UNBOUNDED_SPEED = 1e3
"""m/s: a finger velocity limit no finger reaches, what a position motor has until one is set."""
FINGER_SPEED = 0.05
"""Metres per second per finger when the fingers close or open (the Panda hand's maximum, 0.1 m/s closing; the
Robotiq 2F-140 closes at 0.03-0.25 m/s). Unbounded, PyBullet's position control drives a finger at nearly 2 m/s,
which kicks the object aside when the fingers start wide open."""


def robot_urdf(gripper: GripperSpec) -> str:
    """The Panda arm of pybullet_data (its own hand removed) with the generated hand, as URDF text."""
    source = (PYBULLET_DATA / "franka_panda" / "panda.urdf").read_text()
    meshes = (PYBULLET_DATA / "franka_panda" / "meshes").as_posix()
    source = source.replace("package://meshes", meshes)
    cut = source.index('<joint name="panda_hand_joint"')
    arm = source[:cut]
    return arm + gripper_links(gripper, "panda_link8", FLANGE_TO_BASE_RPY) + "\n</robot>\n"



class Robot:
    """The arm with a generated hand in a PyBullet client."""

    def __init__(self, client: int, gripper: GripperSpec) -> None:
        self.client = client
        self.gripper = gripper
        self._speed_limited = False
        """Whether a finger velocity limit is set (command_fingers replaces it with an unbounded one when asked)."""
        self.body = load_urdf_text(robot_urdf(gripper), client, basePosition=ROBOT_BASE.tolist(), useFixedBase=True)
        names = {p.getJointInfo(self.body, j, physicsClientId=client)[1].decode(): j for j in range(p.getNumJoints(self.body, physicsClientId=client))}
        link_names = {p.getJointInfo(self.body, j, physicsClientId=client)[12].decode(): j for j in range(p.getNumJoints(self.body, physicsClientId=client))}
        self.arm = [names[f"panda_joint{i}"] for i in range(1, 8)]
        self.fingers = [names["finger_left_joint"], names["finger_right_joint"]]
        self.base_link = link_names["gripper_base"]
        info = [p.getJointInfo(self.body, j, physicsClientId=client) for j in self.arm]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        for j in self.fingers:
            p.changeDynamics(self.body, j, lateralFriction=FINGER_FRICTION, spinningFriction=0.1, physicsClientId=client)
        # A gear between the fingers keeps them symmetric about the TCP, as a real parallel gripper's
        # linkage does: without it two force-limited fingers can push the object sideways (as in
        # pybullet_robots/panda/panda_sim_grasp.py and VGN).
        gear = p.createConstraint(
            self.body, self.fingers[0], self.body, self.fingers[1], jointType=p.JOINT_GEAR, jointAxis=[1, 0, 0],
            parentFramePosition=[0, 0, 0], childFramePosition=[0, 0, 0], physicsClientId=client,
        )
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=client)
        self.kinematics = arm_kinematics(gripper)
        self.set_arm(HOME)
        self.set_opening(gripper.max_width)

    def set_arm(self, q: np.ndarray) -> None:
        """Teleport the arm to joint angles q (7,) rad and hold them there."""
        for j, v in zip(self.arm, q, strict=True):
            p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
        p.setJointMotorControlArray(self.body, self.arm, p.POSITION_CONTROL, targetPositions=list(map(float, q)), forces=[240.0] * 7, physicsClientId=self.client)

    def arm_q(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.body, self.arm, physicsClientId=self.client)])

    def set_opening(self, opening: float) -> None:
        """Teleport the fingers to an opening (m) and hold it."""
        q = 0.5 * float(np.clip(opening, self.gripper.min_width, self.gripper.max_width))
        for j in self.fingers:
            p.resetJointState(self.body, j, q, physicsClientId=self.client)
        p.setJointMotorControlArray(self.body, self.fingers, p.POSITION_CONTROL, targetPositions=[q, q], forces=[FINGER_FORCE] * 2, physicsClientId=self.client)

    def opening(self) -> float:
        return float(sum(s[0] for s in p.getJointStates(self.body, self.fingers, physicsClientId=self.client)))

    def command_fingers(self, opening: float, force: float = FINGER_FORCE, speed: float | None = None) -> None:
        """Drive the fingers towards an opening (m) under a force limit (N per finger), at most `speed` (m/s per
        finger; None: unbounded, which squeezes with the whole force once the fingers touch)."""
        q = 0.5 * float(np.clip(opening, self.gripper.min_width, self.gripper.max_width))
        if speed is None and not self._speed_limited:
            p.setJointMotorControlArray(self.body, self.fingers, p.POSITION_CONTROL, targetPositions=[q, q], forces=[force] * 2,
                                        physicsClientId=self.client)
            return
        # Only the one-joint call takes a velocity limit, and a limit once set stays until another replaces it: the
        # squeeze after a bounded close sets one no finger reaches (without it the finger pushed with ~21 of its 70 N).
        self._speed_limited = speed is not None
        for j in self.fingers:
            p.setJointMotorControl2(self.body, j, p.POSITION_CONTROL, targetPosition=q, force=force,
                                    maxVelocity=UNBOUNDED_SPEED if speed is None else speed, physicsClientId=self.client)

    def move_fingers(self, opening: float, speed: float = FINGER_SPEED, settle_steps: int = 60) -> None:
        """Move the fingers to an opening (m) at `speed` (m/s per finger) until they get there or stop on an
        object, then hold it under the full force (the Panda hand's grasp: it closes at its speed, then squeezes).
        A speed-limited position motor pushes a touching finger only as hard as it takes to keep that speed,
        not with the force limit, so the squeeze is a second, unbounded command; the fingers already touch, so
        it kicks nothing. Steps the physics: the travel at `speed` plus settle_steps (1/240 s each)."""
        travel = abs(0.5 * float(np.clip(opening, self.gripper.min_width, self.gripper.max_width)) - 0.5 * self.opening())
        self.command_fingers(opening, speed=speed)
        step(self.client, int(np.ceil(240.0 * travel / speed)) + 12)
        self.command_fingers(opening)
        step(self.client, settle_steps)

    def command_arm(self, q: np.ndarray) -> None:
        p.setJointMotorControlArray(self.body, self.arm, p.POSITION_CONTROL, targetPositions=list(map(float, q)), forces=[240.0] * 7, physicsClientId=self.client)

    def base_pose(self) -> np.ndarray:
        """T_world_base of the gripper (4, 4)."""
        state = p.getLinkState(self.body, self.base_link, computeForwardKinematics=True, physicsClientId=self.client)
        return pose_from_pq(state[4], state[5])

    def pybullet_ik(self, T_world_base: np.ndarray, rng: np.random.Generator, restarts: int = 8) -> np.ndarray | None:
        """PyBullet's own IK, for comparison (bench/bench_ik.py): limit, range and rest lists over every
        movable joint (the 7 arm joints and the 2 fingers, which are pinned at their current opening)."""
        pos, quat = pq_from_pose(T_world_base)
        saved = self.arm_q()
        movable = [j for j in range(p.getNumJoints(self.body, physicsClientId=self.client))
                   if p.getJointInfo(self.body, j, physicsClientId=self.client)[2] != p.JOINT_FIXED]
        fingers = [p.getJointState(self.body, j, physicsClientId=self.client)[0] for j in self.fingers]
        lower = [*self.lower, *fingers]
        upper = [*self.upper, *(f + 1e-6 for f in fingers)]
        rest = [*HOME, *fingers]
        assert len(movable) == len(lower), "the limit lists must cover every movable joint"
        best = None
        try:
            for k, start in enumerate(self.kinematics.starts(None, rng)):
                if k > restarts:
                    break
                for j, v in zip(self.arm, start, strict=True):
                    p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
                q = p.calculateInverseKinematics(
                    self.body, self.base_link, pos, quat, lowerLimits=lower, upperLimits=upper,
                    jointRanges=[u - lo for lo, u in zip(lower, upper, strict=True)], restPoses=rest,
                    maxNumIterations=200, residualThreshold=1e-5, physicsClientId=self.client,
                )[:ARM_JOINTS]
                q = np.asarray(q)
                if self.kinematics.reaches(q, T_world_base):
                    best = q
                    break
        finally:
            for j, v in zip(self.arm, saved, strict=True):
                p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
        return best


def arm_kinematics(gripper: GripperSpec) -> ArmKinematics:
    """Kinematics of the arm carrying this gripper (tip: the gripper base frame), from the simulated URDF."""
    return ArmKinematics(robot_urdf(gripper), "gripper_base", ["finger_left_joint", "finger_right_joint"], ROBOT_BASE, HOME)
