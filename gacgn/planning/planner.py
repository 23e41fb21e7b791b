"""The grasp-planning pipeline, shared by every backend.

A backend (a `GraspGenerator`) proposes gripper-agnostic candidates: a contact
point on the cloud, the baseline b (closing axis, from the contact towards the
opposite contact), the approach a (orthogonal to b), the width w and finger
depth d the grasp needs, and a score. `plan_grasps` then composes pure stages, each
taking and returning values: `filter_candidates` (contacts on the target mask,
min_width <= w <= max_width - width_margin, d <= finger_depth, the score
threshold), `rank` (best score first), `pose_grasps` (grasp and base poses at
start and goal, openings) and `select_free`, which walks the ranking in waves,
suppressing near-duplicates and checking each wave with `first_free_insertion`
at the start pose (gripper at T_world_base) and the goal pose (gripper at
T_world_base_goal = T_target @ T_world_base, against the scene without the
target) until max_grasps are found. When the target itself, moved by T_target, would hit the
rest of the scene, every candidate fails the goal check. With T_target the
identity (a grasp, no move) the start check decides the goal as well: the goal
scene is the start's without the target, so the second encoding is skipped.
The checker encodes the scenes, and the moved target is checked, on a worker thread while the
backend proposes candidates.

Frames: all points and poses in the world frame; grasp frame R = [b, a x b, a],
origin at the contact midpoint c + (w / 2) b; base frame as in gacgn.core.grippers.
"""

from __future__ import annotations

import functools
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from gacgn.core.deadline import NO_DEADLINE, Deadline
from gacgn.core.errors import InvalidInput
from gacgn.core.grippers import CONTACT_FRACTIONS, GripperSpec, base_poses
from gacgn.core.neighbours import kdtree
from gacgn.core.pointcloud import check_mask, check_points
from gacgn.core.transforms import check_rigid, frames_from_axes
from gacgn.planning.collision import CollisionChecker, SceneCollisionModel
from gacgn.planning.lanes import run_lanes
from gacgn.planning.reach import FLIP, Robot, check_reach
from gacgn.planning.walk import DUPLICATE, TRUNCATED, UNDECIDED, scan

REJECTION_STAGES = (
    "candidates",
    "not_on_target",
    "width",
    "depth",
    "score",
    "duplicate",
    "unreachable_start",
    "unreachable_goal",
    "start_collision",
    "goal_collision",
    "approach_collision",
    "truncated",
)
"""Keys of PlanResult.rejected, in pipeline order ("candidates" counts the backend's output)."""
MAX_APPROACH_DISTANCE = 0.5
"""Metres: the longest approach checked (PlanOptions.approach_distance)."""
MAX_OPENING_MARGIN = 0.1
"""Metres: the most PlanOptions.opening_margin (beyond it, every grasp approaches fully open anyway)."""
ENCODE_THREADS = 4
"""Threads encoding scenes beside the candidates, shared by the calls of a process (plan_many)."""
MAX_APPROACH_STEPS = 16
"""Most poses checked along one approach (PlanOptions.approach_steps): the check's cost is this many times a pose's."""
WAVE_MARGIN = 1.5
"""How many times over a wave of the collision walk is expected to fill the room still missing (select_free): fewer
and a short wave needs another, with its checks' fixed cost; more and the checks of free grasps past max_grasps are
wasted."""
MIN_WAVE = 16
"""A wave of the walk checks at least this many candidates while that many are unchecked (waiting ones fill it)."""
MAX_WAVE = 4096
"""Most candidates one wave of the walk checks (memory and the deadline's granularity)."""


@dataclass(frozen=True)
class Scene:
    """A single-view observation, world frame.

    points_world: (N, 3) float32, metres. camera_position_world: (3,) float64, metres.
    target_mask: (N,) bool, the target object's points.
    """

    points_world: np.ndarray
    camera_position_world: np.ndarray
    target_mask: np.ndarray

    @staticmethod
    def create(points_world: np.ndarray, target_mask: np.ndarray, camera_position_world: np.ndarray) -> Scene:
        """Validate and build a Scene; raises InvalidInput naming `points` / `target_mask` / `camera_pose`."""
        points = check_points(points_world, "points")
        mask = check_mask(target_mask, len(points), "target_mask")
        cam = np.asarray(camera_position_world, dtype=np.float64).reshape(-1)
        if cam.shape != (3,) or not np.isfinite(cam).all():
            raise InvalidInput("camera_pose", f"camera position must be 3 finite values, got {cam.tolist()}", "BAD_SHAPE")
        return Scene(points, cam, mask)


@dataclass(frozen=True)
class GraspCandidates:
    """K gripper-agnostic grasp candidates, world frame.

    contact_indices: (K,) int64 index of the contact point in Scene.points_world.
    contacts: (K, 3) metres. baselines, approaches: (K, 3) unit, orthogonal.
    widths, depths: (K,) metres. scores: (K,) in [0, 1].
    width_verified: (K,) bool; False where w is only a lower bound (the far side was not seen):
    such grasps are approached with the fingers fully open.
    openings: optional (K,) metres, the width the backend says the fingers must clear (e.g. an upper
    quantile of its uncertainty about w, at least w); NaN or None: w. The planner opens
    PlanOptions.opening_margin beyond it on each side, at most max_width (max_width where w is unverified).
    """

    contact_indices: np.ndarray
    contacts: np.ndarray
    baselines: np.ndarray
    approaches: np.ndarray
    widths: np.ndarray
    depths: np.ndarray
    scores: np.ndarray
    width_verified: np.ndarray
    openings: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.contact_indices)

    def subset(self, index: np.ndarray) -> GraspCandidates:
        """The candidates at `index` (an index array or boolean mask)."""
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return GraspCandidates(*(pick(getattr(self, f)) for f in self.__dataclass_fields__))

    @staticmethod
    def empty() -> GraspCandidates:
        z3 = np.zeros((0, 3))
        z1 = np.zeros(0)
        return GraspCandidates(np.zeros(0, np.int64), z3, z3, z3, z1, z1, z1, np.zeros(0, bool))


class GraspGenerator(Protocol):
    """A planner backend: proposes candidates for a scene."""

    name: str
    description: str

    def generate(self, scene: Scene, gripper: GripperSpec, rng: np.random.Generator) -> GraspCandidates:
        """Candidates on the scene. The gripper may guide sampling; the pipeline does the filtering."""
        ...


@dataclass(frozen=True)
class PlanOptions:
    """Tunables of plan_grasps."""

    max_grasps: int = 20
    """Most grasps returned."""
    score_threshold: float = 0.0
    """Candidates scoring below are dropped."""
    check_start: bool = True
    """Collision-check the start pose."""
    check_goal: bool = True
    """Collision-check the goal pose."""
    seed: int = 0
    """Seed of the backend's sampling."""
    width_margin: float = 0.005
    """Metres: the width filter keeps w <= max_width - width_margin (the fingers need some room beyond the
    contacts, however tight)."""
    opening_margin: float | None = 0.005
    """Metres of opening beyond the width to clear on each side when the fingers approach, at most max_width;
    None: fully open (max_width). A grasp's w is its contacts' distance, and a target that bulges beyond its
    contacts meets fingers that close just outside them: on the benchmark's validation scenes 2 cm per finger
    lets the occupancy checker pass 2.5x as many truly feasible label grasps at a higher precision (`python
    bench/audit_checker.py --split val`), but the benchmark run with it (and slower fingers) lost more executed
    grasps to slips and drops than it gained (docs/decisions.md, 2026-12-17), so 5 mm stays the default."""
    nms_distance: float = 0.01
    """Grasps whose TCPs are closer than this (m) and whose approaches differ by less than
    nms_angle are duplicates; the better one is kept."""
    nms_angle: float = float(np.deg2rad(30.0))
    """Radians, see nms_distance."""
    collision_batch: int = 64
    """About how many candidates the collision walk checks in its first wave; each later wave is sized from the share
    found free so far (select_free; the walk stops once max_grasps are found; where most candidates collide, few
    large waves cost less than many small ones, and the grasps returned are the same)."""
    resting_clearance: float = 0.01
    """Target points within this (m) of other points at the start count as resting contacts and are
    left out of the check of the moved target at the goal."""
    approach_distance: float = 0.0
    """Metres: also check each grasp along its approach, the gripper (fingers at the grasp's opening) backed off
    along -approach by up to this distance from the grasp (the pre-grasp) at the start, and from the goal pose
    (the pre-place) at the goal, with the same checker; 0: grasp and goal poses only."""
    approach_steps: int = 4
    """Poses checked along each approach, evenly spaced from approach_distance / approach_steps to
    approach_distance (the grasp pose itself is the start check)."""
    target_in_start: bool = True
    """Whether the start check's learned occupancy includes the target (the default). False: the start check decodes
    the goal scene's encoding (the rest of the scene without the target) and still tests every observed point, the
    target's included (start_without_target), so the target's hidden parts are left to the backend's width and
    depth, and one encoding per target serves both checks. The network's 1.4 cm planes blur the target into the
    millimetres between it and the fingers: with the target in, the occupancy checker passed 17-22 % of the truly
    feasible label grasps of the benchmark's validation scenes, without it 63-72 %, at a higher precision (`python
    bench/audit_checker.py --split val`). In the pick-and-place benchmark False raised the label oracle's coverage
    and left GACGN's and the geometric sampler's level (docs/decisions.md, 2026-12-18), and a grasp it returns can
    collide in a CheckCollision of the whole scene, so True stays the default."""


@dataclass(frozen=True)
class PlannedGrasps:
    """K grasps for one gripper, best first, world frame.

    T_world_tcp, T_world_base, T_world_tcp_goal, T_world_base_goal: (K, 4, 4) (goal = T_target @ start).
    contacts: (K, 3) m. widths, depths, openings: (K,) m. scores: (K,). width_verified: (K,) bool.
    start_score, goal_score: (K,) collision scores (0 where not checked; with T_target the identity, the
    start check decides the goal and goal_score is start_score).
    flipped: (K,) bool, the grasp is its candidate turned 180 deg about the approach (the variant the arm reaches; all
    False without a robot). q_grasp, q_goal: (K, J) the arm's joint positions at grasp and at goal ((K, 0) without one).
    """

    T_world_tcp: np.ndarray
    T_world_base: np.ndarray
    T_world_tcp_goal: np.ndarray
    T_world_base_goal: np.ndarray
    contacts: np.ndarray
    widths: np.ndarray
    depths: np.ndarray
    openings: np.ndarray
    scores: np.ndarray
    width_verified: np.ndarray
    start_score: np.ndarray
    goal_score: np.ndarray
    flipped: np.ndarray
    q_grasp: np.ndarray
    q_goal: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


@dataclass
class PlanResult:
    """Grasps plus how the pipeline got there: rejected counts per REJECTION_STAGES key; timings_ms per
    stage, in order and not overlapping (their sum is the call's time): candidates (the backend),
    encode_wait (waiting for the scene encodings left after the candidates), filter, reach (with a robot), collision.
    joint_names: the robot's joints, the order of PlannedGrasps.q_grasp / q_goal (empty without a robot)."""

    grasps: PlannedGrasps
    start_checked: bool
    goal_checked: bool
    rejected: dict[str, int] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    joint_names: tuple[str, ...] = ()


def grasp_frames(candidates: GraspCandidates) -> np.ndarray:
    """T_world_tcp (K, 4, 4): R = [b, a x b, a], origin at contact + (w / 2) b."""
    origins = candidates.contacts + 0.5 * candidates.widths[:, None] * candidates.baselines
    return frames_from_axes(origins, candidates.baselines, candidates.approaches)


def _target_collides_at_goal(scene: Scene, T_target: np.ndarray, goal_model, options: PlanOptions) -> bool:
    """Whether the target's observed points, moved by T_target, hit the scene without the target.

    Target points already touching the rest of the scene at the start (where it rests on the table or
    leans on a neighbour) are left out: after a planar move they touch the support again by design."""
    target = scene.points_world[scene.target_mask].astype(np.float64)
    others = scene.points_world[~scene.target_mask]
    if len(target):  # only points near the target's bounding box can be within resting_clearance of it
        lo, hi = target.min(axis=0) - options.resting_clearance, target.max(axis=0) + options.resting_clearance
        others = others[np.all((others >= lo) & (others <= hi), axis=1)].astype(np.float64)
    if len(others):
        dist, _ = kdtree(others).query(target, k=1, distance_upper_bound=options.resting_clearance)
        target = target[~np.isfinite(dist)]
    moved = target @ T_target[:3, :3].T + T_target[:3, 3]
    hit, _ = goal_model.points_in_collision(moved)
    return bool(hit)


def _encode_goal(scene: Scene, T_target: np.ndarray, checker: CollisionChecker, options: PlanOptions) -> tuple[SceneCollisionModel, bool]:
    """The goal scene (the start's without the target) encoded by checker, and whether the target itself,
    moved by T_target, hits it (_target_collides_at_goal): neither needs the candidates."""
    model = _encode_rest(scene, checker)
    return model, _target_collides_at_goal(scene, T_target, model, options)


def _encode_rest(scene: Scene, checker: CollisionChecker) -> SceneCollisionModel:
    """The scene without its target, encoded by checker (the goal scene, and the start's learned part when
    PlanOptions.target_in_start is False)."""
    return checker.encode(scene.points_world[~scene.target_mask], scene.camera_position_world)


def start_without_target(rest: SceneCollisionModel, scene: Scene, checker: CollisionChecker) -> SceneCollisionModel:
    """The start scene of PlanOptions.target_in_start False for a checker with a learned occupancy (its
    `learned_occupancy`; the others' start scene is the whole scene whatever the option): `rest`, the encoded scene
    without the target, with every observed point of `scene` tested (its with_observed, sharing the encoding); a
    rest without one (an EmptyScene: the target was the whole cloud) gives the whole scene encoded."""
    swap = getattr(rest, "with_observed", None)
    return swap(scene.points_world) if swap is not None else checker.encode(scene.points_world, scene.camera_position_world)


@dataclass(frozen=True)
class SceneModels:
    """The encoded start scene and goal scene (the start's without the target) a selection checks against;
    None where that check is off."""

    start: SceneCollisionModel | None
    goal: SceneCollisionModel | None


@dataclass(frozen=True)
class PosedGrasps:
    """Poses of K ranked candidates, world frame: T_world_tcp, T_world_base, T_world_base_goal = T_target @
    T_world_base (K, 4, 4); openings (K,) m, the fingers' opening on the approach."""

    T_world_tcp: np.ndarray
    T_world_base: np.ndarray
    T_world_base_goal: np.ndarray
    openings: np.ndarray


@dataclass(frozen=True)
class Insertion:
    """The outcome of first_free_insertion for M candidates: free (M,) bool; the base poses of the insertion each
    one keeps, T_world_base and T_world_base_goal (M, 4, 4) (turned where the arm reaches the turned variant);
    start_score, goal_score (M,) of its last check; start_collisions / goal_collisions / unreachable_start /
    unreachable_goal: how many stay blocked by each check at their last insertion; flipped (M,) bool, q_grasp and
    q_goal (M, J) joint positions (J = 0 without a robot, NaN where unreachable); reach_ms: time in check_reach."""

    free: np.ndarray
    T_world_base: np.ndarray
    T_world_base_goal: np.ndarray
    start_score: np.ndarray
    goal_score: np.ndarray
    start_collisions: int
    goal_collisions: int
    flipped: np.ndarray
    q_grasp: np.ndarray
    q_goal: np.ndarray
    unreachable_start: int = 0
    unreachable_goal: int = 0
    reach_ms: float = 0.0
    approach_collisions: int = 0


@dataclass(frozen=True)
class Selection:
    """What select_free kept: indices (k,) into the ranked candidates, best first; the final base poses, scores,
    symmetry and joint positions of every candidate (K, ...; zeros where never checked); rejection counts by stage;
    reach_ms: the time spent in check_reach."""

    kept: np.ndarray
    T_world_base: np.ndarray
    T_world_base_goal: np.ndarray
    start_score: np.ndarray
    goal_score: np.ndarray
    rejected: dict[str, int]
    flipped: np.ndarray
    q_grasp: np.ndarray
    q_goal: np.ndarray
    reach_ms: float = 0.0


def filter_candidates(cands: GraspCandidates, scene: Scene, gripper: GripperSpec, options: PlanOptions) -> tuple[GraspCandidates, dict[str, int]]:
    """The candidates on the target whose width and depth the gripper can make and whose score passes, and how
    many each filter dropped (not_on_target, width, depth, score), in that order."""
    rejected = {}
    for stage, keep in (
        ("not_on_target", lambda c: scene.target_mask[c.contact_indices]),
        ("width", lambda c: (c.widths >= gripper.min_width) & (c.widths <= gripper.max_width - options.width_margin)),
        ("depth", lambda c: c.depths <= gripper.finger_depth),
        ("score", lambda c: c.scores >= options.score_threshold),
    ):
        mask = keep(cands)
        rejected[stage] = int((~mask).sum())
        cands = cands.subset(mask)
    return cands, rejected


def rank(cands: GraspCandidates) -> GraspCandidates:
    """The candidates best score first (ties keep the backend's order)."""
    return cands.subset(np.argsort(-cands.scores, kind="stable"))


def pose_grasps(cands: GraspCandidates, gripper: GripperSpec, T_target: np.ndarray, options: PlanOptions) -> PosedGrasps:
    """Grasp and base poses of the candidates at the default insertion, at the start and at the goal, and the
    opening each approaches with: max_width (opening_margin None), else the width to clear (the backend's
    suggestion, at least w; else w) plus 2 x opening_margin, at most max_width (max_width where w is unverified)."""
    T_world_tcp = grasp_frames(cands)
    T_world_base = base_poses(T_world_tcp, gripper, cands.depths)
    clear = cands.widths
    if cands.openings is not None:
        clear = np.where(np.isfinite(cands.openings), np.maximum(cands.openings, cands.widths), cands.widths)
    if options.opening_margin is None:
        return PosedGrasps(T_world_tcp, T_world_base, T_target @ T_world_base, np.full(len(cands), gripper.max_width))
    openings = np.where(cands.width_verified, np.minimum(gripper.max_width, clear + 2.0 * options.opening_margin), gripper.max_width)
    return PosedGrasps(T_world_tcp, T_world_base, T_target @ T_world_base, openings)


def approach_poses(T_world_base: np.ndarray, distance: float, steps: int) -> np.ndarray:
    """(M, S, 4, 4) base poses backed off along each pose's -approach (its z axis) by distance * k / S, k = 1..S;
    T_world_base (M, 4, 4) world frame, distance m."""
    offsets = distance * np.arange(1, steps + 1) / steps  # (S,)
    out = np.repeat(T_world_base[:, None], steps, axis=1).copy()
    out[..., :3, 3] -= offsets[None, :, None] * T_world_base[:, None, :3, 2]
    return out


def _approach_blocked(model: SceneCollisionModel, T_world_base: np.ndarray, gripper: GripperSpec, openings: np.ndarray,
                      options: PlanOptions) -> np.ndarray:
    """(M,) bool: some pose along the approach to T_world_base (M, 4, 4) collides in `model`, fingers at `openings` (M,) m."""
    steps = max(1, options.approach_steps)
    path = approach_poses(T_world_base, options.approach_distance, steps).reshape(-1, 4, 4)
    hit = model.check(path, gripper, np.repeat(openings, steps)).in_collision
    return hit.reshape(len(T_world_base), steps).any(axis=1)


def first_free_insertion(
    T_world_tcp: np.ndarray, T_world_base: np.ndarray, T_world_base_goal: np.ndarray, depths: np.ndarray, openings: np.ndarray,
    T_target: np.ndarray, gripper: GripperSpec, models: SceneModels, robot: Robot | None = None,
    options: PlanOptions = PlanOptions(), deadline: Deadline = NO_DEADLINE,
) -> Insertion:
    """Check M candidates (grasp poses T_world_tcp, their base poses at the first insertion at start and goal
    (M, 4, 4) as pose_grasps gives them; depths and openings (M,) m) at each insertion of CONTACT_FRACTIONS in
    turn; each keeps the first one the robot (if any) reaches and that is free at start and goal (and, with
    options.approach_distance, along its approach at both). Reach comes first, so the collision checks spend no
    time on grasps the arm cannot execute. The inputs are not changed. deadline is checked before each insertion
    (raises gacgn.core.deadline.Stopped)."""
    M = len(T_world_tcp)
    J = robot.arm.dof if robot is not None else 0
    T_world_base, T_world_base_goal = T_world_base.copy(), T_world_base_goal.copy()
    start_score = np.zeros(M, np.float32)
    goal_score = np.zeros(M, np.float32)
    flipped = np.zeros(M, dtype=bool)
    q_grasp, q_goal = np.full((M, J), np.nan), np.full((M, J), np.nan)
    pending = np.ones(M, dtype=bool)
    cause = np.zeros(M, dtype=np.int8)  # 1: start collision, 2: goal collision, 3: unreachable start, 4: unreachable goal,
    # 5: approach collision
    reach_ms = 0.0
    for fraction in CONTACT_FRACTIONS if M else ():
        deadline.check("collision")
        rows = np.flatnonzero(pending)
        if fraction != CONTACT_FRACTIONS[0]:
            T_world_base[rows] = base_poses(T_world_tcp[rows], gripper, depths[rows], fraction)
            T_world_base_goal[rows] = T_target @ T_world_base[rows]
        if robot is not None:
            t0 = time.perf_counter()
            reach = check_reach(T_world_base[rows], T_target, robot)
            reach_ms += 1e3 * (time.perf_counter() - t0)
            cause[rows[~reach.reachable]] = np.where(reach.start_ok[~reach.reachable], 4, 3)
            T_world_base[rows] = reach.T_world_base
            T_world_base_goal[rows] = T_target @ reach.T_world_base
            flipped[rows], q_grasp[rows], q_goal[rows] = reach.flipped, reach.q_grasp, reach.q_goal
            rows = rows[reach.reachable]
        ok = np.ones(len(rows), dtype=bool)
        if models.start is not None:
            res = models.start.check(T_world_base[rows], gripper, openings[rows])
            start_score[rows] = res.score
            cause[rows[res.in_collision]] = 1
            ok &= ~res.in_collision
        if models.goal is not None and ok.any():
            res = models.goal.check(T_world_base_goal[rows[ok]], gripper, openings[rows[ok]])
            goal_score[rows[ok]] = res.score
            cause[rows[ok][res.in_collision]] = 2
            ok[np.flatnonzero(ok)[res.in_collision]] = False
        if options.approach_distance > 0:
            for model, poses in ((models.start, T_world_base), (models.goal, T_world_base_goal)):
                if model is not None and ok.any():
                    blocked = _approach_blocked(model, poses[rows[ok]], gripper, openings[rows[ok]], options)
                    cause[rows[ok][blocked]] = 5
                    ok[np.flatnonzero(ok)[blocked]] = False
        pending[rows[ok]] = False
        if not pending.any():
            break
    count = lambda c: int((pending & (cause == c)).sum())  # noqa: E731
    return Insertion(~pending, T_world_base, T_world_base_goal, start_score, goal_score, count(1), count(2),
                     flipped, q_grasp, q_goal, count(3), count(4), reach_ms, count(5))


def select_free(cands: GraspCandidates, posed: PosedGrasps, T_target: np.ndarray, gripper: GripperSpec, models: SceneModels,
                options: PlanOptions, robot: Robot | None = None, deadline: Deadline = NO_DEADLINE) -> Selection:
    """Walk the ranked candidates, keeping in rank order each one that is free (first_free_insertion: reach, then
    collisions) and not a near-duplicate of one kept before it, until max_grasps are kept or the candidates run out.
    Only kept grasps (reachable and free) suppress their neighbours, so a grasp the arm cannot execute never hides
    one it can. The candidates are checked in waves (gacgn.planning.walk.scan): the first of about collision_batch,
    each later one sized from the share found free so far to what is still missing (at most twice the one before
    and MAX_WAVE), a candidate next to a likely-kept one ranked before it waiting for that one's check; with a
    robot, batches of collision_batch, doubling (each wave's reach check has a fixed cost). The grasps
    are those of checking the candidates one by one, whatever the waves; only the rejection counts differ (a
    candidate never checked counts as a duplicate or as truncated)."""
    K = len(cands)
    J = robot.arm.dof if robot is not None else 0
    T_world_base, T_world_base_goal = posed.T_world_base.copy(), posed.T_world_base_goal.copy()  # final insertions
    start_score = np.zeros(K, np.float32)
    goal_score = np.zeros(K, np.float32)
    flipped = np.zeros(K, dtype=bool)
    q_grasp, q_goal = np.full((K, J), np.nan), np.full((K, J), np.nan)
    reach_ms = 0.0
    rejected = dict.fromkeys(("duplicate", "unreachable_start", "unreachable_goal", "start_collision", "goal_collision",
                              "approach_collision", "truncated"), 0)
    room = options.max_grasps
    state = np.zeros(K, dtype=np.int8)
    checked, free = np.zeros(K, dtype=bool), np.zeros(K, dtype=bool)
    kept = np.zeros(max(1, room), dtype=np.int64)
    n_kept = first = n_checked = n_free = 0
    wave = max(1, options.collision_batch)
    tcp = np.ascontiguousarray(posed.T_world_tcp[:, :3, 3])
    # With a robot each wave pays check_reach's fixed cost (about 20 ms here, more than the checks that sized waves
    # spare): its waves are batches, collision_batch and doubling, and no candidate waits.
    sized = robot is None
    while True:
        # Before any check, a prior that sizes the first wave at collision_batch; then the share found free so far.
        p_free = min(1.0, WAVE_MARGIN * room / wave) if not n_checked else max(n_free, 0.5) / n_checked
        n_kept, first, pick = scan(tcp, cands.approaches, state, checked, free, kept, n_kept, first, room, options.nms_distance,
                                   options.nms_angle, p_free, WAVE_MARGIN if sized else np.inf, MIN_WAVE,
                                   wave if not n_checked else min(MAX_WAVE, 2 * wave), wait=sized)
        idx = np.flatnonzero(pick)
        if not len(idx):
            break
        wave = len(idx)
        checked_ = first_free_insertion(posed.T_world_tcp[idx], posed.T_world_base[idx], posed.T_world_base_goal[idx],
                                        cands.depths[idx], posed.openings[idx], T_target, gripper, models, robot, options, deadline)
        checked[idx], free[idx] = True, checked_.free
        n_checked, n_free = n_checked + len(idx), n_free + int(checked_.free.sum())
        T_world_base[idx], T_world_base_goal[idx] = checked_.T_world_base, checked_.T_world_base_goal
        start_score[idx], goal_score[idx] = checked_.start_score, checked_.goal_score
        flipped[idx], q_grasp[idx], q_goal[idx] = checked_.flipped, checked_.q_grasp, checked_.q_goal
        reach_ms += checked_.reach_ms
        rejected["start_collision"] += checked_.start_collisions
        rejected["goal_collision"] += checked_.goal_collisions
        rejected["unreachable_start"] += checked_.unreachable_start
        rejected["unreachable_goal"] += checked_.unreachable_goal
        rejected["approach_collision"] += checked_.approach_collisions
    rejected["duplicate"] = int((state == DUPLICATE).sum())
    rejected["truncated"] = int((state == TRUNCATED).sum() + (state == UNDECIDED).sum())
    return Selection(np.sort(kept[:n_kept]), T_world_base, T_world_base_goal, start_score, goal_score, rejected,
                     flipped, q_grasp, q_goal, reach_ms)


@dataclass(frozen=True)
class PlanTarget:
    """One target of a request: mask (N,) bool over the scene's points, and T_target (4, 4) its world-frame move."""

    mask: np.ndarray
    T_target: np.ndarray


@dataclass
class ManyPlans:
    """plan_many's answer: plans[t][g] the PlanResult of target t for gripper g (an empty list where the target
    failed: errors[t], an InvalidInput naming it); timings_ms the stages the targets and grippers share, in order:
    candidates (the backend, once), encode_wait; each PlanResult's own timings (filter, reach, collision) follow."""

    plans: list[list[PlanResult]]
    errors: list[InvalidInput | None]
    timings_ms: dict[str, float] = field(default_factory=dict)


@functools.lru_cache(maxsize=1)
def _encode_pool() -> ThreadPoolExecutor:
    """The long-lived threads that encode the scenes of calls beside their candidates (one call's encodings run
    one after the other on one of them; ENCODE_THREADS calls at once, later ones queue)."""
    return ThreadPoolExecutor(max_workers=ENCODE_THREADS, thread_name_prefix="gacgn-encode")


def generate_many(generator: GraspGenerator, scenes: list[Scene], grippers: list[GripperSpec], seed: int) -> list[list[GraspCandidates]]:
    """Candidates [t][g] for each scene (one per target, the same points) and gripper. A backend with its own
    generate_many (the learned one: one network pass for every target and gripper) answers at once; any other
    generates each pair from a fresh generator seeded with `seed`, the same candidates as one call per pair."""
    own = getattr(generator, "generate_many", None)
    if own is not None:
        return own(scenes, grippers, np.random.default_rng(seed))
    return [[generator.generate(scene, g, np.random.default_rng(seed)) for g in grippers] for scene in scenes]


def _validate(grippers: list[GripperSpec], options: PlanOptions, checker: CollisionChecker | None) -> None:
    """Every gripper valid and within the checker's cost bounds (CostExceeded), the options in range."""
    for i, gripper in enumerate(grippers):
        field = "gripper" if len(grippers) == 1 else f"grippers[{i}]"
        gripper.validate(field)
        check_cost = getattr(checker, "check_cost", None)  # a checker of the user's own may have no bounds
        if check_cost is not None and (options.check_start or options.check_goal):
            check_cost(gripper, 1, field)
    if options.max_grasps < 1:
        raise InvalidInput("options.max_grasps", f"must be >= 1, got {options.max_grasps}", "INVALID_VALUE")
    if not 0.0 <= options.approach_distance <= MAX_APPROACH_DISTANCE:
        raise InvalidInput("options.approach_distance", f"must lie in [0, {MAX_APPROACH_DISTANCE}] m, got {options.approach_distance}",
                           "OUT_OF_RANGE")
    if options.opening_margin is not None and not 0.0 <= options.opening_margin <= MAX_OPENING_MARGIN:  # False for NaN too
        raise InvalidInput("options.opening_margin", f"must lie in [0, {MAX_OPENING_MARGIN}] m, got {options.opening_margin}",
                           "OUT_OF_RANGE")
    if not 1 <= options.approach_steps <= MAX_APPROACH_STEPS:
        raise InvalidInput("options.approach_steps", f"must lie in [1, {MAX_APPROACH_STEPS}], got {options.approach_steps}", "OUT_OF_RANGE")


def _plan_one(scene: Scene, T_target: np.ndarray, gripper: GripperSpec, cands: GraspCandidates, models: SceneModels,
              target_hits_goal: bool, goal_is_start: bool, options: PlanOptions, robot: Robot | None,
              deadline: Deadline = NO_DEADLINE) -> PlanResult:
    """The pipeline after the candidates, for one target and gripper: filter, rank, pose, select_free. models: the
    encoded scenes (None where that check is off); goal_is_start: the goal is checked by the start check (no move)."""
    timings: dict[str, float] = {}
    rejected = dict.fromkeys(REJECTION_STAGES, 0)
    rejected["candidates"] = len(cands)
    t0 = time.perf_counter()
    cands, dropped = filter_candidates(cands, scene, gripper, options)
    rejected.update(dropped)
    cands = rank(cands)
    if target_hits_goal and len(cands):
        # The object itself would hit the scene at its goal: no grasp can make this move.
        rejected["goal_collision"] += len(cands)
        cands = cands.subset(np.zeros(0, dtype=np.int64))
    posed = pose_grasps(cands, gripper, T_target, options)
    timings["filter"] = 1e3 * (time.perf_counter() - t0)

    t0 = time.perf_counter()
    selection = select_free(cands, posed, T_target, gripper, models, options, robot, deadline)
    for stage, count in selection.rejected.items():
        rejected[stage] += count
    if robot is not None:
        timings["reach"] = selection.reach_ms
    timings["collision"] = 1e3 * (time.perf_counter() - t0) - selection.reach_ms

    k = selection.kept
    T_world_tcp = np.where(selection.flipped[k, None, None], posed.T_world_tcp[k] @ FLIP, posed.T_world_tcp[k])
    check_start, check_goal = models.start is not None, models.goal is not None or goal_is_start
    grasps = PlannedGrasps(
        T_world_tcp=T_world_tcp,
        T_world_base=selection.T_world_base[k],
        T_world_tcp_goal=T_target @ T_world_tcp,
        T_world_base_goal=selection.T_world_base_goal[k],
        contacts=cands.contacts[k],
        widths=cands.widths[k],
        depths=cands.depths[k],
        openings=posed.openings[k],
        scores=cands.scores[k],
        width_verified=cands.width_verified[k],
        start_score=selection.start_score[k],
        goal_score=selection.start_score[k] if goal_is_start else selection.goal_score[k],
        flipped=selection.flipped[k],
        q_grasp=selection.q_grasp[k],
        q_goal=selection.q_goal[k],
    )
    return PlanResult(grasps, check_start, check_goal, rejected, timings, robot.arm.joint_names if robot is not None else ())


def plan_many(
    points_world: np.ndarray,
    camera_position_world: np.ndarray,
    targets: list[PlanTarget],
    grippers: list[GripperSpec],
    generator: GraspGenerator,
    checker: CollisionChecker | None,
    options: PlanOptions = PlanOptions(),
    robot: Robot | None = None,
    deadline: Deadline = NO_DEADLINE,
    lanes: int = 0,
) -> ManyPlans:
    """Plan grasps for several targets of one scene (points_world (N, 3) m and the camera position (3,), world
    frame) and several grippers at once: the backend runs once for all of them (generate_many), the start scene
    is encoded once, and each target's goal scene (the start's without it) once for all grippers; then each
    (target, gripper) pair runs the pipeline of plan_grasps on its own, so its grasps are those of a plan_grasps
    call with that target and gripper whenever the backend's candidates are (every backend but the learned one with
    several targets: see gacgn.planning.learned). A target whose mask selects no point gets errors[t] (EMPTY_MASK,
    naming targets[t].mask) and no plans; the others are answered.

    Raises InvalidInput for a non-rigid T_target, an invalid gripper or options (naming targets[t] / grippers[g]
    when there are several); gacgn.core.deadline.Stopped when `deadline` fires (checked before the candidates,
    after them, before each pair and inside each collision walk).

    lanes: how many (target, gripper) pairs are walked at once (gacgn.planning.lanes: the calling thread and a
    pool the process shares; the answer is the same whatever the lanes); 0 takes torch's intra-op threads of the
    calling thread, the share of the cores the server gives each call.
    """
    single = len(targets) == 1
    T_targets = [check_rigid(t.T_target, "target_transform" if single else f"targets[{i}].target_transform") for i, t in enumerate(targets)]
    _validate(grippers, options, checker)
    errors: list[InvalidInput | None] = [
        None if t.mask.any() else InvalidInput("target_mask" if single else f"targets[{i}].mask", "selects no points", "EMPTY_MASK")
        for i, t in enumerate(targets)
    ]
    live = [i for i, e in enumerate(errors) if e is None]
    scenes = {i: Scene(points_world, camera_position_world, targets[i].mask) for i in live}
    check_start = options.check_start and checker is not None
    check_goal = options.check_goal and checker is not None
    # A target left where it is: the goal pose is the start pose, and the goal scene (the start's without the
    # target) holds nothing the start check did not see, so a start check decides the goal too.
    goal_is_start = {i: check_start and np.allclose(T_targets[i], np.eye(4), rtol=0.0, atol=1e-9) for i in live}
    timings: dict[str, float] = {}
    # The scenes are encoded on a worker thread while the backend proposes candidates: neither needs the
    # other, and the backends' numpy / scipy stages leave a core that the encoder's torch ops take up.
    abandoned = threading.Event()

    def encode_scenes() -> tuple[dict[int, SceneCollisionModel], dict[int, tuple[SceneCollisionModel, bool]]]:
        apart = check_start and not options.target_in_start and getattr(checker, "learned_occupancy", False)
        shared = check_start and live and not apart
        start = checker.encode(points_world, camera_position_world) if shared else None
        starts, goals = {i: start for i in live} if shared else {}, {}
        for i in live:
            if abandoned.is_set():
                break
            if check_goal and not goal_is_start[i]:
                goals[i] = _encode_goal(scenes[i], T_targets[i], checker, options)
            if apart:
                rest = goals[i][0] if i in goals else _encode_rest(scenes[i], checker)
                starts[i] = start_without_target(rest, scenes[i], checker)
        return starts, goals

    encodings = _encode_pool().submit(encode_scenes)
    try:
        deadline.check("candidates")
        t0 = time.perf_counter()
        cands = generate_many(generator, [scenes[i] for i in live], grippers, options.seed) if live else []
        timings["candidates"] = 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        starts, goals = encodings.result()
        timings["encode_wait"] = 1e3 * (time.perf_counter() - t0)
    except BaseException:
        abandoned.set()  # the encodings not begun are skipped
        raise

    def one(row: int, j: int) -> PlanResult:
        deadline.check("filter")
        i = live[row]
        goal_model, target_hits_goal = goals.get(i, (None, False))
        return _plan_one(scenes[i], T_targets[i], grippers[j], cands[row][j], SceneModels(starts.get(i), goal_model), target_hits_goal,
                         check_goal and goal_is_start[i], options, robot, deadline)

    if lanes <= 0:
        import torch

        lanes = torch.get_num_threads()
    pairs = [(row, j) for row in range(len(live)) for j in range(len(grippers))]
    answers = iter(run_lanes(lambda pair: one(*pair), pairs, lanes))
    plans: list[list[PlanResult]] = [[] for _ in targets]
    for i in live:
        plans[i] = [next(answers) for _ in grippers]
    return ManyPlans(plans, errors, timings)


def plan_grasps(
    scene: Scene,
    T_target: np.ndarray,
    gripper: GripperSpec,
    generator: GraspGenerator,
    checker: CollisionChecker | None,
    options: PlanOptions = PlanOptions(),
    robot: Robot | None = None,
    deadline: Deadline = NO_DEADLINE,
) -> PlanResult:
    """Plan grasps of scene's target for `gripper`, feasible at the start and after T_target (4, 4, world); with a
    robot, only grasps its arm can execute (gacgn.planning.reach), each with its joint positions at grasp and goal.
    Timings: candidates, encode_wait, filter, reach (with a robot), collision.

    Raises InvalidInput for a non-rigid T_target, an invalid gripper or a target mask that selects nothing.
    """
    many = plan_many(scene.points_world, scene.camera_position_world, [PlanTarget(scene.target_mask, T_target)], [gripper],
                     generator, checker, options, robot, deadline)
    if many.errors[0] is not None:
        raise many.errors[0]
    result = many.plans[0][0]
    result.timings_ms = {**many.timings_ms, **result.timings_ms}
    return result
