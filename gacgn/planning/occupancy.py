"""The learned collision checker: gripper query points decoded by the occupancy network.

Gripper query points (base frame, metres) fill the finger and palm boxes of a GripperSpec on a
regular grid of `spacing` (the boxes' surfaces and interiors, at least two points per side) and its
optional body mesh (grid points inside plus surface samples), cached per gripper at its max_width (the
fingers are moved to each pose's opening in the batched transform). A pose
collides when the largest predicted occupancy over its query points reaches the threshold chosen on
validation data (stored with the weights), or when observed points lie inside the gripper (what the
camera saw). The observed-point test runs first; the network then decodes each remaining pose's points in
stages, the fingertips first (where collisions show first), each stage only for poses still below the threshold. Query points the
camera saw through (more than 1 cm in front of every observed surface near their ray) are free by
observation and skip the decoder; occluded, unobserved and near-surface points go to the network.
"""

from __future__ import annotations

import copy
import functools
import pathlib
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from gacgn.core.errors import CostExceeded
from gacgn.core.grippers import GripperSpec
from gacgn.core.jit import compiled
from gacgn.core.pointcloud import SEEN_THROUGH_MARGIN, DepthBuffer, seen_through, viewing_frame
from gacgn.nets.runtime import device_name, make_decoder, make_scene_encoder
from gacgn.nets.weights import ModelInfo, load_occupancy_network, sha256_of
from gacgn.planning.collision import BOX_SIDES, CollisionResult, EmptyScene, PointCloudScene

MAX_QUERY_POINTS_PER_POSE = 20_000
"""Most occupancy query points one gripper pose may need (the presets need 600-816 at the default spacing)."""
MAX_QUERY_POINTS_PER_CALL = 40_000_000
"""Most query points one CheckCollision call may ask to decode (poses x points per pose; about 4 s here)."""
DESCRIPTION = "learned occupancy of the scene, occluded parts included, at points filling the gripper, plus the observed points"
DECODE_CHUNK_POINTS = 1_000_000
"""Query points decoded per network call: poses are taken in chunks so that memory stays bounded."""


@functools.lru_cache(maxsize=64)
def gripper_query_template(gripper: GripperSpec, spacing: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The gripper's query points at its max_width, (Q, 3) base frame (m), and the side (Q,) of each:
    -1 left finger, +1 right finger, 0 palm and body mesh (gacgn.planning.collision.BOX_SIDES). The points fill
    the boxes on a grid about `spacing` apart (at least two points per side), then the body mesh if
    it has one (gacgn.core.gripper_mesh.BodyMesh.query_points). The finger boxes keep their size at every
    opening, so the points at opening o are these with x moved by side * (o - max_width) / 2."""
    out, sides = [], []
    for side, (lo, hi) in zip(BOX_SIDES, gripper.boxes(gripper.max_width), strict=True):
        axes = [np.linspace(a, b, max(2, int(np.ceil((b - a) / spacing)) + 1)) for a, b in zip(lo, hi, strict=True)]
        out.append(np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3))
        sides.append(np.full(len(out[-1]), side))
    if gripper.body_mesh is not None:
        out.append(gripper.body_mesh.query_points(spacing))
        sides.append(np.zeros(len(out[-1])))
    return np.concatenate(out), np.concatenate(sides)


def gripper_query_points(gripper: GripperSpec, opening: float, spacing: float = 0.01) -> np.ndarray:
    """(Q, 3) query points of the gripper at `opening` (m), base frame (see gripper_query_template)."""
    q, side = gripper_query_template(gripper, spacing)
    q = q.copy()
    q[:, 0] += side * 0.5 * (float(opening) - gripper.max_width)
    return q


class OccupancyScene:
    """One encoded scene: the feature planes and the frame they live in."""

    def __init__(self, checker: OccupancyCollisionChecker, points_world: np.ndarray, camera_position: np.ndarray) -> None:
        self.checker = checker
        self.camera = np.asarray(camera_position, dtype=np.float64)
        self.R = viewing_frame(points_world, self.camera)
        view = (np.asarray(points_world, np.float64) - self.camera) @ self.R
        self.centre = view.mean(axis=0)
        self.half = 0.5 * checker.model.config.extent
        self.free_space = DepthBuffer(points_world, self.camera, self.R) if checker.cull_free_space else None
        self.observed = PointCloudScene(points_world, min_points=1, score_points=1) if checker.observed_points else None
        model = checker.model
        if checker.input_points and len(view) > checker.input_points:
            view = view[np.random.default_rng(0).choice(len(view), checker.input_points, replace=False)]
        with torch.inference_mode():
            pts = torch.from_numpy(view.astype(np.float32))[None].to(checker.device)
            centre = torch.from_numpy(self.centre.astype(np.float32))[None].to(checker.device)
            self.planes = checker.encoder.encode(model.normalise(pts, centre))
        self.prepared = checker.decoder.prepare(self.planes)

    def with_observed(self, points_world: np.ndarray) -> OccupancyScene:
        """This scene's encoding with the observed-point test over other points (M, 3) world frame (a start scene whose
        network encoding leaves the target out while its observed points are still tested: gacgn.planning.planner
        .start_without_target); the encoding is shared, not copied."""
        other = copy.copy(self)
        if self.checker.observed_points:
            other.observed = PointCloudScene(points_world, min_points=1, score_points=1)
        return other

    def to_normalised(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (3, 3), b (3,)): normalised network coordinates = world @ A + b."""
        A = self.R / self.half
        return A, -(self.camera @ self.R + self.centre) / self.half

    def decode(self, q: np.ndarray) -> np.ndarray:
        """Occupancy probability (M,) at normalised points q (M, 3) float32; 0 where the camera saw free space."""
        out = np.zeros(len(q), dtype=np.float32)
        todo = np.arange(len(q))
        if self.free_space is not None:
            todo = np.flatnonzero(~self.free_space.is_free_in_frame(q * np.float32(self.half) + self.centre.astype(np.float32)))
        if len(todo):
            out[todo] = self.checker.decoder.occupancy(self.prepared, np.ascontiguousarray(q[todo]))
        return out

    def occupancy(self, points_world: np.ndarray) -> np.ndarray:
        """Occupancy probability (M,) of world-frame points (M, 3); 0 where the camera saw free space."""
        A, b = self.to_normalised()
        return self.decode((np.asarray(points_world, np.float64) @ A + b).astype(np.float32))

    def points_in_collision(self, points_world: np.ndarray, min_fraction: float = 0.02) -> tuple[bool, float]:
        """Whether (M, 3) surface points of another body (the moved target) collide: at least min_fraction
        of them reach the occupancy threshold (as PointCloudScene.points_in_collision: a crossing of two
        surfaces is a band of points, while a few points within the planes' 1.4 cm blur of an unseen
        support are not), or (observed_points) they cross observed points. Score: the occupancy the
        min_fraction-th most occupied point reaches (collides when >= threshold), or 1 for observed."""
        if len(points_world) == 0:
            return False, 0.0
        occupancy = self.occupancy(points_world)
        k = max(1, int(np.ceil(min_fraction * len(occupancy))))
        score = float(np.partition(occupancy, len(occupancy) - k)[len(occupancy) - k])
        hit = score >= self.checker.threshold
        if self.observed is not None:
            seen_hit, _ = self.observed.points_in_collision(points_world)
            hit, score = hit or seen_hit, 1.0 if seen_hit else score
        return hit, score

    def check(self, T_world_base: np.ndarray, gripper: GripperSpec, opening: np.ndarray | float) -> CollisionResult:
        """Collision of the gripper at poses T_world_base (K, 4, 4), fingers at `opening` (m, scalar or (K,)).

        Cheapest test first: poses with observed points inside the gripper collide (score 1) and skip the
        network; the others decode their query points in stages, fingertips first, each stage only for the poses
        still below the threshold (_max_occupancy). in_collision is exactly that of decoding every point; the score of a
        network collision is the largest occupancy found before the decision (>= threshold)."""
        T = np.asarray(T_world_base, dtype=np.float64).reshape(-1, 4, 4)
        openings = np.broadcast_to(np.asarray(opening, dtype=np.float64), (len(T),))
        score = np.zeros(len(T), dtype=np.float32)
        todo = np.arange(len(T))
        if self.observed is not None:  # what the camera saw is a fact: observed points inside the gripper collide
            seen = self.observed.check(T, gripper, openings).in_collision
            score[seen] = 1.0
            todo = np.flatnonzero(~seen)
        A, b = self.to_normalised()
        rotations = np.einsum("kji,jl->kil", T[todo, :3, :3], A).astype(np.float32)  # R_k^T A: base frame -> normalised
        offsets = (T[todo, :3, 3] @ A + b).astype(np.float32)
        q, side = tip_first_template(gripper, self.checker.spacing)
        half_shift = (0.5 * (openings[todo] - gripper.max_width)).astype(np.float32)
        chunk = max(1, DECODE_CHUNK_POINTS // max(1, len(q)))
        for start in range(0, len(todo), chunk):
            part = slice(start, start + chunk)
            score[todo[part]] = self._max_occupancy(q, side, half_shift[part], rotations[part], offsets[part])
        return CollisionResult(in_collision=score >= self.checker.threshold, score=score)

    def _max_occupancy(self, q: np.ndarray, side: np.ndarray, half_shift: np.ndarray, rotations: np.ndarray,
                       offsets: np.ndarray) -> np.ndarray:
        """(K,) largest occupancy over the query points q (Q, 3) float32, base frame, at max_width, with their sides (Q,)
        (tip_first_template: the fingertips first) at K poses: fingers moved by half_shift (K,) m along x, then
        rotations (K, 3, 3) and offsets (K, 3) map base frame -> normalised. In stages (checker.coarse_stages), each
        later stage only for the poses still below the threshold; fewer than checker.coarse_min_poses poses decode
        every point in one pass (one call costs less than several there)."""
        stages = self.checker.coarse_stages if len(rotations) >= self.checker.coarse_min_poses else ()
        bounds = [0, *[n for n in stages if 0 < n < len(q)], len(q)]
        out = np.zeros(len(rotations), dtype=np.float32)
        pending = np.arange(len(rotations))
        cull = self.free_space
        lo_px, pixel, depth = ((np.asarray(cull.lo, np.float64), float(cull.pixel), cull.depth) if cull is not None
                               else (np.zeros(2), 1.0, np.zeros((1, 1), np.float32)))
        centre = self.centre.astype(np.float32)
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            if not len(pending) or hi <= lo:
                continue
            part, part_side = q[lo:hi], side[lo:hi]
            queries = np.empty((len(pending) * len(part), 3), np.float32)
            owner = np.empty(len(queries), np.int64)
            n = _pose_queries(part, part_side, half_shift, rotations, offsets, pending, np.float32(self.half), centre,
                              cull is not None, lo_px, pixel, depth, np.float32(SEEN_THROUGH_MARGIN), queries, owner)
            occ = self.checker.decoder.occupancy(self.prepared, queries[:n]) if n else np.zeros(0, np.float32)
            _max_into(occ, owner[:n], out)
            pending = pending[out[pending] < self.checker.threshold]
        return out


@compiled
def _pose_queries(part, side, half_shift, rotations, offsets, pending, half, centre, cull, lo, pixel, depth, margin, queries,
                  owner):  # pragma: no cover - compiled
    """The normalised query points of every pending pose: part (P, 3) float32 base frame, side (P,), fingers moved by
    half_shift[k] * side along the base x, then rotations[k] (3, 3) and offsets[k] (3,): base -> normalised, as
    OccupancyScene.decode's input; with `cull`, the points the camera saw through are left out (DepthBuffer's test in
    its frame: normalised * half + centre). Writes them into queries (n, 3) and their pose's index into owner (n,);
    returns n."""
    n = 0
    for r in range(len(pending)):
        k = pending[r]
        R = rotations[k]
        for p in range(len(part)):
            shift = half_shift[k] * side[p]
            x0, x1, x2 = part[p, 0] + shift, part[p, 1], part[p, 2]
            u = x0 * R[0, 0] + x1 * R[1, 0] + x2 * R[2, 0] + offsets[k, 0]
            v = x0 * R[0, 1] + x1 * R[1, 1] + x2 * R[2, 1] + offsets[k, 1]
            w = x0 * R[0, 2] + x1 * R[1, 2] + x2 * R[2, 2] + offsets[k, 2]
            if cull and seen_through(u * half + centre[0], v * half + centre[1], w * half + centre[2], lo, pixel, depth, margin):
                continue  # free by observation
            queries[n, 0], queries[n, 1], queries[n, 2] = u, v, w
            owner[n] = k
            n += 1
    return n


@compiled
def _max_into(occupancy, owner, out):  # pragma: no cover - compiled
    """out[k] = max(out[k], the largest occupancy (n,) of the points that owner (n,) gives to pose k)."""
    for m in range(len(occupancy)):
        if occupancy[m] > out[owner[m]]:
            out[owner[m]] = occupancy[m]


@functools.lru_cache(maxsize=64)
def tip_first_template(gripper: GripperSpec, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """gripper_query_template's points (Q, 3) and sides (Q,), float32, in tip_first order (read-only: shared)."""
    q, side = gripper_query_template(gripper, spacing)
    order = tip_first(q)
    q, side = np.ascontiguousarray(q[order], np.float32), np.ascontiguousarray(side[order], np.float32)
    q.flags.writeable = side.flags.writeable = False
    return q, side


def tip_first(q: np.ndarray) -> np.ndarray:
    """(Q,) indices ordering query points q (Q, 3, base frame) farthest along the approach (+z) first, ties in template
    order: the fingertips, which meet the table and what the camera could not see first (on the bench scene's walks a
    colliding pose's first occupied point comes at a mean rank of 15-24 in this order, against 228-716 every fourth
    point first)."""
    return np.argsort(-q[:, 2], kind="stable")


@dataclass
class OccupancyCollisionChecker:
    """Convolutional occupancy network collision checker."""

    weights: pathlib.Path
    spacing: float = 0.015
    """Grid spacing of the gripper query points, m: about the 1.4 cm the network's planes resolve
    (extent / resolution), at least two points per box side (600 points for the Panda hand)."""
    threshold: float = -1.0
    """Decision threshold on occupancy; -1 takes the one stored with the weights."""
    coarse_min_poses: int = 8
    """Checks of at least this many poses decode their query points in stages (OccupancyScene._max_occupancy); smaller
    ones decode all at once."""
    coarse_stages: tuple[int, ...] = (32, 128)
    """The stages' ends: checks of coarse_min_poses poses or more decode the first 32 of each pose's points (tip_first:
    the fingertips first), then up to the 128th for the poses still free, then the rest."""
    input_points: int = 10_000
    """Points the encoder sees (a random subset of larger clouds, as in training); 0 keeps all."""
    cull_free_space: bool = True
    """Skip the decoder for query points the camera saw through (gacgn.core.pointcloud.DepthBuffer): they are free."""
    observed_points: bool = True
    """Also reject poses with observed points inside the gripper's boxes (the pointcloud checker's test):
    the network's 1.4 cm planes blur thin visible geometry that the points show exactly."""
    runtime: str = "auto"
    """Where the encoder (compiled for input_points points) and the decoder run (gacgn.nets.runtime.RUNTIMES): "eager" torch, "compiled" by AOTInductor
    (cached per weights, torch version and CPU), or "auto": compiled where a C++ compiler is found, else eager."""
    device: str = "cpu"
    """The torch device of the network ("cpu" or "cuda"; gacgn.nets.runtime.resolve_device): on a CUDA device it
    runs eager."""
    name: str = "occupancy"
    learned_occupancy: ClassVar[bool] = True
    """Its scenes decode a learned occupancy apart from the observed-point test, so a start scene can leave the target
    out of the first (OccupancyScene.with_observed; gacgn.planning.planner.PlanOptions.target_in_start)."""
    description: str = field(default="", init=False)
    """DESCRIPTION and where the decoder runs."""
    models: tuple[ModelInfo, ...] = field(default=())

    def __post_init__(self) -> None:
        self.weights = pathlib.Path(self.weights)
        self.model, stored = load_occupancy_network(self.weights, self.device)
        if self.threshold < 0:
            self.threshold = stored
        digest = sha256_of(self.weights)
        runtime = self.runtime if self.device == "cpu" else "eager"
        self.encoder = make_scene_encoder(self.model, self.input_points, runtime, digest)
        self.decoder = make_decoder(self.model, runtime, digest)
        self.description = (f"{DESCRIPTION} (encoder: {self.encoder.name}, decoder: {self.decoder.name} on "
                            f"{device_name(self.device)})")
        self.models = (ModelInfo(self.weights.stem, f"{self.weights.stem}@{digest[:12]}", digest),)

    def query_points_per_pose(self, gripper: GripperSpec) -> int:
        """Query points the network decodes at most per pose of this gripper (gripper_query_template)."""
        return len(gripper_query_template(gripper, self.spacing)[0])

    def check_cost(self, gripper: GripperSpec, poses: int, field: str = "gripper") -> None:
        """CostExceeded when one pose needs more than MAX_QUERY_POINTS_PER_POSE query points (`field`: the gripper is
        far larger than a hand at this spacing), or `poses` poses more than MAX_QUERY_POINTS_PER_CALL ("poses")."""
        q = self.query_points_per_pose(gripper)
        if q > MAX_QUERY_POINTS_PER_POSE:
            raise CostExceeded(field, f"this gripper needs {q} occupancy query points per pose at {self.spacing} m spacing, more "
                                      f"than the {MAX_QUERY_POINTS_PER_POSE} allowed (its boxes or body mesh are too large)",
                               "TOO_MANY_QUERY_POINTS")
        if poses * q > MAX_QUERY_POINTS_PER_CALL:
            raise CostExceeded("poses", f"{poses} poses x {q} query points is more than the {MAX_QUERY_POINTS_PER_CALL} allowed "
                                        "per call; send fewer poses per call", "TOO_MANY_QUERY_POINTS")

    def encode(self, points_world: np.ndarray, camera_position_world: np.ndarray) -> OccupancyScene | EmptyScene:
        """The encoded scene of an (M, 3) world-frame cloud; an EmptyScene (everything free) for M = 0."""
        if len(points_world) == 0:
            return EmptyScene()
        return OccupancyScene(self, points_world, camera_position_world)
