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

from gacgn.core.grippers import GripperSpec
from gacgn.core.neighbours import kdtree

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


OCTANTS = np.array(list(np.ndindex(2, 2, 2)), dtype=bool)
"""(8, 3): which half of each axis each octant of a cell takes (True: the upper one)."""


@dataclass(frozen=True)
class TiledCells:
    """box_cells of one set of boxes as arrays: box (C,) the box of each cell, lo / hi (C, 3) the cell (base frame, m)."""

    box: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def _tiled_cells(boxes: np.ndarray) -> TiledCells:
    """box_cells(boxes) as TiledCells, computed once per set of boxes (B, 2, 3)."""
    boxes = np.ascontiguousarray(boxes, dtype=np.float64)
    return _tiled_cells_cached(boxes.tobytes(), boxes.shape)


@functools.lru_cache(maxsize=64)
def _tiled_cells_cached(data: bytes, shape: tuple[int, ...]) -> TiledCells:
    boxes = np.frombuffer(data, dtype=np.float64).reshape(shape)
    cells = box_cells(boxes)
    return TiledCells(np.array([c[0] for c in cells]), np.array([c[3] for c in cells]), np.array([c[4] for c in cells]))


def _in_box_and_cell(local: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell_lo: np.ndarray, cell_hi: np.ndarray) -> np.ndarray:
    """(P,) bool: which points (P, 3) lie inside the open box (lo, hi) and the half-open cell [cell_lo, cell_hi)
    (each (3,), or (P, 3) per point)."""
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
        stop_at=1 each box needs only to know whether it holds a point (PointCloudScene._any_in_boxes: a query
        of a few nearest neighbours per cell, octants where that does not decide, a fraction of listing the
        points; about 1.3x faster than one query per whole box split in halves, on the bench scene's walks)."""
        T = np.asarray(T_world_base, dtype=np.float64).reshape(-1, 4, 4)
        K = len(T)
        openings = np.broadcast_to(np.asarray(opening, dtype=np.float64), (K,))
        counts = np.zeros(K, dtype=np.int64)
        if self.tree is None or K == 0:
            return counts
        boxes = gripper.boxes(gripper.max_width)
        half_shift = 0.5 * (openings - gripper.max_width)  # (K,) m
        active = np.arange(K)
        # Counting lists the points near each cell: small cells keep those lists short.
        cells = []
        if stop_at == 1:
            counts += self._any_in_boxes(T, half_shift, boxes)
        else:
            cells = box_cells(boxes)
        for b, lo, hi, cell_lo, cell_hi in sorted(cells, key=lambda cell: cell[4][2]):
            if stop_at > 0:
                active = active[counts[active] < stop_at]
                if not len(active):
                    return counts
            offset = np.zeros((len(active), 3))
            offset[:, 0] = BOX_SIDES[b] * half_shift[active]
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

    def _any_in_boxes(self, T: np.ndarray, half_shift: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """(K,) bool: whether any observed point lies inside the open boxes (B, 2, 3) (base frame, at max_width; finger
        boxes moved along x by BOX_SIDES * half_shift (K,) m) at poses T (K, 4, 4).

        Box by box in their order (the palm first: what candidates in clutter hit most), each for the poses no
        box before it has decided, all of a box's cells (box_cells) at once (PointCloudScene._any_in_cells)."""
        cells = _tiled_cells(boxes)
        hit = np.zeros(len(T), dtype=bool)
        for b in range(len(boxes)):
            todo = np.flatnonzero(~hit)
            ids = np.flatnonzero(cells.box == b)
            if not len(todo):
                break
            pose, cell = np.repeat(todo, len(ids)), np.tile(ids, len(todo))
            hit[self._any_in_cells(T, pose, cells.lo[cell], cells.hi[cell], boxes[b], BOX_SIDES[b] * half_shift[pose])] = True
        return hit

    def _any_in_cells(self, T: np.ndarray, pose: np.ndarray, cell_lo: np.ndarray, cell_hi: np.ndarray, box: np.ndarray,
                      shift: np.ndarray, k: int = 8, levels: int = 3) -> np.ndarray:
        """The poses (indices into T (K, 4, 4)) with an observed point inside the open box (2, 3) and one of the
        half-open cells [cell_lo, cell_hi) (P, 3) of it, base frame, of the pairs (pose (P,), cell), each moved by
        shift (P,) m along the base x axis.

        Exact, in a few vectorised queries: each cell asks the tree for its k points nearest the cell's centre
        within its circumscribed ball; a point inside decides a hit, fewer than k in the ball decide the cell
        empty. The cells left undecided (of poses not yet hit) split into their eight octants (tighter balls),
        `levels` times, and then list the points in their balls."""
        found = np.zeros(len(T), dtype=bool)
        for level in range(levels + 1):
            if not len(pose):
                break
            half = 0.5 * (cell_hi - cell_lo)
            centre = cell_lo + half
            centre[:, 0] += shift
            radius = np.linalg.norm(half, axis=1) * (1.0 + 1e-9) + 1e-12  # a point on the sphere (a cell's corner) rounds in
            R, t = T[pose, :3, :3], T[pose, :3, 3]
            world = np.einsum("pij,pj->pi", R, centre) + t
            if level < levels:
                dist, index = self.tree.query(world, k=k, distance_upper_bound=float(radius.max()))
                within = dist <= radius[:, None]
                pair, slot = np.nonzero(within)
                point = self.points[index[pair, slot]]
            else:
                pair, index = self._in_balls(world, radius)
                point = self.points[index]
            local = np.einsum("pji,pj->pi", R[pair], point - t[pair])
            local[:, 0] -= shift[pair]
            inside = _in_box_and_cell(local, box[0], box[1], cell_lo[pair], cell_hi[pair])
            found[pose[pair[inside]]] = True
            if level == levels:
                break
            pair_hit = np.zeros(len(pose), dtype=bool)
            pair_hit[pair[inside]] = True
            todo = np.flatnonzero(~pair_hit & within[:, -1] & ~found[pose])
            # The octants of each undecided cell: lower halves end where upper halves start, the upper ones at
            # the cell's own end, so they tile it exactly as half-open cells.
            mid = (cell_lo[todo] + half[todo])[:, None]
            cell_lo = np.where(OCTANTS, mid, cell_lo[todo][:, None]).reshape(-1, 3)
            cell_hi = np.where(OCTANTS, cell_hi[todo][:, None], mid).reshape(-1, 3)
            pose, shift = np.repeat(pose[todo], 8), np.repeat(shift[todo], 8)
        return np.flatnonzero(found)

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
