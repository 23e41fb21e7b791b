"""Clutter scenes: objects dropped on a table and settled in PyBullet, rendered from one random camera.

World frame: z up, the table top is z = 0, centred at the origin. Camera: optical frame (x right,
y down, z forward), pinhole intrinsics. Rendering casts one ray per pixel into the posed label
meshes with Embree (through trimesh): exact depth and segmentation and no OpenGL context, so it
runs the same in CI; at 640 x 480 it costs about what PyBullet's EGL renderer does here.
"""

from __future__ import annotations

import pathlib
from dataclasses import asdict, dataclass

import numpy as np
import pybullet as p
import trimesh
from scipy.spatial.transform import Rotation

from gacgn.core.transforms import pose_from_pq
from gacgn.data.objects import ObjectModel, write_collision_obj

TABLE_HALF_SIZE = 0.5
"""Half side of the square table top, m."""


@dataclass(frozen=True)
class SceneConfig:
    """Scene sampling. Lengths in metres, angles in degrees."""

    min_objects: int = 4
    max_objects: int = 8
    drop_half_size: float = 0.15
    """Objects are dropped above a square of this half side."""
    drop_height: tuple[float, float] = (0.05, 0.35)
    settle_steps: int = 2400
    """Most 1/240 s physics steps to settle."""
    settle_speed: float = 0.005
    """All objects below this speed (m/s and rad/s x 0.1 m) count as settled."""
    lateral_friction: float = 0.8
    rolling_friction: float = 0.002

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class CameraConfig:
    """Camera sampling: distance to a look-at point near the table centre, elevation above the table,
    any azimuth. Intrinsics of a 640 x 480 depth camera with fx = fy = 540 px (VGN's)."""

    width: int = 640
    height: int = 480
    fx: float = 540.0
    fy: float = 540.0
    distance: tuple[float, float] = (0.55, 0.95)
    elevation_deg: tuple[float, float] = (30.0, 75.0)
    look_at_jitter: float = 0.05
    depth_noise: bool = False
    """Add the axial noise of a structured-light sensor (sigma = 1.2 mm + 1.9 mm x (z - 0.4 m)^2, Nguyen
    et al. 2012) and drop pixels seen at grazing angles (cos incidence < 0.15)."""

    @property
    def cx(self) -> float:
        return 0.5 * self.width

    @property
    def cy(self) -> float:
        return 0.5 * self.height

    def intrinsics(self) -> np.ndarray:
        """(3, 3) K matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict:
        return asdict(self)


class UnstableScene(RuntimeError):
    """The dropped objects did not come to rest on the table."""


@dataclass(frozen=True)
class SettledScene:
    """Objects at rest: models in scene order and their poses T_world_object (n, 4, 4)."""

    models: tuple[ObjectModel, ...]
    poses: np.ndarray

    def posed_meshes(self) -> list[trimesh.Trimesh]:
        """Each object's label mesh in the world frame."""
        out = []
        for model, T in zip(self.models, self.poses, strict=True):
            mesh = model.mesh.copy()
            mesh.apply_transform(T)
            out.append(mesh)
        return out


def table_mesh() -> trimesh.Trimesh:
    """The table as a 2 cm slab whose top is z = 0."""
    mesh = trimesh.creation.box(extents=(2 * TABLE_HALF_SIZE, 2 * TABLE_HALF_SIZE, 0.02))
    mesh.apply_translation((0.0, 0.0, -0.01))
    return mesh


class Simulator:
    """A PyBullet client (DIRECT, or GUI to watch) that settles scenes; collision OBJs are cached in cache_dir."""

    def __init__(self, cache_dir: pathlib.Path, config: SceneConfig = SceneConfig(), gui: bool = False) -> None:
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        self.cache_dir = pathlib.Path(cache_dir)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.config = config
        self.table: int | None = None
        self.bodies: list[int] = []
        """PyBullet ids of the table and of the last settled scene's objects (in its order)."""

    def close(self) -> None:
        p.disconnect(self.client)

    def _collision_file(self, model: ObjectModel) -> str:
        path = self.cache_dir / f"{model.spec.object_id}.obj"
        if not path.exists():
            write_collision_obj(model, path)
        return str(path)

    def settle(self, models: list[ObjectModel], rng: np.random.Generator) -> SettledScene:
        """Drop `models` at random poses above the table and step until they rest; raises UnstableScene."""
        c, cfg = self.client, self.config
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=50, physicsClientId=c)
        table = p.createMultiBody(
            0,
            p.createCollisionShape(p.GEOM_BOX, halfExtents=[TABLE_HALF_SIZE, TABLE_HALF_SIZE, 0.01], physicsClientId=c),
            basePosition=[0, 0, -0.01],
            physicsClientId=c,
        )
        p.changeDynamics(table, -1, lateralFriction=cfg.lateral_friction, physicsClientId=c)
        bodies = []
        heights = np.sort(rng.uniform(*cfg.drop_height, len(models)))
        for model, z in zip(models, heights, strict=True):
            shape = p.createCollisionShape(p.GEOM_MESH, fileName=self._collision_file(model), physicsClientId=c)
            xy = rng.uniform(-cfg.drop_half_size, cfg.drop_half_size, 2)
            quat = Rotation.random(random_state=int(rng.integers(2**31))).as_quat()
            pos = [xy[0], xy[1], z + 0.5 * float(np.linalg.norm(model.extents))]
            body = p.createMultiBody(model.spec.mass, shape, basePosition=pos, baseOrientation=quat, physicsClientId=c)
            # A little rolling and spinning friction and damping stop cans rolling for ever.
            p.changeDynamics(
                body, -1, lateralFriction=cfg.lateral_friction, rollingFriction=cfg.rolling_friction,
                spinningFriction=cfg.rolling_friction, linearDamping=0.1, angularDamping=0.1, physicsClientId=c,
            )
            bodies.append(body)
        for step in range(cfg.settle_steps):
            p.stepSimulation(physicsClientId=c)
            if step % 40 == 39 and step > 200 and self._at_rest(bodies):
                break
        else:
            moving = [m.spec.object_id for m, b in zip(models, bodies, strict=True) if not self._at_rest([b])]
            raise UnstableScene(f"{', '.join(moving)} still moving after {cfg.settle_steps} steps")
        poses = np.zeros((len(bodies), 4, 4))
        for i, body in enumerate(bodies):
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
            poses[i] = pose_from_pq(pos, quat)
            if abs(pos[0]) > TABLE_HALF_SIZE or abs(pos[1]) > TABLE_HALF_SIZE or pos[2] < 0.0:
                raise UnstableScene(f"{models[i].spec.object_id} fell off the table")
        self.table, self.bodies = table, bodies
        return SettledScene(tuple(models), poses)

    def _at_rest(self, bodies: list[int]) -> bool:
        for body in bodies:
            lin, ang = p.getBaseVelocity(body, physicsClientId=self.client)
            if np.linalg.norm(lin) > self.config.settle_speed or 0.1 * np.linalg.norm(ang) > self.config.settle_speed:
                return False
        return True


def sample_camera(config: CameraConfig, rng: np.random.Generator) -> np.ndarray:
    """A random T_world_camera looking at the table centre (see CameraConfig for the ranges)."""
    distance = rng.uniform(*config.distance)
    elevation = np.deg2rad(rng.uniform(*config.elevation_deg))
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    target = np.r_[rng.uniform(-config.look_at_jitter, config.look_at_jitter, 2), 0.0]
    eye = target + distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    forward = (target - eye) / distance
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
    T[:3, 3] = eye
    return T


@dataclass(frozen=True)
class View:
    """One rendered view. points_camera: (N, 3) float32 m; labels: (N,) int16 (0 table, i + 1 object i);
    pixels: (N, 2) int32 (row, col); T_world_camera: (4, 4)."""

    points_camera: np.ndarray
    labels: np.ndarray
    pixels: np.ndarray
    T_world_camera: np.ndarray


def render(
    meshes: list[trimesh.Trimesh], T_world_camera: np.ndarray, config: CameraConfig, rng: np.random.Generator | None = None
) -> View:
    """Ray-cast world-frame `meshes` (object i gets label i + 1) on the table from T_world_camera."""
    parts = [table_mesh(), *meshes]
    combined = trimesh.util.concatenate(parts)
    face_label = np.concatenate([np.full(len(m.faces), i, dtype=np.int16) for i, m in enumerate(parts)])
    rows, cols = np.mgrid[0 : config.height, 0 : config.width]
    dirs = np.stack([(cols.ravel() + 0.5 - config.cx) / config.fx, (rows.ravel() + 0.5 - config.cy) / config.fy, np.ones(rows.size)], 1)
    dirs_world = dirs @ T_world_camera[:3, :3].T
    norms = np.linalg.norm(dirs_world, axis=1, keepdims=True)
    origins = np.broadcast_to(T_world_camera[:3, 3], dirs_world.shape)
    index_tri, index_ray, locations = combined.ray.intersects_id(
        origins, dirs_world / norms, multiple_hits=False, return_locations=True
    )
    T_camera_world = np.linalg.inv(T_world_camera)
    points = locations @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
    keep = np.ones(len(points), dtype=bool)
    if config.depth_noise and rng is not None:
        z = points[:, 2]
        sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
        cos_inc = np.abs(np.einsum("ij,ij->i", combined.face_normals[index_tri], dirs_world[index_ray] / norms[index_ray]))
        keep = cos_inc > 0.15
        points = points * ((z + rng.normal(0.0, sigma)) / z)[:, None]
    order = np.argsort(index_ray[keep])
    ray = index_ray[keep][order]
    return View(
        points_camera=points[keep][order].astype(np.float32),
        labels=face_label[index_tri[keep][order]],
        pixels=np.stack([ray // config.width, ray % config.width], 1).astype(np.int32),
        T_world_camera=T_world_camera,
    )
