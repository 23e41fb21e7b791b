"""Collision checking of gripper poses against a point cloud.

A collision checker encodes a scene once (`encode`) and then answers batches of
gripper base poses T_world_base (K, 4, 4) at a finger opening. The point-cloud
checker flags a pose when at least `min_points` observed points lie inside the
gripper's boxes (gacgn.core.grippers.GripperSpec.boxes); it cannot see occluded
geometry, which is what the learned occupancy checker adds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gacgn.core.grippers import GripperSpec
from gacgn.core.pointcloud import kdtree

MAX_CELLS_PER_BOX = 64
"""Most cells box_cells splits one box into: a box far thinner than it is long (a 1 um finger) gets longer cells
instead of millions of queries (the count stays exact, each query lists more points)."""


def box_cells(boxes: np.ndarray, max_aspect: float = 2.5) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Split boxes (B, 2, 3) = [min, max] x xyz (m) into a grid of cells at most max_aspect times the
    box's shortest side long (longer where that would make more than MAX_CELLS_PER_BOX cells): (box index,
    box min, box max, cell min, cell max) per cell, each (3,). The cells tile their box, so half-open cells
    [min, max) give each point of the box to exactly one cell."""
    out = []
    for b, (lo, hi) in enumerate(np.asarray(boxes, dtype=np.float64)):
        size = hi - lo
        aspect = max_aspect
        while True:
            n = np.maximum(1, np.ceil(size / (aspect * max(float(size.min()), 1e-6)) - 1e-9)).astype(int)
            if int(np.prod(n)) <= MAX_CELLS_PER_BOX:
                break
            aspect *= 2.0
        step = size / n
        for ijk in np.ndindex(*n):
            index = np.asarray(ijk)
            cell_lo = lo + index * step
            cell_hi = np.where(index == n - 1, hi, cell_lo + step)
            out.append((b, lo, hi, cell_lo, cell_hi))
    return out


def _in_box_and_cell(local: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell_lo: np.ndarray, cell_hi: np.ndarray) -> np.ndarray:
    """(P,) bool: which points (P, 3) lie inside the open box (lo, hi) and the half-open cell [cell_lo, cell_hi)."""
    return np.all((local > lo) & (local < hi) & (local >= cell_lo) & (local < cell_hi), axis=1)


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
    """Observed points in a KD-tree, tested against the gripper's boxes."""

    def __init__(self, points_world: np.ndarray, min_points: int, score_points: int) -> None:
        self.points = np.asarray(points_world, dtype=np.float64)
        self.tree = kdtree(self.points) if len(self.points) else None
        self.min_points = min_points
        self.score_points = score_points

    def count_inside(
        self, T_world_base: np.ndarray, gripper: GripperSpec, opening: np.ndarray | float, stop_at: int = 0
    ) -> np.ndarray:
        """Number of points inside the gripper (its boxes and body mesh) at each pose, (K,) int64; with
        stop_at > 0, poses stop being counted once they reach stop_at (their count is then a lower bound
        >= stop_at): enough to decide a collision, and most candidates in clutter collide early.

        Candidates come from single-threaded ball queries around the cells of each box (cells at most
        2.5 times the box's shortest side, gacgn.planning.collision.box_cells), not around the whole gripper:
        the palm's slab and the thin fingers fill little of their common bounding sphere (4-10x fewer
        candidate points; threads cost more than they save on queries this small). Every pose is
        handled in the same queries whatever its opening: a finger cell is the cell at max_width
        shifted along x (BOX_SIDES). Each point is counted once: a cell keeps only the points in its
        own half-open cell, the body mesh only those inside no box. Cells are visited from the palm
        out to the fingertips (the palm, the largest box, is what candidates in clutter hit most:
        every colliding learned candidate of the bench scene), so that stop_at drops poses early; with
        stop_at=1 each whole box needs only to know whether it holds a point (PointCloudScene._any_in_cell:
        mostly one query of a few nearest neighbours per pose and box, a fraction of listing the points)."""
        T = np.asarray(T_world_base, dtype=np.float64).reshape(-1, 4, 4)
        K = len(T)
        openings = np.broadcast_to(np.asarray(opening, dtype=np.float64), (K,))
        counts = np.zeros(K, dtype=np.int64)
        if self.tree is None or K == 0:
            return counts
        boxes = gripper.boxes(gripper.max_width)
        half_shift = 0.5 * (openings - gripper.max_width)  # (K,) m
        active = np.arange(K)
        # Counting lists the points near each cell: small cells keep those lists short. The existence test
        # (stop_at=1) decides most poses with one query per box and splits the rest itself.
        cells = box_cells(boxes, max_aspect=np.inf) if stop_at == 1 else box_cells(boxes)
        for b, lo, hi, cell_lo, cell_hi in sorted(cells, key=lambda cell: cell[4][2]):
            if stop_at > 0:
                active = active[counts[active] < stop_at]
                if not len(active):
                    return counts
            offset = np.zeros((len(active), 3))
            offset[:, 0] = BOX_SIDES[b] * half_shift[active]
            if stop_at == 1:
                counts[active] += self._any_in_cell(T[active], offset, lo, hi, cell_lo, cell_hi)
                continue
            centres = 0.5 * (cell_lo + cell_hi) + offset
            pose_idx, local = self._near(T[active], centres, float(np.linalg.norm(0.5 * (cell_hi - cell_lo))))
            local -= offset[pose_idx]
            counts[active] += np.bincount(pose_idx[_in_box_and_cell(local, lo, hi, cell_lo, cell_hi)], minlength=len(active))
        if stop_at > 0:
            active = active[counts[active] < stop_at]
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

    def _any_in_cell(
        self, T: np.ndarray, offset: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell_lo: np.ndarray, cell_hi: np.ndarray,
        splits: int = 1, k: int = 6,
    ) -> np.ndarray:
        """(K,) bool: whether any observed point lies in box (lo, hi) and half-open cell [cell_lo, cell_hi)
        (all (3,), base frame) at poses T (K, 4, 4), each moved by offset (K, 3) in its base frame.

        Exact, and cheaper than listing the points near each pose: one query for the k points nearest
        the cell's centre within its circumscribed ball decides most poses (one of them inside the cell:
        a hit; fewer than k in the ball: those are all there are, and none is inside). The undecided
        poses split the cell in two along its longest side, `splits` times, and then list the points
        in the cell's ball."""
        out = np.zeros(len(T), dtype=bool)
        if not len(T):
            return out
        half = 0.5 * (cell_hi - cell_lo)
        radius = float(np.linalg.norm(half))
        centre_base = 0.5 * (cell_lo + cell_hi) + offset
        centres = np.einsum("kij,kj->ki", T[:, :3, :3], centre_base) + T[:, :3, 3]
        dist, index = self.tree.query(centres, k=k, distance_upper_bound=radius)
        found = np.isfinite(np.reshape(dist, (len(T), k)))
        pose_idx, slot = np.nonzero(found)
        points = self.points[np.reshape(index, (len(T), k))[pose_idx, slot]]
        local = np.einsum("pji,pj->pi", T[pose_idx, :3, :3], points - T[pose_idx, :3, 3]) - offset[pose_idx]
        out[pose_idx[_in_box_and_cell(local, lo, hi, cell_lo, cell_hi)]] = True
        todo = np.flatnonzero(~out & found[:, -1])
        if not len(todo):
            return out
        if splits > 0:
            axis = int(np.argmax(half))
            middle = cell_lo[axis] + half[axis]
            lower_hi, upper_lo = cell_hi.copy(), cell_lo.copy()
            lower_hi[axis] = upper_lo[axis] = middle
            hit = self._any_in_cell(T[todo], offset[todo], lo, hi, cell_lo, lower_hi, splits - 1, k)
            rest = todo[~hit]
            out[todo[hit]] = True
            out[rest] = self._any_in_cell(T[rest], offset[rest], lo, hi, upper_lo, cell_hi, splits - 1, k)
            return out
        pose_idx, local = self._near(T[todo], centre_base[todo], radius)
        local -= offset[todo][pose_idx]
        out[todo[np.unique(pose_idx[_in_box_and_cell(local, lo, hi, cell_lo, cell_hi)])]] = True
        return out

    def _near(self, T: np.ndarray, centre_base: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Observed points within radius (m) of each pose's centre_base (K, 3), base frame, at poses
        T (K, 4, 4): (P,) the pose index of each hit and (P, 3) the point in that pose's base frame."""
        centres = np.einsum("kij,kj->ki", T[:, :3, :3], centre_base) + T[:, :3, 3]
        neighbours = self.tree.query_ball_point(centres, radius, return_sorted=False)  # one thread: small queries
        lengths = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(T))
        if lengths.sum() == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        pose_idx = np.repeat(np.arange(len(T)), lengths)
        point_idx = np.concatenate([np.asarray(n, dtype=np.int64) for n in neighbours if len(n)])
        local = np.einsum("pji,pj->pi", T[pose_idx, :3, :3], self.points[point_idx] - T[pose_idx, :3, 3])
        return pose_idx, local

    def points_in_collision(
        self, points_world: np.ndarray, clearance: float = 0.004, min_fraction: float = 0.02
    ) -> tuple[bool, float]:
        """A body's surface points (M, 3) collide when at least min_fraction of them lie within clearance
        of an observed point: a few stragglers near a support surface are sensor noise, a crossing of two
        surfaces is a band of points. Score: that fraction / (2 min_fraction), capped at 1."""
        if self.tree is None or len(points_world) == 0:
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
