"""Physics-checked labels: does a label grasp hold its object when executed in PyBullet?

ACRONYM's protocol in spirit, on our labels (gacgn.data.labels): a floating parallel-jaw hand with thin
fingers (its base held by a constraint, so gravity does not act on it), the object free with its mass at
its own frame's origin. For each sampled label (a directed contact pair and one approach bin the test hand's
fingers reach to full depth) the hand opens to the label's width plus a margin at the label's base pose (the
planner's insertion, gacgn.core.grippers.base_poses); a hand that touches the object before closing is
counted `blocked` and not executed. Gravity off, the fingers close under force control; gravity on, the hand
lifts 10 cm and shakes (along its approach and about its closing axis); the label *holds* when the object is
still between both fingers at the end of the shake, and had not turned (10 deg) or shifted (1 cm) in the hand
from the start of closing to the end of the lift (the benchmark's `misplaced` failures come from objects
turning as flat pads square up on an edge).

`check_labels` executes a sample of an object's labels; `hold_probability` turns the outcomes into every
label's estimated hold probability (its own outcome where executed, else the object's smoothed hold share in
the label's pad-quality bin); `with_physics` drops the pairs that failed and attaches the probabilities
(GraspLabels.physics), which the training then learns as the label's quality. gacgn-data runs this per object
(DatasetConfig.physics); gacgn_sim_eval.label_physics reports it per object, category and quality bin.

Frames: object frame = world frame of the simulation; poses (4, 4), metres.
"""

from __future__ import annotations

import dataclasses
import pathlib
from dataclasses import dataclass

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from gacgn.core.gripper_urdf import gripper_urdf, load_urdf_text
from gacgn.core.grippers import GripperSpec, base_poses
from gacgn.core.transforms import approach_directions, frames_from_axes, pose_from_pq, pq_from_pose
from gacgn.data.labels import GraspLabels
from gacgn.data.objects import ObjectModel, write_collision_obj

QUALITY_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0001)
"""Edges of the pad-quality bins: the label-quality model (the share that holds per bin)."""


@dataclass(frozen=True)
class PhysicsConfig:
    """The shake test. Lengths in metres, forces in newtons, times in simulation steps of 1/240 s."""

    samples: int = 500
    """Labels executed per object (0: no physics check)."""
    finger_depth: float = 0.08
    finger_width: float = 0.01
    """The pad's width (the labels' 1 cm pad)."""
    finger_thickness: float = 0.006
    max_width: float = 0.26
    opening_margin: float = 0.01
    """The fingers open to the label's width plus this."""
    force: float = 40.0
    """Per finger, while closing and holding."""
    close_steps: int = 480
    close_speed: float = 0.03
    """Metres per second each finger closes at."""
    lift: float = 0.10
    lift_steps: int = 240
    shake_steps: int = 480
    shake_amplitude: float = 0.02
    """Metres along the approach."""
    shake_angle: float = 0.3
    """Radians about the closing axis."""
    shake_periods: int = 4
    object_friction: float = 0.8
    max_turn_deg: float = 10.0
    max_shift: float = 0.01
    """A held object that turned more than this (deg) or moved more than this (m) in the hand between the start of
    closing and the end of the lift does not count as holding: the grasp would put it down off its goal."""
    touch_depth: float = 0.0005
    """A hand penetrating the object deeper than this (m) before closing is blocked."""
    prior_hold: float = 0.7
    """The hold share assumed before an object's outcomes are seen (about the share of pad-checked labels that hold
    on the test objects, `gacgn-sim-eval labels`)."""
    smoothing: float = 4.0
    """Pseudo-counts pulling an object's share towards prior_hold, and a quality bin's towards the object's."""


def thin_hand(config: PhysicsConfig) -> GripperSpec:
    """The test hand: thin fingers of the labels' pad width, a small palm."""
    return GripperSpec(name="physics_check", finger_depth=config.finger_depth, min_width=0.0, max_width=config.max_width,
                       finger_width=config.finger_width, finger_thickness=config.finger_thickness,
                       palm_width=config.max_width + 2 * config.finger_thickness + 0.01, palm_depth=0.02, palm_height=0.02)


@dataclass(frozen=True)
class LabelPhysics:
    """Per executed sample: the label index into GraspLabels.directed() (n,), its approach bin (n,), width (n,) m,
    quality (n,), blocked (n,) bool (the open hand touched the object, not executed), held (n,) bool."""

    label_index: np.ndarray
    approach_bin: np.ndarray
    widths: np.ndarray
    quality: np.ndarray
    blocked: np.ndarray
    held: np.ndarray

    def hold_share(self) -> float:
        executed = ~self.blocked
        return float(self.held[executed].mean()) if executed.any() else float("nan")

    def as_record(self) -> dict:
        """JSON-ready lists (from_record reads them back)."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in LabelPhysics.__dataclass_fields__}

    @staticmethod
    def from_record(record: dict) -> LabelPhysics:
        return LabelPhysics(**{k: np.asarray(record[k]) for k in LabelPhysics.__dataclass_fields__})


class ShakeTest:
    """One PyBullet world with the object and the hand."""

    def __init__(self, model: ObjectModel, config: PhysicsConfig, cache_dir) -> None:
        self.config = config
        self.c = p.connect(p.DIRECT)
        c = self.c
        p.setPhysicsEngineParameter(numSolverIterations=80, physicsClientId=c)
        path = pathlib.Path(cache_dir) / f"{model.spec.object_id}.obj"  # the name gacgn.data.scenes caches it under
        if not path.exists():
            write_collision_obj(model, path)
        shape = p.createCollisionShape(p.GEOM_MESH, fileName=str(path), physicsClientId=c)
        self.object = p.createMultiBody(model.spec.mass, shape, physicsClientId=c)
        p.changeDynamics(self.object, -1, lateralFriction=config.object_friction, physicsClientId=c)
        self.gripper = thin_hand(config)
        self.hand = load_urdf_text(gripper_urdf(self.gripper), c)
        names = {p.getJointInfo(self.hand, j, physicsClientId=c)[1].decode(): j for j in range(p.getNumJoints(self.hand, physicsClientId=c))}
        self.fingers = [names["finger_left_joint"], names["finger_right_joint"]]
        self.constraint = p.createConstraint(self.hand, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=c)

    def close(self) -> None:
        p.disconnect(self.c)

    def _hold_base(self, T: np.ndarray) -> None:
        pos, quat = pq_from_pose(T)
        p.changeConstraint(self.constraint, pos, quat, maxForce=2000, physicsClientId=self.c)

    def execute(self, T_world_base: np.ndarray, opening: float) -> tuple[bool, bool]:
        """(blocked, held) of one grasp: the hand's base at T_world_base (4, 4), the fingers open to `opening` m."""
        c, cfg = self.c, self.config
        p.setGravity(0, 0, 0, physicsClientId=c)
        p.resetBasePositionAndOrientation(self.object, [0, 0, 0], [0, 0, 0, 1], physicsClientId=c)
        p.resetBaseVelocity(self.object, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        pos, quat = pq_from_pose(T_world_base)
        p.resetBasePositionAndOrientation(self.hand, pos, quat, physicsClientId=c)
        self._hold_base(T_world_base)
        for j in self.fingers:
            p.resetJointState(self.hand, j, 0.5 * opening, physicsClientId=c)
            p.setJointMotorControl2(self.hand, j, p.POSITION_CONTROL, targetPosition=0.5 * opening, force=cfg.force, physicsClientId=c)
        p.performCollisionDetection(physicsClientId=c)
        if any(pt[8] < -cfg.touch_depth for pt in p.getContactPoints(self.hand, self.object, physicsClientId=c)):
            return True, False
        start = self._object_in_hand()
        for j in self.fingers:
            p.setJointMotorControl2(self.hand, j, p.VELOCITY_CONTROL, targetVelocity=-cfg.close_speed, force=cfg.force, physicsClientId=c)
        for _ in range(cfg.close_steps):
            p.stepSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        lifted = T_world_base.copy()
        for k in range(1, cfg.lift_steps + 1):
            lifted[2, 3] = T_world_base[2, 3] + cfg.lift * k / cfg.lift_steps
            self._hold_base(lifted)
            p.stepSimulation(physicsClientId=c)
        moved = np.linalg.inv(start) @ self._object_in_hand()  # closed and lifted: has it turned in the hand?
        turn = np.degrees(np.arccos(np.clip(0.5 * (np.trace(moved[:3, :3]) - 1.0), -1.0, 1.0)))
        steady = turn <= cfg.max_turn_deg and np.linalg.norm(moved[:3, 3]) <= cfg.max_shift
        approach, closing = lifted[:3, 2], lifted[:3, 0]
        for k in range(cfg.shake_steps):
            phase = 2.0 * np.pi * cfg.shake_periods * k / cfg.shake_steps
            T = lifted.copy()
            T[:3, 3] += cfg.shake_amplitude * np.sin(phase) * approach
            T[:3, :3] = Rotation.from_rotvec(cfg.shake_angle * np.sin(phase) * closing).as_matrix() @ lifted[:3, :3]
            self._hold_base(T)
            p.stepSimulation(physicsClientId=c)
        touching = [any(pt[8] < 0.001 for pt in p.getContactPoints(self.hand, self.object, linkIndexA=j, physicsClientId=c))
                    for j in self.fingers]
        height = p.getBasePositionAndOrientation(self.object, physicsClientId=c)[0][2]
        return False, bool(all(touching) and height > 0.5 * cfg.lift and steady)

    def _object_in_hand(self) -> np.ndarray:
        """T_hand_object (4, 4) now."""
        hand = pose_from_pq(*p.getBasePositionAndOrientation(self.hand, physicsClientId=self.c))
        obj = pose_from_pq(*p.getBasePositionAndOrientation(self.object, physicsClientId=self.c))
        return np.linalg.inv(hand) @ obj


def check_labels(model: ObjectModel, labels: GraspLabels, cache_dir, config: PhysicsConfig = PhysicsConfig(),
                 seed: int = 0) -> LabelPhysics:
    """Execute config.samples of the object's directed labels (GraspLabels.directed()), each at a random approach bin
    whose finger depth the test hand reaches in full (deeper ones would put its palm into the object); `cache_dir`
    keeps the object's collision mesh."""
    rng = np.random.default_rng(seed)
    contacts, baselines, widths, depths = labels.directed()
    quality = np.concatenate([labels.quality, labels.quality])  # the pad quality, whatever the labels' score
    reach = np.isfinite(depths) & (np.nan_to_num(depths, nan=np.inf) <= config.finger_depth)
    fits = reach.any(axis=1) & (widths + config.opening_margin <= config.max_width)
    rows = np.flatnonzero(fits)
    rows = np.sort(rng.choice(rows, min(config.samples, len(rows)), replace=False)) if len(rows) else rows
    K = depths.shape[1]
    bins = np.array([rng.choice(np.flatnonzero(reach[r])) for r in rows], dtype=np.int64)
    a = approach_directions(baselines[rows], K)[np.arange(len(rows)), bins] if len(rows) else np.zeros((0, 3))
    hand = thin_hand(config)
    T_tcp = frames_from_axes(contacts[rows] + 0.5 * widths[rows, None] * baselines[rows], baselines[rows], a)
    T_base = base_poses(T_tcp, hand, np.minimum(depths[rows, bins], hand.finger_depth))
    bench = ShakeTest(model, config, cache_dir)
    try:
        outcomes = [bench.execute(T, min(config.max_width, w + config.opening_margin)) for T, w in zip(T_base, widths[rows], strict=True)]
    finally:
        bench.close()
    blocked = np.array([o[0] for o in outcomes], dtype=bool)
    held = np.array([o[1] for o in outcomes], dtype=bool)
    return LabelPhysics(rows, bins, widths[rows], quality[rows], blocked, held)


def hold_probability(labels: GraspLabels, result: LabelPhysics, config: PhysicsConfig = PhysicsConfig()) -> np.ndarray:
    """(P,) float32 in [0, 1]: each pair's estimated hold probability.

    An executed pair (either direction) gets its outcome, 1 or 0 (held in any executed direction counts); every
    other pair the object's hold share in its pad-quality bin (QUALITY_BINS), smoothed: the object's share is
    (held + s x prior_hold) / (executed + s), a bin's (held_bin + s x object's) / (executed_bin + s), s =
    config.smoothing. Blocked samples were not executed and count for nothing."""
    P = len(labels)
    executed = ~result.blocked
    pair = result.label_index % P if P else result.label_index
    s = config.smoothing
    share = (result.held[executed].sum() + s * config.prior_hold) / (executed.sum() + s)
    quality = labels.quality
    out = np.empty(P, np.float32)
    for lo, hi in zip(QUALITY_BINS[:-1], QUALITY_BINS[1:], strict=True):
        in_bin = (result.quality >= lo) & (result.quality < hi) & executed
        out[(quality >= lo) & (quality < hi)] = (result.held[in_bin].sum() + s * share) / (in_bin.sum() + s)
    held_pairs = np.unique(pair[executed & result.held])
    failed_pairs = np.setdiff1d(np.unique(pair[executed & ~result.held]), held_pairs)
    out[failed_pairs] = 0.0
    out[held_pairs] = 1.0
    return out


def with_physics(labels: GraspLabels, result: LabelPhysics, config: PhysicsConfig = PhysicsConfig()) -> GraspLabels:
    """The labels with their hold probabilities attached (GraspLabels.physics) and the pairs that failed the shake
    test (probability 0) dropped; their pad quality is kept."""
    prob = hold_probability(labels, result, config)
    keep = prob > 0.0
    return GraspLabels(labels.p1[keep], labels.p2[keep], labels.depths[keep], labels.quality[keep], prob[keep])


def summarise(results: dict[str, LabelPhysics], categories: dict[str, str], config: PhysicsConfig = PhysicsConfig()) -> dict:
    """Hold shares per object, per category and per label-quality bin (QUALITY_BINS), with counts."""
    def share(held: np.ndarray) -> dict:
        return {"held": int(held.sum()), "executed": int(len(held)), "share": float(held.mean()) if len(held) else float("nan")}

    per_object = {k: {**share(r.held[~r.blocked]), "blocked": int(r.blocked.sum())} for k, r in results.items()}
    per_category: dict[str, list] = {}
    for k, r in results.items():
        per_category.setdefault(categories.get(k, "other"), []).append(r.held[~r.blocked])
    quality = np.concatenate([r.quality[~r.blocked] for r in results.values()]) if results else np.zeros(0)
    held = np.concatenate([r.held[~r.blocked] for r in results.values()]) if results else np.zeros(0, bool)
    bins = [{"quality": [lo, min(hi, 1.0)], **share(held[(quality >= lo) & (quality < hi)])}
            for lo, hi in zip(QUALITY_BINS[:-1], QUALITY_BINS[1:], strict=True)]
    return {"objects": per_object, "categories": {c: share(np.concatenate(v)) for c, v in per_category.items()},
            "quality_bins": bins, "overall": share(held), "config": dataclasses.asdict(config)}
