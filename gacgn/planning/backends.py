"""The registry of planner backends and collision checkers a server or evaluator can choose from."""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

from gacgn.core.errors import InvalidInput
from gacgn.planning.collision import CollisionChecker, PointCloudCollisionChecker
from gacgn.planning.geometric import GeometricGraspGenerator
from gacgn.planning.planner import GraspGenerator


@dataclass
class Registry:
    """Named backends and checkers with defaults. Lookups raise InvalidInput naming the request field."""

    backends: dict[str, GraspGenerator] = field(default_factory=dict)
    checkers: dict[str, CollisionChecker] = field(default_factory=dict)
    default_backend: str = ""
    default_checker: str = ""

    def backend(self, name: str, field_name: str = "backend") -> GraspGenerator:
        """The backend called `name`, or the default for ""."""
        name = name or self.default_backend
        if name not in self.backends:
            raise InvalidInput(field_name, f"unknown backend {name!r}; available: {sorted(self.backends)}", "UNKNOWN_BACKEND")
        return self.backends[name]

    def checker(self, name: str, field_name: str = "collision_checker") -> CollisionChecker:
        """The collision checker called `name`, or the default for ""."""
        name = name or self.default_checker
        if name not in self.checkers:
            raise InvalidInput(
                field_name, f"unknown collision checker {name!r}; available: {sorted(self.checkers)}", "UNKNOWN_CHECKER"
            )
        return self.checkers[name]


LEARNED_BACKENDS = {"gacgn": "gacgn_grasp", "gacgn_panda": "gacgn_grasp_panda"}
"""Backend name -> weights file stem. A backend is offered when its weights are found."""


OCCUPANCY_WEIGHTS = "gacgn_occupancy"
"""Weights file stem of the learned collision checker `occupancy`."""


class MissingModel(RuntimeError):
    """A model the registry was told to serve (or the default one) has no weights file."""


def default_registry(backend: str = "", checker: str = "", weights_dir: str | pathlib.Path = "", allow_fallback: bool = True,
                     runtime: str = "auto", device: str = "cpu", target_contacts: int = 0) -> Registry:
    """Every backend and checker this build ships, with the given defaults.

    backend "": `gacgn` when its weights are found, else `geometric`; checker "": `occupancy` when its
    weights are found, else `pointcloud`. weights_dir: where to look for
    the learned models' weights (default: those bundled in the package). Every weights file found is checked
    against its pinned sha256 (gacgn.nets.weights.verified_weights: ModelIntegrityError on a mismatch). With
    allow_fallback False (the server's default), a weights_dir that does not exist, or a default backend or
    checker whose weights are missing, raises MissingModel naming the file instead of falling back to the
    geometric backend or the point-cloud checker. runtime: where the grasp network's encoder and the occupancy
    checker's decoder run (gacgn.nets.runtime.RUNTIMES); device: the torch device of both networks ("cpu" or "cuda",
    as gacgn.nets.runtime.resolve_device gives it); target_contacts: the learned backends' prediction points on the
    target (LearnedGraspGenerator.target_contacts), 0 their own default.
    """
    from gacgn.nets.weights import bundled_weights
    from gacgn.planning.learned import LearnedGraspGenerator

    geometric = GeometricGraspGenerator()
    pointcloud = PointCloudCollisionChecker()
    backends: dict[str, GraspGenerator] = {geometric.name: geometric}
    folder = pathlib.Path(weights_dir) if weights_dir else None
    if folder is not None and not folder.is_dir() and not allow_fallback:
        raise MissingModel(f"weights folder {folder} does not exist")
    if not allow_fallback:
        from gacgn.nets.weights import WEIGHTS_DIR

        wanted = [LEARNED_BACKENDS.get(backend or "gacgn"), OCCUPANCY_WEIGHTS if checker in ("", "occupancy") else None]
        for stem in filter(None, wanted):
            path = (folder or WEIGHTS_DIR) / f"{stem}.pt"
            if not path.exists():
                raise MissingModel(f"{path} not found (the server serves it by default; --allow-fallback serves without it)")
    for name, stem in LEARNED_BACKENDS.items():
        path = bundled_weights(stem, folder)
        if path is not None:
            own = {"target_contacts": target_contacts} if target_contacts else {}
            backends[name] = LearnedGraspGenerator(path, name=name, runtime=runtime, device=device, **own)
    checkers: dict[str, CollisionChecker] = {pointcloud.name: pointcloud}
    occupancy_path = bundled_weights(OCCUPANCY_WEIGHTS, folder)
    if occupancy_path is not None:
        from gacgn.planning.occupancy import OccupancyCollisionChecker

        occupancy = OccupancyCollisionChecker(occupancy_path, runtime=runtime, device=device)
        checkers[occupancy.name] = occupancy
    if not backend:
        backend = "gacgn" if "gacgn" in backends else geometric.name
    if not checker:
        checker = "occupancy" if "occupancy" in checkers else pointcloud.name
    registry = Registry(backends=backends, checkers=checkers, default_backend=backend, default_checker=checker)
    registry.backend("", "backend")
    registry.checker("", "collision_checker")
    return registry
