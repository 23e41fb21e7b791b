"""Point-cloud utilities: input checks, normal estimation, sampling. Points are (N, 3), metres, any one frame."""

from __future__ import annotations

import fpsample
import numpy as np

from gacgn.core.errors import InvalidInput
from gacgn.core.jit import compiled
from gacgn.core.neighbours import kdtree


def check_points(points: np.ndarray, field: str = "points") -> np.ndarray:
    """Validate a non-empty, finite (N, 3) cloud; return it as float32."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidInput(field, f"must be (N, 3), got {points.shape}", "BAD_SHAPE")
    if len(points) == 0:
        raise InvalidInput(field, "is empty (N = 0)", "EMPTY_CLOUD")
    if points.dtype.kind != "f":
        raise InvalidInput(field, f"must be floating point, got {points.dtype}", "UNSUPPORTED_DTYPE")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        raise InvalidInput(field, f"has NaN or inf at point {int(np.flatnonzero(~finite)[0])}", "NON_FINITE")
    return points.astype(np.float32, copy=False)


def check_mask(mask: np.ndarray, num_points: int, field: str, require_any: bool = True) -> np.ndarray:
    """Validate a boolean (N,) mask over num_points points; return it as bool."""
    mask = np.asarray(mask)
    if mask.ndim != 1 or len(mask) != num_points:
        raise InvalidInput(field, f"must have shape ({num_points},) to match points, got {mask.shape}", "MASK_LENGTH_MISMATCH")
    mask = mask.astype(bool, copy=False)
    if require_any and not mask.any():
        raise InvalidInput(field, "selects no points", "EMPTY_MASK")
    return mask


def from_camera_side(points: np.ndarray, approaches: np.ndarray, camera_position: np.ndarray) -> np.ndarray:
    """(K,) in [0, 1]: how much grasps at points (K, 3) approaching along unit approaches (K, 3) come from the
    camera's side, clip(-a . v, 0, 1) with v the unit vector from the point to camera_position (3,) (one
    frame, metres): 1 down the line of sight, 0 across or from behind (the gripper then travels through
    space the camera did not see)."""
    to_camera = np.asarray(camera_position, dtype=np.float64)[None, :] - points
    to_camera /= np.maximum(np.linalg.norm(to_camera, axis=1, keepdims=True), 1e-9)
    return np.clip(-np.einsum("kj,kj->k", approaches, to_camera), 0.0, 1.0)


def estimate_normals(points: np.ndarray, viewpoint: np.ndarray, k: int = 16, at: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (N, 3) from PCA of each point's k nearest neighbours, flipped to face `viewpoint` (3,).

    Every observed point was seen from the viewpoint, so its outward normal points towards it.
    at: optional (M,) indices of the points whose normals are wanted (neighbours still come from all
    points): then (M, 3).
    """
    points = np.asarray(points, dtype=np.float64)
    query = points if at is None else points[np.asarray(at, dtype=np.int64)]
    n = len(points)
    if n < 3:
        normals = viewpoint[None, :] - query
        return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    k = min(k, n)
    _, idx = kdtree(points).query(query, k=k)
    neigh = points[idx]  # (M, k, 3)
    centred = neigh - neigh.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    flip = np.einsum("ni,ni->n", normals, viewpoint[None, :] - query) < 0
    normals[flip] *= -1.0
    return normals


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (D,): the smallest and largest coordinate of points (N, D), N >= 1, any frame and unit. The
    same values as points.min(axis=0) and .max(axis=0), one reduction per column: numpy's axis-0 reduction of a
    C-ordered (20,000, 3) array took 0.67 ms here, against 0.04 ms for the three columns."""
    points = np.asarray(points)
    return (np.array([points[:, i].min() for i in range(points.shape[1])]),
            np.array([points[:, i].max() for i in range(points.shape[1])]))


def farthest_point_indices(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """Indices (min(count, N),) of a farthest-point subset of (N, 3) points, deterministic for a seed."""
    n = len(points)
    if count >= n:
        return np.arange(n)
    start = int(np.random.default_rng(seed).integers(n))
    pts = np.ascontiguousarray(points, dtype=np.float32)
    return np.sort(fpsample.bucket_fps_kdline_sampling(pts, count, h=5 if n < 8000 else 7, start_idx=start)).astype(np.int64)


class FreeSpaceIndex:
    """What a single depth view says about space: a point is observed free when the camera saw past it.

    Built from a cloud (N, 3) and its viewpoint (3,), both in one frame. The camera rays are the unit
    directions to the observed points; a query point is free when the observed point on (nearly) its
    ray lies farther from the camera, or when that ray returned nothing. Rays match within
    `ray_tolerance` times the cloud's median angular point spacing.
    """

    def __init__(self, points: np.ndarray, viewpoint: np.ndarray, ray_tolerance: float = 1.5) -> None:
        self.viewpoint = np.asarray(viewpoint, dtype=np.float64)
        rel = np.asarray(points, dtype=np.float64) - self.viewpoint
        self.ranges = np.linalg.norm(rel, axis=1)
        self.tree = kdtree(rel / np.maximum(self.ranges[:, None], 1e-12))
        spacing, _ = self.tree.query(self.tree.data[: min(len(rel), 2000)], k=2)
        self.angular_tolerance = ray_tolerance * float(np.median(spacing[:, 1])) if len(rel) > 1 else 0.0

    def is_free(self, query: np.ndarray, margin: float = 0.003) -> np.ndarray:
        """(M,) bool: query points (M, 3) that the camera saw through (by more than margin metres)."""
        rel = np.asarray(query, dtype=np.float64) - self.viewpoint
        r = np.linalg.norm(rel, axis=1)
        dist, idx = self.tree.query(rel / np.maximum(r[:, None], 1e-12), k=1, distance_upper_bound=self.angular_tolerance)
        hit = np.isfinite(dist)
        free = np.ones(len(rel), dtype=bool)
        free[hit] = self.ranges[idx[hit]] > r[hit] + margin
        return free


SEEN_THROUGH_MARGIN = 0.01
"""m: DepthBuffer counts a query point as seen through when it lies this far in front of every observed surface near
its ray."""


class DepthBuffer:
    """A conservative z-buffer of one depth view, for culling query points the camera saw through.

    Built from a cloud (N, 3) and the camera's pose in the cloud's frame (`viewpoint` (3,) and a
    rotation R (3, 3) whose z column looks into the scene, e.g. viewing_frame): points are
    projected as (x/z, y/z) onto pixels of `pixel_factor` times the cloud's median angular spacing,
    each pixel keeps its nearest depth, pixels with no point are unknown, and a 3 x 3 minimum filter
    makes every pixel as near as its neighbours (a query is free only when all nearby rays passed it).
    Unlike FreeSpaceIndex, rays that returned nothing count as unknown, never free: the cloud may be
    cropped. Cost: O(N + M) numpy, a few ms for 200,000 queries.
    """

    def __init__(self, points: np.ndarray, viewpoint: np.ndarray, R: np.ndarray, pixel_factor: float = 2.0, max_side: int = 1024) -> None:
        from scipy.ndimage import minimum_filter

        self.viewpoint = np.asarray(viewpoint, dtype=np.float64)
        self.R = np.asarray(R, dtype=np.float64)
        rel = (np.asarray(points, dtype=np.float64) - self.viewpoint) @ self.R
        rel = rel[rel[:, 2] > 1e-6]
        uv = rel[:, :2] / rel[:, 2:3]
        if len(uv) < 2:
            self.lo, self.pixel, self.depth = np.zeros(2), 1.0, np.full((1, 1), -np.inf, dtype=np.float32)
            return
        sub = uv[:: max(1, len(uv) // 2000)]
        spacing = kdtree(sub).query(sub, k=2)[0][:, 1] * np.sqrt(len(sub) / len(uv))
        self.lo, top = bounds(uv)
        extent = top - self.lo
        self.pixel = max(pixel_factor * float(np.median(spacing)), float(extent.max()) / max_side, 1e-9)
        shape = tuple(int(s) for s in np.floor(extent / self.pixel).astype(int) + 1)
        ij = np.floor((uv - self.lo) / self.pixel).astype(np.int64)
        depth = np.full(shape, np.inf)
        np.minimum.at(depth, (ij[:, 0], ij[:, 1]), rel[:, 2])
        depth[np.isinf(depth)] = -np.inf  # unobserved pixels: nothing is known to be free there
        self.depth = minimum_filter(depth, size=3, mode="constant", cval=-np.inf).astype(np.float32)

    def is_free(self, query: np.ndarray, margin: float = SEEN_THROUGH_MARGIN) -> np.ndarray:
        """(M,) bool: query points (M, 3) at least `margin` metres in front of every observed surface near their ray."""
        return self.is_free_in_frame((np.asarray(query, dtype=np.float32) - self.viewpoint.astype(np.float32)) @ self.R.astype(np.float32), margin)

    def is_free_in_frame(self, rel: np.ndarray, margin: float = SEEN_THROUGH_MARGIN) -> np.ndarray:
        """is_free for points (M, 3) already in the buffer's frame: (query - viewpoint) @ R (float32 m).

        One compiled pass (the planner culls some 100,000 query points a call, where numpy's projection, bounds
        tests and gather took about 1 ms per 10,000), in the float32 arithmetic of the numpy expression it replaced:
        free where z > 1e-6, the pixel floor((x / z, y / z) - lo) / pixel lies in the buffer and z < depth - margin."""
        rel = np.ascontiguousarray(rel, dtype=np.float32).reshape(-1, 3)
        return _free_in_frame(rel, np.asarray(self.lo, dtype=np.float64), float(self.pixel), self.depth, np.float32(margin))


@compiled
def seen_through(x, y, z, lo, pixel, depth, margin):  # pragma: no cover (compiled)
    """Whether a point (x, y, z) float32 in a DepthBuffer's frame lies `margin` (float32 m) in front of the observed
    surface of its pixel: z > 1e-6, the pixel floor((x / z, y / z) - lo) / pixel lies in the buffer (depth, rows x cols)
    and z < depth - margin. Compiled code calls it per point (DepthBuffer.is_free_in_frame, and the occupancy check's
    stage pass, gacgn.planning.occupancy._pose_queries)."""
    if not z > np.float32(1e-6):
        return False
    i = np.floor((np.float64(x / z) - lo[0]) / pixel)
    j = np.floor((np.float64(y / z) - lo[1]) / pixel)
    if not (0 <= i < depth.shape[0] and 0 <= j < depth.shape[1]):
        return False
    return z < depth[int(i), int(j)] - margin


@compiled
def _free_in_frame(rel, lo, pixel, depth, margin):  # pragma: no cover (compiled)
    free = np.zeros(rel.shape[0], dtype=np.bool_)
    for m in range(rel.shape[0]):
        free[m] = seen_through(rel[m, 0], rel[m, 1], rel[m, 2], lo, pixel, depth, margin)
    return free


def viewing_frame(points_world: np.ndarray, camera_position: np.ndarray) -> np.ndarray:
    """R_world_view (3, 3): z from the camera towards the cloud's centroid, any roll."""
    z = points_world.mean(axis=0) - camera_position
    z /= max(np.linalg.norm(z), 1e-9)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])
