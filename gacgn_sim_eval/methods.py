"""Where the benchmark's grasps come from: the rows of its tables, behind one protocol.

A Method proposes grasps for one trial: `propose(client, observation, gripper, rng) -> Proposal`,
gripper base poses T_world_base (K, 4, 4) with openings (K,) m, best first. Methods register by
name in METHODS; the trial code never names one. The learned and baseline planners are called
through the gRPC client, as a robot stack would. The oracle, Labels + CON, takes the dataset's label
grasps of the target's true mesh (Observation.target_model, ground truth only oracles read) and runs
the planner's own pipeline on them (gacgn.planning.planner.plan_grasps: the gripper's width and depth
filters, duplicate suppression, batches checked at start and goal with the learned occupancy
checker, the insertion fallback) until as many pass as a planner is asked for, or the labels run out.
Its labels are the pad-checked ones in a random order; the row Labels (shake-tested) + CON takes them after
the training data's shake test (failed pairs dropped), walked by hold probability.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from gacgn_client import GraspPlannerClient
from scipy.spatial import cKDTree

from gacgn.core.files import atomic_path
from gacgn.core.grippers import PRESETS, GripperSpec, base_poses
from gacgn.core.transforms import approach_directions
from gacgn.data.dataset import PHYSICS_SAMPLES
from gacgn.data.labels import GraspLabels, LabelConfig, generate_labels
from gacgn.data.objects import ObjectModel
from gacgn.data.physics import PhysicsConfig, check_labels, with_physics
from gacgn.planning.planner import GraspCandidates, PlanOptions, Scene, grasp_frames, plan_grasps
from gacgn_sim_eval.robot import FLANGE_TO_BASE_RPY, HOME, ROBOT_BASE
from gacgn_sim_eval.trial import Observation, TrialConfig

PANDA = PRESETS["panda"]


@dataclass
class Proposal:
    """Grasps of one method for one trial: base poses (K, 4, 4), openings (K,), widths, depths (K,),
    contacts (K, 3) world frame, the planner's latency in ms (NaN when not measured) and, from the server's
    planner, its rejection counts per stage (ProposeGraspsResponse.rejected; empty for other methods)."""

    T_world_base: np.ndarray
    openings: np.ndarray
    widths: np.ndarray
    depths: np.ndarray
    contacts: np.ndarray
    latency_ms: float
    rejected: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.openings)

    def head(self, n: int) -> Proposal:
        return self.subset(np.arange(min(n, len(self))))

    def subset(self, keep: np.ndarray) -> Proposal:
        return Proposal(self.T_world_base[keep], self.openings[keep], self.widths[keep], self.depths[keep], self.contacts[keep],
                        self.latency_ms, self.rejected)

    @staticmethod
    def empty() -> Proposal:
        return Proposal(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3)), float("nan"))


class Method(Protocol):
    """A row of the benchmark."""

    title: str
    """The row's label in the report."""

    def unavailable(self, info) -> str:
        """"" when the server (its GetServerInfoResponse `info`) can run this method, else why not."""
        ...

    def propose(self, client: GraspPlannerClient, observation: Observation, gripper: GripperSpec, rng: np.random.Generator) -> Proposal:
        """Grasps for the observation's target, best first (at most observation.max_grasps)."""
        ...


def simulated_arm(config: TrialConfig = TrialConfig()) -> dict:
    """The benchmark's arm as ProposeGrasps' `robot`: the Panda preset standing at ROBOT_BASE, the gripper on its flange
    as gacgn_sim_eval.robot mounts it (FLANGE_TO_BASE_RPY), the trial's pre-grasp and lift distances, home HOME."""
    from scipy.spatial.transform import Rotation

    T_world_robot = np.eye(4)
    T_world_robot[:3, 3] = ROBOT_BASE
    T_flange_gripper = np.eye(4)
    T_flange_gripper[:3, :3] = Rotation.from_euler("xyz", FLANGE_TO_BASE_RPY).as_matrix()
    return {"preset": "panda", "T_world_robot": T_world_robot, "T_flange_gripper": T_flange_gripper, "home": HOME,
            "pre_grasp": config.pre_grasp, "lift": config.lift}


def _backends(info) -> set[str]:
    return {b.name for b in info.backends}


@dataclass
class PlannerMethod:
    """A server backend through ProposeGrasps, its own collision filtering included; with `robot` (a client robot
    dict), only grasps that arm reaches. Two methods on one backend and robot share the request
    (Observation.shared), so their rows see the same grasps."""

    title: str
    backend: str
    robot: dict | None = None

    def unavailable(self, info) -> str:
        return "" if self.backend in _backends(info) else f"no {self.backend} backend (its bundled weights are missing)"

    def propose(self, client: GraspPlannerClient, observation: Observation, gripper: GripperSpec, rng: np.random.Generator) -> Proposal:
        key = ("planner", self.backend, self.robot is not None)
        if key not in observation.shared:
            t0 = time.perf_counter()
            grasps = client.propose_grasps(
                observation.points_world, observation.mask, observation.T_target, gripper.as_dict(),
                camera_pose=observation.T_world_camera, points_in_world=True, max_grasps=observation.max_grasps,
                backend=self.backend, seed=observation.seed, robot=self.robot, opening_margin=observation.opening_margin,
                target_in_start=observation.target_in_start,
            )
            observation.shared[key] = Proposal(grasps.base_poses, grasps.opening_widths, grasps.widths, grasps.finger_depths,
                                               grasps.contacts, 1e3 * (time.perf_counter() - t0), dict(grasps.rejected))
        return observation.shared[key]


@dataclass
class BeyondPandaMethod(PlannerMethod):
    """The backend's grasps that the Panda hand could not make: wider than its opening or deeper than its fingers."""

    def propose(self, client: GraspPlannerClient, observation: Observation, gripper: GripperSpec, rng: np.random.Generator) -> Proposal:
        proposal = super().propose(client, observation, gripper, rng)
        keep = (proposal.widths > PANDA.max_width - 0.005) | (proposal.depths > PANDA.finger_depth)
        return proposal.subset(np.flatnonzero(keep))


def object_labels(model: ObjectModel, cache: pathlib.Path, num_pairs: int = 5000, physics: PhysicsConfig | None = None) -> GraspLabels:
    """The label pairs of an object, computed once and cached (atomically, so workers may share the cache), under a
    name that carries a hash of the label settings: labels made with other settings are never reused.

    With `physics`, the pairs are also shake-tested as `gacgn-data generate` does (gacgn.data.physics.check_labels on
    physics.samples of them, seed 0): the pairs that failed are dropped and every other pair carries its hold
    probability (GraspLabels.physics), cached under a name that hashes both settings."""
    cache.mkdir(parents=True, exist_ok=True)
    config = LabelConfig(num_pairs=num_pairs)
    settings = config.as_dict() if physics is None else {"labels": config.as_dict(), "physics": dataclasses.asdict(physics)}
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]
    path = cache / f"{model.spec.object_id}_{digest}.npz"
    if path.exists():
        return GraspLabels.load(path)
    if physics is None:
        labels = generate_labels(model.mesh, config, seed=0)
    else:
        pads = object_labels(model, cache, num_pairs)
        labels = with_physics(pads, check_labels(model, pads, cache, physics, seed=0), physics)
    with atomic_path(path, ".npz") as tmp:
        labels.save(tmp)
    return labels


def label_grasps(labels: GraspLabels, T_world_object: np.ndarray, scored: bool = False) -> GraspCandidates:
    """Every label grasp (contact, approach bin with a finite depth) in the world frame, for any gripper;
    contact_indices are 0 (callers that pass them to the planner set them). Scores are 1, or with `scored` each
    pair's GraspLabels.score() (its hold probability where the labels were shake-tested)."""
    contacts, baselines, widths, depths = labels.directed()
    K = depths.shape[1]
    rows, bins = np.nonzero(np.isfinite(depths))
    a_obj = approach_directions(baselines[rows], K)[np.arange(len(rows)), bins]
    R, t = T_world_object[:3, :3], T_world_object[:3, 3]
    return GraspCandidates(
        contact_indices=np.zeros(len(rows), np.int64),
        contacts=contacts[rows] @ R.T + t,
        baselines=baselines[rows] @ R.T,
        approaches=a_obj @ R.T,
        widths=widths[rows],
        depths=depths[rows, bins],
        scores=labels.directed_quality()[rows].astype(np.float64) if scored else np.ones(len(rows)),
        width_verified=np.ones(len(rows), bool),
    )


def gripper_label_grasps(labels: GraspLabels, T_world_object: np.ndarray, gripper: GripperSpec,
                         margin: float = 0.005) -> tuple[GraspCandidates, np.ndarray]:
    """The label grasps (world frame) the gripper can make, its width less `margin` per side and its finger depth
    allowing, and the opening (m) of each: its width plus `margin` per finger, capped at max_width."""
    c = label_grasps(labels, T_world_object)
    c = c.subset((c.widths <= gripper.max_width - margin) & (c.widths >= gripper.min_width) & (c.depths <= gripper.finger_depth))
    return c, np.minimum(gripper.max_width, c.widths + 2 * margin)


def label_candidates(labels: GraspLabels, T_world_object: np.ndarray, gripper: GripperSpec, margin: float = 0.005) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every label grasp the gripper can make, world frame: base poses, openings, widths, depths, contacts."""
    c, openings = gripper_label_grasps(labels, T_world_object, gripper, margin)
    T_base = base_poses(grasp_frames(c), gripper, c.depths)
    return T_base, openings, c.widths, c.depths, c.contacts


@dataclass
class LabelGenerator:
    """A planner backend (gacgn.planning.planner.GraspGenerator) that proposes an object's label grasps in a random
    order: the oracle's candidates, each tied to the observed target point nearest its contact. With `scored`, each
    carries its pair's GraspLabels.score(), so the planner's ranking walks them best first (random among equals)."""

    labels: GraspLabels
    T_world_object: np.ndarray
    scored: bool = False
    name: str = "labels"
    description: str = "label grasps of the true mesh (oracle)"

    def generate(self, scene: Scene, gripper: GripperSpec, rng: np.random.Generator) -> GraspCandidates:
        cands = label_grasps(self.labels, self.T_world_object, self.scored)
        target = np.flatnonzero(scene.target_mask)
        if len(cands) == 0 or len(target) == 0:
            return GraspCandidates.empty()
        _, nearest = cKDTree(scene.points_world[target]).query(cands.contacts, k=1)
        cands = dataclasses.replace(cands, contact_indices=target[nearest])
        return cands.subset(rng.permutation(len(cands)))


@dataclass
class LabelsConMethod:
    """Labels + CON: the planner's pipeline on the target's label grasps with the learned occupancy checker
    (the server's CON, loaded here from the same bundled weights). With `physics`, the labels are shake-tested first
    (object_labels) and walked by hold probability, as the training data's labels are made and scored."""

    cache: pathlib.Path
    title: str = "Labels + CON"
    physics: PhysicsConfig | None = None
    _checker: object = dataclasses.field(default=None, repr=False)
    """The occupancy checker, loaded on the first proposal (in the worker process that uses it)."""

    def unavailable(self, info) -> str:
        return "" if "occupancy" in {c.name for c in info.collision_checkers} else "the server has no occupancy checker (CON)"

    def checker(self):
        if self._checker is None:
            from gacgn.nets.weights import bundled_weights
            from gacgn.planning.backends import OCCUPANCY_WEIGHTS
            from gacgn.planning.occupancy import OccupancyCollisionChecker

            self._checker = OccupancyCollisionChecker(bundled_weights(OCCUPANCY_WEIGHTS))
        return self._checker

    def propose(self, client: GraspPlannerClient, observation: Observation, gripper: GripperSpec, rng: np.random.Generator) -> Proposal:
        if observation.target_model is None or observation.T_world_object is None:
            raise ValueError("Labels + CON needs the target's true model and pose (Observation.target_model)")
        labels = object_labels(observation.target_model, self.cache / "labels", physics=self.physics)
        scene = Scene.create(observation.points_world, observation.mask, observation.T_world_camera[:3, 3])
        generator = LabelGenerator(labels, observation.T_world_object, scored=self.physics is not None)
        t0 = time.perf_counter()
        result = plan_grasps(scene, observation.T_target, gripper, generator, self.checker(),
                             PlanOptions(max_grasps=observation.max_grasps, seed=int(rng.integers(1 << 31)),
                                         **({} if observation.opening_margin is None else {"opening_margin": observation.opening_margin}),
                                         **({} if observation.target_in_start is None else {"target_in_start": observation.target_in_start})))
        g = result.grasps
        return Proposal(g.T_world_base, g.openings, g.widths, g.depths, g.contacts, 1e3 * (time.perf_counter() - t0),
                        dict(result.rejected))


def registry(cache: pathlib.Path) -> dict[str, Method]:
    """Every method by name, in the tables' row order; `cache` holds what methods compute once (labels)."""
    return {
        "labels_con": LabelsConMethod(cache),
        "labels_physics_con": LabelsConMethod(cache, "Labels (shake-tested) + CON", PhysicsConfig(samples=PHYSICS_SAMPLES)),
        "gacgn": PlannerMethod("GACGN", "gacgn"),
        "gacgn_reach": PlannerMethod("GACGN + reach", "gacgn", simulated_arm()),
        "gacgn_beyond_panda": BeyondPandaMethod("GACGN (>Panda)", "gacgn"),
        "panda_only_con": PlannerMethod("Panda-only + CON (CGN + CON stand-in)", "gacgn_panda"),
        "geometric": PlannerMethod("Geometric (GPD-style)", "geometric"),
    }


METHODS = {name: m.title for name, m in registry(pathlib.Path(".")).items()}
"""Method name -> row title."""
