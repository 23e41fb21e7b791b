"""Points inside oriented boxes: a cloud bucketed on a voxel grid, and a compiled count over it.

What the observed-point collision test asks (gacgn.planning.collision.PointCloudScene.count_inside): for each of K
poses T (K, 4, 4), how many points of one cloud (N, 3) lie strictly inside a few boxes (B, 2, 3) given in the pose's
frame, stopping once a count decides the pose. Frames: the cloud and the poses share one frame (the world for the
planner), the boxes are in each pose's frame, all in metres.

`VoxelBuckets.create` sorts the cloud by voxel once (a dense grid of start offsets over the cloud's bounds, its
voxels enlarged for a cloud so large that the grid would pass MAX_VOXELS); `count_in_boxes` then visits, per pose
and box, the voxels of the box's world-frame bounding box, skips the empty ones and those whose ball misses the box,
and tests the points of the rest in the box's frame, the pose left as soon as its count reaches `stop_at`.

Why written here: the spatial indexes the project uses answer balls and k nearest neighbours (scipy's cKDTree,
pykdtree), and Open3D's oriented-box crop tests every point for one box per call; none answers many oriented boxes
with an early stop. The tree version before this one (each box split into cells, the k nearest points of each cell's
centre, octants where they did not decide) spent about 28 ms of a Panda pick-and-place request in its vectorised
numpy steps; this loop, compiled by numba, answers the same 1,582 poses in 1-3 ms (the request's 13 calls
captured and replayed through both in one process, with the same answers). The loop releases the interpreter lock, so a call's lanes
(gacgn.planning.lanes) run it side by side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gacgn.core.jit import compiled
from gacgn.core.pointcloud import bounds

VOXEL = 0.015
"""Voxel side, m: about a finger's width, so a thin finger's bounding box visits few voxels and a voxel of a dense
cloud holds few points (1 to 2 cm answer the bench scene's walks in 1-3 ms)."""
MAX_VOXELS = 1 << 20
"""Most voxels of one grid (8 MiB of int64 offsets): a cloud spanning more than 1 M voxels of VOXEL gets larger ones."""
_MARGIN = 1e-9
"""m: the bounding boxes and voxel balls are widened by this much, so that rounding cannot drop a point inside."""


@dataclass(frozen=True)
class VoxelBuckets:
    """A cloud sorted by voxel: the points of voxel (i, j, k) are points[starts[v]:starts[v + 1]], v = (i * dims[1] + j)
    * dims[2] + k, the voxel spanning origin + voxel * [(i, j, k), (i, j, k) + 1).

    origin (3,) m, the grid's lower corner in the cloud's frame; voxel, m; dims (3,) int64; starts (prod(dims) + 1,)
    int64; points (N, 3) float64 in the cloud's frame."""

    origin: np.ndarray
    voxel: float
    dims: np.ndarray
    starts: np.ndarray
    points: np.ndarray

    @classmethod
    def create(cls, points: np.ndarray, voxel: float = VOXEL, max_voxels: int = MAX_VOXELS) -> VoxelBuckets:
        """Bucket finite points (N, 3) (any frame, m) on a grid of `voxel` m over their bounds (larger voxels where
        that grid would have more than max_voxels)."""
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(points):
            return cls(np.zeros(3), float(voxel), np.ones(3, dtype=np.int64), np.zeros(2, dtype=np.int64), points)
        lo, hi = bounds(points)
        span = hi - lo
        voxel = max(float(voxel), float(np.prod(np.maximum(span, voxel)) / max_voxels) ** (1.0 / 3.0))
        dims = np.floor(span / voxel).astype(np.int64) + 1
        while int(np.prod(dims)) > max_voxels:  # the cube root's rounding, or a flat cloud's floor + 1
            voxel *= 1.05
            dims = np.floor(span / voxel).astype(np.int64) + 1
        ijk = np.minimum(np.floor((points - lo) / voxel).astype(np.int64), dims - 1)
        linear = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        order = np.argsort(linear, kind="stable")
        starts = np.zeros(int(np.prod(dims)) + 1, dtype=np.int64)
        np.cumsum(np.bincount(linear, minlength=int(np.prod(dims))), out=starts[1:])
        return cls(lo, float(voxel), dims, starts, np.ascontiguousarray(points[order]))


def count_in_boxes(buckets: VoxelBuckets, T: np.ndarray, boxes: np.ndarray, shifts: np.ndarray, stop_at: int = 0) -> np.ndarray:
    """Points of `buckets` strictly inside the open boxes (B, 2, 3) = [min, max] x xyz (m, each pose's frame) at poses
    T (K, 4, 4) (pose frame -> the cloud's frame), box b of pose k moved by shifts (K, B) m along the pose's x axis
    (a finger at its opening): (K,) int64, a point inside several boxes counted once per box. With stop_at > 0 a pose
    stops being counted when its count reaches stop_at (the count is then min(true count, stop_at))."""
    T = np.ascontiguousarray(T, dtype=np.float64).reshape(-1, 4, 4)
    boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 2, 3)
    shifts = np.ascontiguousarray(np.broadcast_to(shifts, (len(T), len(boxes))), dtype=np.float64)
    if not len(buckets.points) or not len(T):
        return np.zeros(len(T), dtype=np.int64)
    return _count(T, boxes, shifts, int(stop_at), buckets.origin, buckets.voxel, buckets.dims, buckets.starts, buckets.points)


@compiled
def _count(T, boxes, shifts, stop_at, origin, voxel, dims, starts, points):  # pragma: no cover (compiled)
    K, B = T.shape[0], boxes.shape[0]
    counts = np.zeros(K, dtype=np.int64)
    reach = 0.5 * voxel * np.sqrt(3.0) + _MARGIN  # a voxel's half diagonal: its points lie within it of its centre
    limit = stop_at if stop_at > 0 else -1  # a count never reaches -1: no stop
    first = np.empty(3, dtype=np.int64)
    last = np.empty(3, dtype=np.int64)
    for k in range(K):
        R = T[k, :3, :3]
        t = T[k, :3, 3]
        n = 0
        for b in range(B):
            s = shifts[k, b]
            lo0, lo1, lo2 = boxes[b, 0, 0], boxes[b, 0, 1], boxes[b, 0, 2]
            hi0, hi1, hi2 = boxes[b, 1, 0], boxes[b, 1, 1], boxes[b, 1, 2]
            c0, c1, c2 = 0.5 * (lo0 + hi0) + s, 0.5 * (lo1 + hi1), 0.5 * (lo2 + hi2)
            h0, h1, h2 = 0.5 * (hi0 - lo0), 0.5 * (hi1 - lo1), 0.5 * (hi2 - lo2)
            outside = False
            for i in range(3):  # the voxels of the box's bounding box in the cloud's frame
                centre = R[i, 0] * c0 + R[i, 1] * c1 + R[i, 2] * c2 + t[i] - origin[i]
                half = abs(R[i, 0]) * h0 + abs(R[i, 1]) * h1 + abs(R[i, 2]) * h2 + _MARGIN
                first[i] = max(0, int(np.floor((centre - half) / voxel)))
                last[i] = min(dims[i] - 1, int(np.floor((centre + half) / voxel)))
                outside = outside or first[i] > last[i]
            if outside:
                continue
            for ix in range(first[0], last[0] + 1):
                for iy in range(first[1], last[1] + 1):
                    row = (ix * dims[1] + iy) * dims[2]
                    for iz in range(first[2], last[2] + 1):
                        begin, end = starts[row + iz], starts[row + iz + 1]
                        if begin == end:
                            continue
                        d0 = origin[0] + (ix + 0.5) * voxel - t[0]
                        d1 = origin[1] + (iy + 0.5) * voxel - t[1]
                        d2 = origin[2] + (iz + 0.5) * voxel - t[2]
                        l0 = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2 - s
                        l1 = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
                        l2 = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
                        if (l0 < lo0 - reach or l0 > hi0 + reach or l1 < lo1 - reach or l1 > hi1 + reach
                                or l2 < lo2 - reach or l2 > hi2 + reach):
                            continue  # the voxel's ball misses the box
                        for p in range(begin, end):
                            d0 = points[p, 0] - t[0]
                            d1 = points[p, 1] - t[1]
                            d2 = points[p, 2] - t[2]
                            l0 = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2 - s
                            if l0 <= lo0 or l0 >= hi0:
                                continue
                            l1 = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
                            if l1 <= lo1 or l1 >= hi1:
                                continue
                            l2 = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
                            if lo2 < l2 < hi2:
                                n += 1
                                if n == limit:
                                    break
                        if n == limit:
                            break
                    if n == limit:
                        break
                if n == limit:
                    break
            if n == limit:
                break
        counts[k] = n
    return counts
