"""Kinematic reachability of a grasp's whole pick-and-place chain, checked before any motion.

The chain of a grasp at T_world_base (the gripper base frame, world) moved by T_target:
  pre_grasp   IK at T_world_base @ Trans(0, 0, -pre_grasp) (back along the approach), the arm free of the scene
  approach    a straight line down to T_world_base
  lift        a straight line up by `lift` in world z
  goal_ik     IK at T_target @ T_world_base, `lift` above it
  place       a straight line down to T_target @ T_world_base (5 mm short of it)
A parallel-jaw grasp and the same grasp turned 180 deg about its approach (the base frame's z) hold the
object the same way, so both are tried; of those whose chain is reachable the one with the smaller
joint travel (home -> pre-grasp -> ... -> place, summed |dq| in rad) is kept. Each variant tries a few
pre-grasp postures (home first, then random restarts) before it gives up.

The joint-space paths between the chain's ends (home -> pre-grasp, lifted -> goal) depend on the
obstacles and the held object and are planned at execution (gacgn_sim_eval.motion).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gacgn.planning.reach import FLIP
from gacgn_sim_eval.kinematics import ArmKinematics

STAGES = ("pre_grasp_ik", "pre_grasp_blocked", "approach", "lift", "goal_ik", "place")
"""Where an unreachable chain stops, in chain order (pre_grasp_blocked: IK solutions exist, but the arm hits the scene)."""


@dataclass(frozen=True)
class ReachConfig:
    """Lengths in metres."""

    pre_grasp: float = 0.08
    lift: float = 0.12
    place_above: float = 0.005
    """The place move stops this far above the goal pose, back along the approach."""
    postures: int = 12
    """Pre-grasp postures tried per variant (home-seeded first). 12, not 4: on a run's records
    (`python bench/replay_reach.py`) 12 recover the pre-grasp and lift failures that more postures
    do, and 24 recover no more."""


@dataclass(frozen=True)
class Chain:
    """Joint targets (7,) rad of a reachable chain; approach / lift / place are waypoint lists, first to last."""

    flipped: bool
    q_pre: np.ndarray
    approach: list[np.ndarray]
    lift: list[np.ndarray]
    q_goal_pre: np.ndarray
    place: list[np.ndarray]
    travel: float

    def targets(self) -> dict[str, list[float]]:
        """The chain's joint targets by stage, for the records."""
        return {
            "pre_grasp": self.q_pre.tolist(), "grasp": self.approach[-1].tolist(), "lifted": self.lift[-1].tolist(),
            "goal_pre": self.q_goal_pre.tolist(), "place": self.place[-1].tolist(),
        }


def flipped(T_world_base: np.ndarray) -> np.ndarray:
    """The same grasp turned 180 deg about its approach (the base frame's z): (4, 4)."""
    return T_world_base @ FLIP


def _back(distance: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = -distance
    return T


def _travel(home: np.ndarray, *segments: list[np.ndarray]) -> float:
    q = np.concatenate([home[None], *[np.asarray(s) for s in segments]])
    return float(np.abs(np.diff(q, axis=0)).sum())


def _variant(kin: ArmKinematics, T_base: np.ndarray, T_target: np.ndarray, cfg: ReachConfig, rng: np.random.Generator,
             free: Callable[[np.ndarray], bool] | None, is_flipped: bool) -> tuple[Chain | None, int]:
    """The chain of one variant, or None with the index in STAGES of the furthest stage any posture got to."""
    T_pre = T_base @ _back(cfg.pre_grasp)
    T_lifted = T_base.copy()
    T_lifted[2, 3] += cfg.lift
    T_goal = T_target @ T_base
    T_goal_pre = T_goal.copy()
    T_goal_pre[2, 3] += cfg.lift
    furthest = 0
    tried = 0
    for start in kin.starts(None, rng):
        if tried >= cfg.postures:
            break
        tried += 1
        q_pre = kin.ik(T_pre, seed=start, restarts=0)
        if q_pre is None:
            continue
        if free is not None and not free(q_pre):
            furthest = max(furthest, 1)
            continue
        furthest = max(furthest, 2)
        approach = kin.straight_line(q_pre, T_base, rng=rng)
        if approach is None:
            continue
        furthest = max(furthest, 3)
        lift = kin.straight_line(approach[-1], T_lifted, rng=rng)
        if lift is None:
            continue
        furthest = max(furthest, 4)
        q_goal_pre = kin.ik(T_goal_pre, seed=lift[-1], rng=rng)
        if q_goal_pre is None:
            continue
        furthest = max(furthest, 5)
        place = kin.straight_line(q_goal_pre, T_goal @ _back(cfg.place_above), rng=rng)
        if place is None:
            continue
        travel = _travel(kin.home, [q_pre], approach, lift, [q_goal_pre], place)
        return Chain(is_flipped, q_pre, approach, lift, q_goal_pre, place, travel), len(STAGES)
    return None, furthest


REASONS = ("from_below", "towards_base", "beyond_reach", "other")
"""Geometric reasons a chain stage is out of reach (why_unreachable)."""


def why_unreachable(T_world_base: np.ndarray, base_position: np.ndarray, shoulder_height: float = 0.333,
                    pre_grasp: float = 0.08, reach: float = 0.75) -> str:
    """The likely reason the arm on `base_position` (3,) m cannot take the gripper to T_world_base (4, 4) (the pose
    of the stage that failed, e.g. T_target @ grasp for goal stages), 8 cm back along its approach a:
    from_below    a points up: the gripper comes from under the horizontal;
    towards_base  a points within 60 deg of the direction to the arm's base, and is not steep (a_z > -0.7):
                  the hand would have to face the arm from the far side;
    beyond_reach  the pre-grasp is farther than `reach` m from the shoulder (joint 2);
    other         none of these (wrist or elbow limits, or the IK's restarts missed it)."""
    a = T_world_base[:3, 2]
    if a[2] > 0.0:
        return "from_below"
    to_base = (np.asarray(base_position) - T_world_base[:3, 3])[:2]
    horizontal = float(np.linalg.norm(a[:2]))
    if a[2] > -0.7 and horizontal > 1e-9 and a[:2] @ to_base / max(float(np.linalg.norm(to_base)), 1e-9) > 0.5 * horizontal:
        return "towards_base"
    shoulder = np.asarray(base_position) + np.array([0.0, 0.0, shoulder_height])
    if np.linalg.norm(T_world_base[:3, 3] - pre_grasp * a - shoulder) > reach:
        return "beyond_reach"
    return "other"


def plan_chain(kin: ArmKinematics, T_world_base: np.ndarray, T_target: np.ndarray, rng: np.random.Generator,
               config: ReachConfig = ReachConfig(), free: Callable[[np.ndarray], bool] | None = None) -> tuple[Chain | None, str]:
    """The reachable chain of a grasp (either symmetry, the smaller joint travel first), or (None, the stage
    the better variant failed at). `free(q)` says whether the arm at joint angles q (7,) is clear of the scene."""
    chains, furthest = [], 0
    for is_flipped in (False, True):
        T = flipped(T_world_base) if is_flipped else T_world_base
        chain, reached = _variant(kin, T, T_target, config, rng, free, is_flipped)
        if chain is not None:
            chains.append(chain)
        furthest = max(furthest, reached)
    if chains:
        return min(chains, key=lambda c: c.travel), ""
    return None, STAGES[furthest]
