"""The learned collision checker: gripper query points decoded by the occupancy network.

Gripper query points (base frame, metres) fill the finger and palm boxes of a GripperSpec on a
regular grid of `spacing` (the boxes' surfaces and interiors, at least two points per side),
cached per (gripper, opening). A pose collides when the largest predicted occupancy over its
query points reaches the threshold chosen on validation data (stored with the weights). Query points
the camera saw through (more than 1 cm in front of every observed surface near their ray) are free by
observation and skip the decoder; occluded, unobserved and near-surface points go to the network.
"""

from __future__ import annotations

import functools
import pathlib
from dataclasses import dataclass, field

import numpy as np
import torch

from gacgn.collision import CollisionResult
from gacgn.grippers import GripperSpec
from gacgn.learned import ModelInfo, sha256_of, viewing_frame
from gacgn.occupancy_network import ConvOccupancyNetwork, OccupancyConfig
from gacgn.pointcloud import DepthBuffer


@functools.lru_cache(maxsize=64)
def gripper_query_points(gripper: GripperSpec, opening: float, spacing: float = 0.01) -> np.ndarray:
    """(Q, 3) points on and inside the gripper's boxes at `opening` (m), base frame, about `spacing` apart."""
    out = []
    for lo, hi in gripper.boxes(float(opening)):
        axes = [np.linspace(a, b, max(2, int(np.ceil((b - a) / spacing)) + 1)) for a, b in zip(lo, hi, strict=True)]
        out.append(np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3))
    return np.concatenate(out)


def load_occupancy_network(path: pathlib.Path, device: str = "cpu") -> tuple[ConvOccupancyNetwork, float]:
    """The network and its decision threshold from a weights file (torch.load with weights_only=True)."""
    blob = torch.load(path, map_location=device, weights_only=True)
    model = ConvOccupancyNetwork(OccupancyConfig(**blob["config"]))
    model.load_state_dict(blob["state_dict"])
    return model.eval().to(device), float(blob.get("threshold", 0.5))


class OccupancyScene:
    """One encoded scene: the feature planes and the frame they live in."""

    def __init__(self, checker: OccupancyCollisionChecker, points_world: np.ndarray, camera_position: np.ndarray) -> None:
        self.checker = checker
        self.camera = np.asarray(camera_position, dtype=np.float64)
        self.R = viewing_frame(points_world, self.camera)
        view = (np.asarray(points_world, np.float64) - self.camera) @ self.R
        self.centre = view.mean(axis=0)
        self.free_space = DepthBuffer(points_world, self.camera, self.R) if checker.cull_free_space else None
        model = checker.model
        if checker.input_points and len(view) > checker.input_points:
            view = view[np.random.default_rng(0).choice(len(view), checker.input_points, replace=False)]
        with torch.no_grad():
            pts = torch.from_numpy(view.astype(np.float32))[None]
            centre = torch.from_numpy(self.centre.astype(np.float32))[None]
            self.planes = model.encode(model.normalise(pts, centre))

    def occupancy(self, points_world: np.ndarray) -> np.ndarray:
        """Occupancy probability (M,) of world-frame points (M, 3); 0 where the camera saw free space."""
        model = self.checker.model
        points_world = np.asarray(points_world, np.float64)
        out = np.zeros(len(points_world), dtype=np.float32)
        todo = np.flatnonzero(~self.free_space.is_free(points_world)) if self.free_space is not None else np.arange(len(points_world))
        if len(todo) == 0:
            return out
        view = (points_world[todo] - self.camera) @ self.R
        with torch.no_grad():
            q = torch.from_numpy(((view - self.centre) / (0.5 * model.config.extent)).astype(np.float32))[None]
            out[todo] = torch.sigmoid(model.decode(self.planes, q))[0].numpy()
        return out

    def points_in_collision(self, points_world: np.ndarray) -> tuple[bool, float]:
        """The largest predicted occupancy at (M, 3) points of another body, against the threshold."""
        if len(points_world) == 0:
            return False, 0.0
        score = float(self.occupancy(points_world).max())
        return score >= self.checker.threshold, score

    def check(self, T_world_base: np.ndarray, gripper: GripperSpec, opening: np.ndarray | float) -> CollisionResult:
        T = np.asarray(T_world_base, dtype=np.float64).reshape(-1, 4, 4)
        openings = np.broadcast_to(np.asarray(opening, dtype=np.float64), (len(T),))
        score = np.zeros(len(T), dtype=np.float32)
        for value in np.unique(openings):
            sel = np.flatnonzero(openings == value)
            q = gripper_query_points(gripper, float(value), self.checker.spacing)
            world = np.einsum("kij,qj->kqi", T[sel, :3, :3], q) + T[sel, None, :3, 3]
            occ = self.occupancy(world.reshape(-1, 3)).reshape(len(sel), len(q))
            score[sel] = occ.max(axis=1)
        return CollisionResult(in_collision=score >= self.checker.threshold, score=score)


@dataclass
class OccupancyCollisionChecker:
    """Convolutional occupancy network collision checker."""

    weights: pathlib.Path
    spacing: float = 0.01
    """Grid spacing of the gripper query points, m."""
    threshold: float = -1.0
    """Decision threshold on occupancy; -1 takes the one stored with the weights."""
    input_points: int = 10_000
    """Points the encoder sees (a random subset of larger clouds, as in training); 0 keeps all."""
    cull_free_space: bool = True
    """Skip the decoder for query points the camera saw through (gacgn.pointcloud.DepthBuffer): they are free."""
    name: str = "occupancy"
    description: str = "learned occupancy of the scene, occluded parts included, at points filling the gripper"
    models: tuple[ModelInfo, ...] = field(default=())

    def __post_init__(self) -> None:
        self.weights = pathlib.Path(self.weights)
        self.model, stored = load_occupancy_network(self.weights)
        if self.threshold < 0:
            self.threshold = stored
        digest = sha256_of(self.weights)
        self.models = (ModelInfo(self.weights.stem, f"{self.weights.stem}@{digest[:12]}", digest),)

    def encode(self, points_world: np.ndarray, camera_position_world: np.ndarray) -> OccupancyScene:
        return OccupancyScene(self, points_world, camera_position_world)
