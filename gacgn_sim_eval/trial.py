"""One pick-and-place trial: a settled scene of held-out objects, a single-view cloud, a target transform,
grasps requested through the gRPC client, ground-truth feasibility, and execution with the arm.

World frame: z up, table top z = 0 (gacgn.data.scenes), the arm at gacgn_sim_eval.robot.ROBOT_BASE.
The protocol of a grasp: ground-truth collision checks at start and goal; for a feasible grasp, the
kinematic chain (gacgn_sim_eval.reach: pre-grasp 8 cm back along the approach, approach, lift 12 cm,
goal pre-place 12 cm above T_target * T_grasp, place), for the grasp and its 180 deg twin; a grasp with
no reachable chain is recorded `unreachable` with its stage and never executed. A reachable one is
executed along its chain: a joint-space path with OMPL around the ground-truth obstacles to the
pre-grasp, the approach, close under force control, the lift, a planned carry (the object in the
collision checks), the place, open fully, retreat.
Success (the paper's criterion): grasped, lifted, carried without a drop, placed and released, the
object resting within 5 cm and 30 degrees of its goal pose; the strict criterion (2 cm, 15 degrees) is
recorded beside it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from gacgn.core.transforms import pose_from_pq, pq_from_pose
from gacgn.data.objects import ObjectModel
from gacgn.data.scenes import CameraConfig, SceneConfig, Simulator, render, sample_camera
from gacgn_sim_eval.ground_truth import GroundTruthChecker
from gacgn_sim_eval.motion import CollisionWorld, follow, plan_joint_path
from gacgn_sim_eval.reach import Chain, ReachConfig, plan_chain
from gacgn_sim_eval.recording import step
from gacgn_sim_eval.robot import FINGER_SPEED, HOME, Robot

FAILURES = ("no_grasp", "start_collision", "goal_collision", "unreachable", "no_path", "slipped", "dropped", "misplaced")
"""Failure causes, in protocol order (unreachable: no kinematic chain, never executed; no_path: OMPL found no
collision-free joint path to the pre-grasp or for the carry, during execution)."""


@dataclass(frozen=True)
class TrialConfig:
    """Lengths in metres, angles in degrees."""

    pre_grasp: float = 0.08
    lift: float = 0.12
    position_tolerance: float = 0.05
    angle_tolerance_deg: float = 30.0
    """The paper's success criterion: the object rests within these of its goal pose."""
    strict_position_tolerance: float = 0.02
    strict_angle_tolerance_deg: float = 15.0
    """The strict criterion, reported beside the paper's."""
    move_range: float = 0.2
    """T_target moves the object by up to this in x and y."""
    grasps_per_trial: int = 6
    finger_speed: float | None = FINGER_SPEED
    """m/s per finger while the fingers close, then they squeeze with the full force (`--finger-speed`; the default
    gacgn_sim_eval.robot.FINGER_SPEED is the Panda hand's); None: PyBullet's unbounded position motor (nearly 2 m/s,
    `--finger-speed unbounded`), the protocol of the runs before 2026-12-18, whose fingers at times passed through a
    thin part of the object and could not open again (docs/decisions.md, 2026-12-18: the close)."""
    release_speed: float | None = FINGER_SPEED
    """m/s per finger while the fingers open to let go of the placed object (`--release`); None: the unbounded motor.
    Opened by the unbounded motor, the fingers kicked objects the hand had set down within 1-2 cm of their goal 4-6 cm
    away (docs/decisions.md, 2026-12-17: the release)."""
    release_gap: float | None = 0.02
    """Metres per finger the fingers open beyond where they hold the object to let go (at most max_width), before
    the hand backs off along its approach; None: fully open (max_width), which can push a neighbour."""
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(width=320, height=240, fx=270.0, fy=270.0))
    scene: SceneConfig = field(default_factory=lambda: SceneConfig(min_objects=4, max_objects=7))


RELEASES = {
    "gentle": {"release_speed": TrialConfig.release_speed, "release_gap": TrialConfig.release_gap},
    "wide": {"release_speed": None, "release_gap": None},
}
"""TrialConfig's release settings by name (`gacgn-sim-eval run --release`): gentle, the default; wide, fully open under
the unbounded motor, the protocol of the runs before it."""


@dataclass
class Observation:
    """What a method gets for one trial, world frame: the cloud (N, 3) m, the target mask (N,), T_world_camera
    and T_target (4, 4), the camera's intrinsics, how many grasps to propose, the trial's seed, and the opening
    margin (m per finger) and start check (target_in_start) the planners are asked for (None: the planner's default).
    target_model and T_world_object are ground truth that only oracle methods read; `shared` is a per-trial
    memo through which methods on one planner share its request."""

    points_world: np.ndarray
    mask: np.ndarray
    T_world_camera: np.ndarray
    T_target: np.ndarray
    camera: CameraConfig = field(default_factory=CameraConfig)
    max_grasps: int = 50
    seed: int = 0
    opening_margin: float | None = None
    target_in_start: bool | None = None
    target_model: ObjectModel | None = None
    T_world_object: np.ndarray | None = None
    shared: dict = field(default_factory=dict)


@dataclass
class GraspOutcome:
    """What became of one proposed grasp; T_world_base (16 floats, row-major 4x4) and opening (m) as proposed."""

    start_feasible: bool
    goal_feasible: bool
    T_world_base: list[float] = field(default_factory=list)
    opening: float = float("nan")
    reachable: bool = False
    flipped: bool = False
    """The 180 deg twin was the variant executed."""
    joint_targets: dict[str, list[float]] = field(default_factory=dict)
    """The chain's joint angles (rad) by stage: pre_grasp, grasp, lifted, goal_pre, place."""
    executed: bool = False
    success: bool = False
    """The paper's criterion (TrialConfig.position_tolerance / angle_tolerance_deg)."""
    success_strict: bool = False
    failure: str = ""
    stage: str = ""
    """Where it stopped: for unreachable a gacgn_sim_eval.reach.STAGES entry; for no_path pre_grasp_plan or carry_plan."""
    position_error: float = float("nan")
    angle_error_deg: float = float("nan")
    placed_position_error: float = float("nan")
    """m: the object's distance from its goal with the hand at the place pose, before the fingers let go (what the
    grasp and carry left; position_error is after the release and the retreat)."""
    placed_angle_error_deg: float = float("nan")
    """The object's rotation from its goal pose at that moment (deg)."""
    carry_shift: float = float("nan")
    carry_turn_deg: float = float("nan")
    """How far (m) and by how much (deg) the object moved in the hand during the carry (lifted to above the goal)."""
    place_shift: float = float("nan")
    place_turn_deg: float = float("nan")
    """The same during the place (above the goal down to the place pose), where the table can push it."""
    held_opening: float = float("nan")
    released_opening: float = float("nan")
    """m: the fingers' opening holding the object at the place pose, and after the release, before the retreat (the
    hold plus 2 release_gap, or max_width, where nothing stops them)."""
    held_after_retreat: bool = False
    """The object still touched the hand after the retreat: the hand could not let go of it."""

    def as_dict(self) -> dict:
        return asdict(self)


def in_hand(robot: Robot, body: int) -> np.ndarray:
    """The body's pose (4, 4) in the hand's base frame."""
    return np.linalg.inv(robot.base_pose()) @ pose_from_pq(*p.getBasePositionAndOrientation(body, physicsClientId=robot.client))


def rotation_deg(A: np.ndarray, B: np.ndarray) -> float:
    """The angle (deg) of the rotation between two poses (4, 4), in [0, 180]."""
    return float(np.degrees(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).magnitude()))


class TrialWorld:
    """A settled scene with a robot and a ground-truth checker in one PyBullet client."""

    def __init__(self, sim: Simulator, models: list[ObjectModel], gripper, rng: np.random.Generator, config: TrialConfig = TrialConfig()) -> None:
        self.sim, self.config, self.gripper = sim, config, gripper
        self.settled = sim.settle(models, rng)
        self.client = sim.client
        self.objects = list(sim.bodies)
        self.obstacles = [sim.table, *self.objects]
        self.robot = Robot(self.client, gripper)
        self.checker = GroundTruthChecker(self.client, gripper)

    def resting_alone(self) -> list[int]:
        """Indices of objects that touch the table and nothing else: moved by a planar T_target, they stay put."""
        p.performCollisionDetection(physicsClientId=self.client)
        out = []
        for i, body in enumerate(self.objects):
            others = [o for o in self.objects if o != body]
            on_table = bool(p.getContactPoints(body, self.sim.table, physicsClientId=self.client))
            leaning = any(p.getClosestPoints(body, o, distance=0.001, physicsClientId=self.client) for o in others)
            if on_table and not leaning:
                out.append(i)
        return out

    def observe(self, target_index: int, rng: np.random.Generator, min_points: int = 80) -> Observation | None:
        """A random view in which the target shows at least min_points points, and a free target transform."""
        meshes = self.settled.posed_meshes()
        for _ in range(6):
            T_wc = sample_camera(self.config.camera, rng)
            view = render(meshes, T_wc, self.config.camera)
            mask = view.labels == target_index + 1
            if mask.sum() >= min_points:
                break
        else:
            return None
        points_world = view.points_camera.astype(np.float64) @ T_wc[:3, :3].T + T_wc[:3, 3]
        T_target = self.sample_target_transform(target_index, rng)
        if T_target is None:
            return None
        return Observation(points_world.astype(np.float32), mask, T_wc, T_target, self.config.camera)

    def sample_target_transform(self, target_index: int, rng: np.random.Generator, attempts: int = 50) -> np.ndarray | None:
        """A planar move plus a yaw to a spot where the object touches nothing but the table."""
        body = self.objects[target_index]
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        T_obj = pose_from_pq(pos, quat)
        others = [o for o in self.objects if o != body]
        r = self.config.move_range
        for _ in range(attempts):
            yaw = rng.uniform(-np.pi, np.pi)
            T = np.eye(4)
            T[:3, :3] = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
            goal_xy = rng.uniform(-r, r, 2)
            T[:2, 3] = goal_xy - T[:2, :2] @ T_obj[:2, 3]  # rotate about the world z axis, then move
            goal = T @ T_obj
            gp, gq = pq_from_pose(goal)
            p.resetBasePositionAndOrientation(body, gp, gq, physicsClientId=self.client)
            clear = not any(p.getClosestPoints(body, o, distance=0.02, physicsClientId=self.client) for o in others)
            p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.client)
            if clear and np.linalg.norm(goal_xy - T_obj[:2, 3]) > 0.05:
                return T
        return None

    def execute(self, target_index: int, T_world_base: np.ndarray, opening: float, T_target: np.ndarray,
                rng: np.random.Generator | None = None) -> GraspOutcome:
        """Check one grasp with ground truth and its chain for reachability, and execute it if both pass;
        restores the scene afterwards. `rng` draws the IK restarts (a fixed one when None)."""
        body = self.objects[target_index]
        feas = self.checker.check(T_world_base, opening, self.obstacles, body, T_target)
        outcome = GraspOutcome(feas.start, feas.goal, np.asarray(T_world_base, dtype=float).reshape(-1).tolist(), float(opening))
        if not feas.start:
            outcome.failure = "start_collision"
            return outcome
        if not feas.goal:
            outcome.failure = "goal_collision"
            return outcome
        self.robot.set_arm(HOME)
        self.robot.set_opening(opening)
        world = CollisionWorld(self.robot, self.obstacles)
        reach = ReachConfig(pre_grasp=self.config.pre_grasp, lift=self.config.lift)
        chain, stage = plan_chain(self.robot.kinematics, T_world_base, T_target, rng if rng is not None else np.random.default_rng(0),
                                  reach, free=world.free)
        self.robot.set_arm(HOME)
        if chain is None:
            outcome.failure, outcome.stage = "unreachable", stage
            return outcome
        outcome.reachable, outcome.flipped, outcome.joint_targets = True, chain.flipped, chain.targets()
        state = p.saveState(physicsClientId=self.client)
        try:
            self._run(outcome, body, chain, opening, T_target)
        finally:
            p.restoreState(state, physicsClientId=self.client)
            p.removeState(state, physicsClientId=self.client)
            self.robot.set_arm(HOME)
            self.robot.set_opening(self.gripper.max_width)
        return outcome

    def _run(self, outcome: GraspOutcome, body: int, chain: Chain, opening: float, T_target: np.ndarray) -> None:
        cfg, robot, c = self.config, self.robot, self.client
        outcome.executed = True
        pos0, quat0 = p.getBasePositionAndOrientation(body, physicsClientId=c)
        T_obj0 = pose_from_pq(pos0, quat0)
        robot.set_arm(HOME)
        robot.set_opening(opening)
        path = plan_joint_path(CollisionWorld(robot, self.obstacles), HOME, chain.q_pre)
        if path is None:
            outcome.failure, outcome.stage = "no_path", "pre_grasp_plan"
            return
        follow(robot, path)
        follow(robot, chain.approach, steps_per_waypoint=8)
        if cfg.finger_speed is None:
            robot.command_fingers(0.0)
            step(c, 180)
        else:
            robot.move_fingers(0.0, cfg.finger_speed)
        follow(robot, chain.lift, steps_per_waypoint=16)
        z_gain = p.getBasePositionAndOrientation(body, physicsClientId=c)[0][2] - pos0[2]
        if z_gain < 0.5 * cfg.lift:
            outcome.failure = "slipped"
            return
        others = [o for o in self.obstacles if o != body]
        carry = plan_joint_path(CollisionWorld(robot, others, held=body), robot.arm_q(), chain.q_goal_pre)
        if carry is None:
            outcome.failure, outcome.stage = "no_path", "carry_plan"
            return
        T_hold = in_hand(robot, body)
        follow(robot, carry, steps_per_waypoint=16)
        T_now = in_hand(robot, body)
        outcome.carry_shift, outcome.carry_turn_deg = float(np.linalg.norm(T_now[:3, 3] - T_hold[:3, 3])), rotation_deg(T_now, T_hold)
        if outcome.carry_shift > 0.03:
            outcome.failure = "dropped"
            return
        follow(robot, chain.place, steps_per_waypoint=8)
        T_in_hand = in_hand(robot, body)
        outcome.place_shift, outcome.place_turn_deg = float(np.linalg.norm(T_in_hand[:3, 3] - T_now[:3, 3])), rotation_deg(T_in_hand, T_now)
        T_goal_obj = T_target @ T_obj0
        T_placed = pose_from_pq(*p.getBasePositionAndOrientation(body, physicsClientId=c))
        outcome.placed_position_error = float(np.linalg.norm(T_placed[:3, 3] - T_goal_obj[:3, 3]))
        outcome.placed_angle_error_deg = rotation_deg(T_placed, T_goal_obj)
        outcome.held_opening = robot.opening()
        self._release()
        outcome.released_opening = robot.opening()
        back = np.eye(4)
        back[2, 3] = -cfg.pre_grasp
        away = robot.kinematics.straight_line(robot.arm_q(), robot.base_pose() @ back)
        if away is not None:
            follow(robot, away, steps_per_waypoint=8)
        outcome.held_after_retreat = bool(p.getContactPoints(bodyA=robot.body, bodyB=body, physicsClientId=c))
        step(c, 120)
        T_final = pose_from_pq(*p.getBasePositionAndOrientation(body, physicsClientId=c))
        outcome.position_error = float(np.linalg.norm(T_final[:3, 3] - T_goal_obj[:3, 3]))
        outcome.angle_error_deg = rotation_deg(T_final, T_goal_obj)
        outcome.success = outcome.position_error < cfg.position_tolerance and outcome.angle_error_deg < cfg.angle_tolerance_deg
        outcome.success_strict = (outcome.position_error < cfg.strict_position_tolerance
                                  and outcome.angle_error_deg < cfg.strict_angle_tolerance_deg)
        if not outcome.success:
            outcome.failure = "misplaced"

    def _release(self) -> None:
        """Open the fingers to let go of the placed object: release_gap per finger beyond their opening (or fully
        open), at release_speed (or under the unbounded motor), stepping the physics until they are there."""
        cfg, robot = self.config, self.robot
        opening = self.gripper.max_width if cfg.release_gap is None else min(self.gripper.max_width, robot.opening() + 2 * cfg.release_gap)
        speed = cfg.release_speed
        if speed is None:
            robot.command_fingers(opening)
            step(self.client, 120)
        else:
            robot.move_fingers(opening, speed=speed)
