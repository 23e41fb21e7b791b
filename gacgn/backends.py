"""The registry of planner backends and collision checkers a server or evaluator can choose from."""

from __future__ import annotations

from dataclasses import dataclass, field

from gacgn.collision import CollisionChecker, PointCloudCollisionChecker
from gacgn.errors import InvalidInput
from gacgn.geometric import GeometricGraspGenerator
from gacgn.planner import GraspGenerator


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


def default_registry(backend: str = "geometric", checker: str = "pointcloud") -> Registry:
    """Every backend and checker this build ships, with the given defaults."""
    geometric = GeometricGraspGenerator()
    pointcloud = PointCloudCollisionChecker()
    registry = Registry(
        backends={geometric.name: geometric},
        checkers={pointcloud.name: pointcloud},
        default_backend=backend,
        default_checker=checker,
    )
    registry.backend("", "backend")
    registry.checker("", "collision_checker")
    return registry
