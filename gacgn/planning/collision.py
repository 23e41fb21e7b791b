"""Collision checking of gripper poses against a point cloud.

A collision checker encodes a scene once (`encode`) and then answers batches of
gripper base poses T_world_base (K, 4, 4) at a finger opening. The point-cloud
checker flags a pose when at least `min_points` observed points lie inside the
gripper's boxes (gacgn.core.grippers.GripperSpec.boxes); it cannot see occluded
geometry, which is what the learned occupancy checker adds.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gacgn.core.box_points import VoxelBuckets, count_in_boxes
from gacgn.core.grippers import GripperSpec
from gacgn.core.neighbours import NeighbourIndex, kdtree

BOX_SIDES = np.array([0.0, -1.0, 1.0])
"""How each box of GripperSpec.boxes (palm, left finger, right finger) moves along the base x axis
per metre of half-opening: at opening o a finger box is its box at max_width shifted by
side * (o - max_width) / 2."""


@dataclass(frozen=True)
class CollisionResult:
    """Per-pose results: in_collision (K,) bool, score (K,) float32 in [0, 1], higher = more colliding."""

    in_collision: np.ndarray
    score: np.ndarray


class SceneCollisionModel(Protocol):
    """A scene encoded by a collision checker."""

    def check(self, T_world_base: np.ndarray, gripper: GripperSpec, opening: np.ndarray | float) -> CollisionResult:
        """Check gripper base poses (K, 4, 4) at opening(s) in metres ((K,) or scalar)."""
        ...

    def points_in_collision(self, points_world: np.ndarray) -> tuple[bool, float]:
        """Whether (M, 3) points of another body (the moved target) collide with the scene, and a score."""
        ...


class CollisionChecker(Protocol):
    """Builds scene models from world-frame clouds."""

    name: str
    description: str

    def encode(self, points_world: np.ndarray, camera_position_world: np.ndarray) -> SceneCollisionModel:
        """Encode an (M, 3) world-frame cloud seen from camera_position_world (3,)."""
        ...

    def check_cost(self, gripper: GripperSpec, poses: int, field: str = "gripper") -> None:
        """Raise gacgn.core.errors.CostExceeded (naming `field`, or "poses") when checking `poses` poses of this
        gripper would exceed the checker's bounds; called before any work starts."""
        ...


class EmptyScene:
    """A scene with no points (the target was the whole cloud, or every point was ignored): nothing to hit, so every
    pose and every moved body is free, score 0. What every checker answers for it (the occupancy network cannot
    encode an empty cloud; the point-cloud test finds no point inside)."""

    def check(self, T_world_base: np.ndarray, gripper: GripperSpec, opening: np.ndarray | float) -> CollisionResult:
        K = len(np.asarray(T_world_base).reshape(-1, 4, 4))
        return CollisionResult(in_collision=np.zeros(K, dtype=bool), score=np.zeros(K, dtype=np.float32))

    def points_in_collision(self, points_world: np.ndarray) -> tuple[bool, float]:
        return False, 0.0


class PointCloudScene:
    """Observed points bucketed by voxel (gacgn.core.box_points), tested against the gripper's boxes; a KD-tree over them on first use."""

    def __init__(self, points_world: np.ndarray, min_points: int, score_points: int) -> None:
        self.points = np.asarray(points_world, dtype=np.float64)
        self.buckets = VoxelBuckets.create(self.points)
        self.min_points = min_points
        self.score_points = score_points

    def count_inside(
        self, T_world_base: np.ndarray, gripper: GripperSpec, opening: np.ndarray | float, stop_at: int = 0
    ) -> np.ndarray:
        """Number of points inside the gripper (its boxes and body mesh) at each pose T_world_base (K, 4, 4), fingers
        at opening (m, scalar or (K,)): (K,) int64. With stop_at > 0, poses stop being counted once they reach
        stop_at (their count is then a lower bound >= stop_at): enough to decide a collision, and most candidates
        in clutter collide early.

        The boxes are counted by gacgn.core.box_points.count_in_boxes over the cloud bucketed by voxel (a
        compiled loop over the voxels of each box's bounding box, the palm first: what candidates in clutter hit
        most), every pose in one pass whatever its opening (a finger box is its box at max_width moved along x,
        BOX_SIDES). The body mesh, if any, then counts the points inside it and inside no box, for the poses not yet
        decided (a ball query around the mesh's bounds)."""
        T = np.asarray(T_world_base, dtype=np.float64).reshape(-1, 4, 4)
        K = len(T)
        openings = np.broadcast_to(np.asarray(opening, dtype=np.float64), (K,))
        if not len(self.points) or K == 0:
            return np.zeros(K, dtype=np.int64)
        boxes = gripper.boxes(gripper.max_width)
        half_shift = 0.5 * (openings - gripper.max_width)  # (K,) m
        counts = count_in_boxes(self.buckets, T, boxes, half_shift[:, None] * BOX_SIDES[None, :], stop_at)
        active = np.flatnonzero(counts < stop_at) if stop_at > 0 else np.arange(K)
        if gripper.body_mesh is not None and len(active):
            mesh_lo, mesh_hi = gripper.body_mesh.bounds
            centre = np.broadcast_to(0.5 * (mesh_lo + mesh_hi), (len(active), 3))
            pose_idx, local = self._near(T[active], centre, float(np.linalg.norm(0.5 * (mesh_hi - mesh_lo))))
            keep = np.ones(len(local), dtype=bool)
            for b, (lo, hi) in enumerate(boxes):
                shifted = local.copy()
                shifted[:, 0] -= BOX_SIDES[b] * half_shift[active][pose_idx]
                keep &= ~np.all((shifted > lo) & (shifted < hi), axis=1)
            keep[keep] = gripper.body_mesh.contains(local[keep])
            counts[active] += np.bincount(pose_idx[keep], minlength=len(active))
        return counts

    @functools.cached_property
    def tree(self) -> NeighbourIndex:
        """A KD-tree over the points, built on first use (the moved target's test and a body mesh's points need it; the
        boxes do not)."""
        return kdtree(self.points)

    def _near(self, T: np.ndarray, centre_base: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Observed points within radius (m) of each pose's centre_base (K, 3), base frame, at poses
        T (K, 4, 4): (P,) the pose index of each hit and (P, 3) the point in that pose's base frame."""
        centres = np.einsum("kij,kj->ki", T[:, :3, :3], centre_base) + T[:, :3, 3]
        pose_idx, point_idx = self._in_balls(centres, radius)
        local = np.einsum("pji,pj->pi", T[pose_idx, :3, :3], self.points[point_idx] - T[pose_idx, :3, 3])
        return pose_idx, local

    def _in_balls(self, centres: np.ndarray, radius: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The observed points within radius (m; scalar or (M,)) of each of M world-frame centres (M, 3): (P,) the
        centre of each hit and (P,) the point's index, one single-threaded query (the queries are small)."""
        balls = self.tree.query_ball_point(centres, radius, return_sorted=False)
        lengths = np.fromiter((len(b) for b in balls), dtype=np.int64, count=len(balls))
        if lengths.sum() == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return np.repeat(np.arange(len(balls)), lengths), np.concatenate([np.asarray(b, dtype=np.int64) for b in balls if len(b)])

    def points_in_collision(
        self, points_world: np.ndarray, clearance: float = 0.004, min_fraction: float = 0.02
    ) -> tuple[bool, float]:
        """A body's surface points (M, 3) collide when at least min_fraction of them lie within clearance
        of an observed point: a few stragglers near a support surface are sensor noise, a crossing of two
        surfaces is a band of points. Score: that fraction / (2 min_fraction), capped at 1."""
        if not len(self.points) or len(points_world) == 0:
            return False, 0.0
        dist, _ = self.tree.query(np.asarray(points_world, dtype=np.float64), k=1, distance_upper_bound=clearance)
        fraction = float(np.isfinite(dist).mean())
        return fraction >= min_fraction, float(min(1.0, fraction / (2 * min_fraction)))

    def check(self, T_world_base: np.ndarray, gripper: GripperSpec, opening: np.ndarray | float) -> CollisionResult:
        counts = self.count_inside(T_world_base, gripper, opening, stop_at=max(self.min_points, self.score_points))
        score = np.minimum(1.0, counts / float(self.score_points)).astype(np.float32)
        return CollisionResult(in_collision=counts >= self.min_points, score=score)


@dataclass(frozen=True)
class PointCloudCollisionChecker:
    """Gripper boxes against the observed points.

    min_points: points inside the gripper that make a collision (1: any observed point).
    score_points: the score is min(1, points inside / score_points).
    """

    min_points: int = 1
    score_points: int = 10
    name: str = "pointcloud"
    description: str = "observed points inside the gripper's finger and palm boxes (cannot see occluded geometry)"

    def encode(self, points_world: np.ndarray, camera_position_world: np.ndarray) -> PointCloudScene:
        return PointCloudScene(points_world, self.min_points, self.score_points)

    def check_cost(self, gripper: GripperSpec, poses: int, field: str = "gripper") -> None:
        """No bound beyond the server's pose limit: a box's queries are at most MAX_CELLS_PER_BOX whatever its shape."""
