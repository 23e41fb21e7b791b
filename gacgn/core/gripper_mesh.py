"""Optional extra gripper geometry: a closed triangle mesh rigidly attached to the gripper base.

The finger and palm boxes of a GripperSpec cover a parallel-jaw gripper; a mesh adds what they do
not: the real palm shape, a wrist camera, a tool changer, cable guides. Both collision checkers test
it in addition to the boxes (gacgn.planning.collision: observed points inside it; gacgn.planning.occupancy: query
points filling it). Base frame and metres throughout, as in gacgn.core.grippers.

Inside tests use trimesh's ray-based `contains` (embree when embreex is installed), which needs a
watertight mesh: `BodyMesh.create` checks that and repairs only the face winding.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import trimesh

from gacgn.core.errors import CostExceeded, InvalidInput

MAX_FACES = 20_000
"""Most triangles a body mesh may have (the inside tests' cost grows with it)."""
MAX_EXTENT = 2.0
"""Largest |coordinate| (m) of a vertex in the base frame."""
MAX_VERTICES = 3 * MAX_FACES
"""Most vertices a body mesh may have (a closed mesh of MAX_FACES triangles needs about half as many)."""


@dataclass(frozen=True, eq=False)
class BodyMesh:
    """A watertight mesh in the gripper's base frame: vertices (V, 3) float64 m, faces (F, 3) int64,
    wound counter-clockwise seen from outside. Compared and hashed by identity (so a GripperSpec holding
    one can key caches)."""

    vertices: np.ndarray
    faces: np.ndarray

    @staticmethod
    def create(vertices: np.ndarray, faces: np.ndarray, field: str = "body_mesh") -> BodyMesh:
        """Validate and build; raises InvalidInput naming `field`.vertices / .triangles / `field`."""
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
            raise InvalidInput(f"{field}.vertices", f"need at least 4 vertices of 3 values, got shape {v.shape}", "BAD_SHAPE")
        if not np.isfinite(v).all():
            raise InvalidInput(f"{field}.vertices", "must be finite", "NON_FINITE")
        if len(v) > MAX_VERTICES:
            raise CostExceeded(f"{field}.vertices", f"{len(v)} vertices is more than the {MAX_VERTICES} allowed", "TOO_MANY_VERTICES")
        if np.abs(v).max() > MAX_EXTENT:
            raise InvalidInput(f"{field}.vertices", f"a vertex lies {np.abs(v).max():.3f} m from the base (> {MAX_EXTENT} m): metres?", "SIZE_TOO_LARGE")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 4:
            raise InvalidInput(f"{field}.triangles", f"need at least 4 triangles of 3 indices, got shape {f.shape}", "BAD_SHAPE")
        if len(f) > MAX_FACES:
            raise InvalidInput(f"{field}.triangles", f"{len(f)} triangles is more than the {MAX_FACES} allowed", "TOO_MANY_TRIANGLES")
        if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
            raise InvalidInput(f"{field}.triangles", f"indices must be integers in [0, {len(v)}), got [{f.min()}, {f.max()}]", "INDEX_OUT_OF_RANGE")
        mesh = trimesh.Trimesh(v, f.astype(np.int64), process=True)
        if not mesh.is_watertight:
            raise InvalidInput(field, "must be closed (watertight): an open mesh has no inside", "NOT_WATERTIGHT")
        trimesh.repair.fix_winding(mesh)
        if mesh.volume < 0:
            mesh.invert()
        if mesh.volume <= 0:
            raise InvalidInput(field, "encloses no volume", "NON_POSITIVE_SIZE")
        return BodyMesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64))

    @functools.cached_property
    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @functools.cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned [min, max] in the base frame, m."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def contains(self, points_base: np.ndarray) -> np.ndarray:
        """(M,) bool: which of points_base (M, 3, base frame) lie inside. Points outside the bounds skip the ray test."""
        p = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
        lo, hi = self.bounds
        inside = np.zeros(len(p), dtype=bool)
        near = np.flatnonzero(np.all((p > lo) & (p < hi), axis=1))
        if len(near):
            inside[near] = self.mesh.contains(p[near])
        return inside

    def query_points(self, spacing: float) -> np.ndarray:
        """(Q, 3) points filling the mesh about `spacing` (m) apart, base frame: a regular grid's points
        inside plus surface samples at one per spacing^2 of area (at least 8), deterministic."""
        lo, hi = self.bounds
        axes = [np.arange(a + 0.5 * spacing, b, spacing) for a, b in zip(lo, hi, strict=True)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) if all(len(a) for a in axes) else np.zeros((0, 3))
        interior = grid[self.contains(grid)] if len(grid) else grid
        count = max(8, int(np.ceil(self.mesh.area / spacing**2)))
        surface, _ = trimesh.sample.sample_surface(self.mesh, count, seed=0)
        return np.concatenate([interior, np.asarray(surface, dtype=np.float64)])
