"""Where the benchmark's grasps come from (the rows of its tables).

Every method returns grasps as gripper base poses T_world_base (K, 4, 4) with openings (K,) m,
best first. The learned and baseline planners are called through the gRPC client, as a robot stack
would; the Labels oracle takes the dataset's label grasps of the target's true mesh and has the
server's collision checker filter them (CheckCollision), like the paper's "Labels + CON".
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

import numpy as np
from gacgn_client import GraspPlannerClient
from gacgn_sim_eval.trial import Observation

from gacgn.files import temporary_sibling
from gacgn.grippers import PRESETS, GripperSpec
from gacgn.labels import GraspLabels, LabelConfig, approach_directions, generate_labels
from gacgn.objects import ObjectModel
from gacgn.planner import GraspCandidates, base_poses, grasp_frames

PANDA = PRESETS["panda"]


@dataclass
class Proposal:
    """Grasps of one method for one trial: base poses (K, 4, 4), openings (K,), widths, depths (K,),
    contacts (K, 3) world frame, and the planner's latency in ms (NaN when not measured)."""

    T_world_base: np.ndarray
    openings: np.ndarray
    widths: np.ndarray
    depths: np.ndarray
    contacts: np.ndarray
    latency_ms: float

    def __len__(self) -> int:
        return len(self.openings)

    def head(self, n: int) -> Proposal:
        return Proposal(self.T_world_base[:n], self.openings[:n], self.widths[:n], self.depths[:n], self.contacts[:n], self.latency_ms)

    def subset(self, keep: np.ndarray) -> Proposal:
        return Proposal(self.T_world_base[keep], self.openings[keep], self.widths[keep], self.depths[keep], self.contacts[keep], self.latency_ms)


def from_grasp_set(grasps, latency_ms: float) -> Proposal:
    return Proposal(grasps.base_poses, grasps.opening_widths, grasps.widths, grasps.finger_depths, grasps.contacts, latency_ms)


def beyond_panda(proposal: Proposal) -> Proposal:
    """Only grasps the Panda hand could not make: wider than its opening or deeper than its fingers."""
    keep = (proposal.widths > PANDA.max_width - 0.005) | (proposal.depths > PANDA.finger_depth)
    return proposal.subset(np.flatnonzero(keep))


def planner_proposal(client: GraspPlannerClient, obs: Observation, gripper: GripperSpec, backend: str, max_grasps: int, seed: int) -> Proposal:
    """Grasps from the server's `backend` for this gripper (its own collision filtering included)."""
    import time

    t0 = time.perf_counter()
    grasps = client.propose_grasps(
        obs.points_world, obs.mask, obs.T_target, gripper.as_dict(), camera_pose=obs.T_world_camera,
        points_in_world=True, max_grasps=max_grasps, backend=backend, seed=seed,
    )
    return from_grasp_set(grasps, 1e3 * (time.perf_counter() - t0))


def object_labels(model: ObjectModel, cache: pathlib.Path, num_pairs: int = 5000) -> GraspLabels:
    """The label pairs of an object, computed once and cached."""
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{model.spec.object_id}_{num_pairs}.npz"
    if path.exists():
        return GraspLabels.load(path)
    labels = generate_labels(model.mesh, LabelConfig(num_pairs=num_pairs), seed=0)
    tmp = temporary_sibling(path, ".npz")
    labels.save(tmp)
    tmp.replace(path)
    return labels


def label_candidates(labels: GraspLabels, T_world_object: np.ndarray, gripper: GripperSpec, margin: float = 0.005) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every label grasp the gripper can make, world frame: base poses, openings, widths, depths, contacts."""
    contacts, baselines, widths, depths = labels.directed()
    K = depths.shape[1]
    ok = (widths <= gripper.max_width - margin) & (widths >= gripper.min_width)
    rows, bins = np.nonzero(np.isfinite(depths) & (depths <= gripper.finger_depth) & ok[:, None])
    a_obj = approach_directions(baselines[rows], K)[np.arange(len(rows)), bins]
    R, t = T_world_object[:3, :3], T_world_object[:3, 3]
    cands = GraspCandidates(
        contact_indices=np.zeros(len(rows), np.int64),
        contacts=contacts[rows] @ R.T + t,
        baselines=baselines[rows] @ R.T,
        approaches=a_obj @ R.T,
        widths=widths[rows],
        depths=depths[rows, bins],
        scores=np.ones(len(rows)),
        width_verified=np.ones(len(rows), bool),
    )
    T_base = base_poses(grasp_frames(cands), gripper, cands.depths)
    # Openings on a 5 mm grid keep the number of CheckCollision calls small.
    openings = np.minimum(gripper.max_width, np.ceil((cands.widths + 2 * margin) / 0.005) * 0.005)
    return T_base, openings, cands.widths, cands.depths, cands.contacts


def labels_proposal(
    client: GraspPlannerClient, obs: Observation, labels: GraspLabels, T_world_object: np.ndarray, gripper: GripperSpec,
    max_grasps: int, rng: np.random.Generator, sample: int = 300,
) -> Proposal:
    """Labels + CON: random label grasps kept when the server's checker finds them free at start and goal."""
    import time

    T_base, openings, widths, depths, contacts = label_candidates(labels, T_world_object, gripper)
    if len(T_base) == 0:
        return Proposal(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3)), float("nan"))
    pick = rng.permutation(len(T_base))[:sample]
    T_base, openings, widths, depths, contacts = T_base[pick], openings[pick], widths[pick], depths[pick], contacts[pick]
    t0 = time.perf_counter()
    free = np.ones(len(T_base), bool)
    for opening in np.unique(openings):
        sel = np.flatnonzero(openings == opening)
        start = client.check_collision(obs.points_world, T_base[sel], gripper.as_dict(), camera_pose=obs.T_world_camera, points_in_world=True, opening_width=float(opening))
        goal = client.check_collision(
            obs.points_world, obs.T_target @ T_base[sel], gripper.as_dict(), ignore_mask=obs.mask,
            camera_pose=obs.T_world_camera, points_in_world=True, opening_width=float(opening),
        )
        free[sel] = ~start.in_collision & ~goal.in_collision
    keep = np.flatnonzero(free)[:max_grasps]
    return Proposal(T_base[keep], openings[keep], widths[keep], depths[keep], contacts[keep], 1e3 * (time.perf_counter() - t0))
