"""Synthetic single-view scenes of boxes and cylinders on a table plane, for tests and benchmarks.

World frame: z up, the table top is the plane z = 0. The camera looks at a point
on the table from `camera_position`; its optical frame has x right, y down, z forward.
Points are the first ray hits of a pinhole camera (trimesh + embreex), so only
surfaces seen from the camera appear, as in a real depth image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

TABLE_LABEL = 0
"""Label of table points; object i (0-based) has label i + 1."""


@dataclass(frozen=True)
class SyntheticScene:
    """points_world: (N, 3) float32, metres. labels: (N,) int32 (0 = table, i + 1 = object i).
    T_world_camera: (4, 4) camera pose. meshes: the objects' world-frame meshes, in label order."""

    points_world: np.ndarray
    labels: np.ndarray
    T_world_camera: np.ndarray
    meshes: tuple[trimesh.Trimesh, ...]

    def mask(self, object_index: int) -> np.ndarray:
        """(N,) bool mask of object `object_index` (0-based)."""
        return self.labels == object_index + 1

    @property
    def points_camera(self) -> np.ndarray:
        """(N, 3) float32 points in the camera optical frame."""
        T_camera_world = np.linalg.inv(self.T_world_camera)
        return (self.points_world @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]).astype(np.float32)


def look_at(camera_position: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_world_camera (4, 4) of an optical frame (x right, y down, z forward) at camera_position looking at target."""
    z = np.asarray(target, float) - np.asarray(camera_position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, camera_position
    return T


def box(extents: tuple[float, float, float], xy: tuple[float, float], yaw: float = 0.0) -> trimesh.Trimesh:
    """A box resting on the table, extents (m) along its own x, y, z, centred at xy, rotated by yaw (rad)."""
    mesh = trimesh.creation.box(extents=extents)
    T = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
    T[:3, 3] = (xy[0], xy[1], 0.5 * extents[2])
    mesh.apply_transform(T)
    return mesh


def cylinder(radius: float, height: float, xy: tuple[float, float]) -> trimesh.Trimesh:
    """An upright cylinder (m) standing on the table at xy."""
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    mesh.apply_translation((xy[0], xy[1], 0.5 * height))
    return mesh


def render(
    meshes: list[trimesh.Trimesh] | tuple[trimesh.Trimesh, ...],
    camera_position: np.ndarray,
    look_target: np.ndarray = np.zeros(3),
    resolution: tuple[int, int] = (160, 120),
    fov_y: float = np.deg2rad(45.0),
    table_half_size: float = 0.4,
) -> SyntheticScene:
    """Ray-cast a single view of `meshes` on a square table (half size in m) from camera_position (3,).

    resolution: (width, height) pixels; about width * height points come back (minus misses).
    """
    table = trimesh.creation.box(extents=(2 * table_half_size, 2 * table_half_size, 0.02))
    table.apply_translation((0.0, 0.0, -0.01))
    parts = [table, *meshes]
    combined = trimesh.util.concatenate(parts)
    face_label = np.concatenate([np.full(len(m.faces), i, dtype=np.int32) for i, m in enumerate(parts)])

    T_world_camera = look_at(np.asarray(camera_position, float), np.asarray(look_target, float))
    w, h = resolution
    f = 0.5 * h / np.tan(0.5 * fov_y)
    u, v = np.meshgrid(np.arange(w) + 0.5 - 0.5 * w, np.arange(h) + 0.5 - 0.5 * h)
    dirs_camera = np.stack([u.ravel() / f, v.ravel() / f, np.ones(u.size)], axis=1)
    dirs_camera /= np.linalg.norm(dirs_camera, axis=1, keepdims=True)
    dirs = dirs_camera @ T_world_camera[:3, :3].T
    origins = np.repeat(T_world_camera[None, :3, 3], len(dirs), axis=0)
    locations, index_ray, index_tri = combined.ray.intersects_location(origins, dirs, multiple_hits=False)
    order = np.argsort(index_ray)
    return SyntheticScene(
        points_world=locations[order].astype(np.float32),
        labels=face_label[index_tri[order]],
        T_world_camera=T_world_camera,
        meshes=tuple(meshes),
    )


def table_scene(seed: int = 0, resolution: tuple[int, int] = (160, 120)) -> SyntheticScene:
    """A small clutter scene: a 12 x 5 x 5 cm box (object 0), a can, a cereal box and a cube, seen from above-front."""
    rng = np.random.default_rng(seed)
    meshes = [
        box((0.12, 0.05, 0.05), (0.0, 0.0), yaw=float(rng.uniform(-0.3, 0.3))),
        cylinder(0.033, 0.12, (0.14, 0.1)),
        box((0.19, 0.06, 0.26), (-0.16, 0.12), yaw=0.2),
        box((0.05, 0.05, 0.05), (0.12, -0.12), yaw=0.5),
    ]
    camera = np.array([0.45, -0.35, 0.5]) + rng.uniform(-0.05, 0.05, 3)
    return render(meshes, camera, resolution=resolution)
