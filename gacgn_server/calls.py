"""A planner call's work once its request is decoded: the registry lookups, the cost bounds and the planner.

The same functions run in the server's own process (LocalRunner) and in a worker process
(gacgn_server.workers.WorkerPool): each takes the registry it runs against, a decoded call
(gacgn_server.convert) and the call's Deadline, and returns a picklable outcome that the servicer encodes.
What crosses a process boundary is only these values, so both ways answer a request the same.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np

from gacgn.core.deadline import Deadline
from gacgn.core.grippers import PRESETS
from gacgn.nets.runtime import resolve_device
from gacgn.nets.weights import ModelInfo
from gacgn.planning.backends import Registry, default_registry
from gacgn.planning.collision import CollisionResult
from gacgn.planning.planner import ManyPlans, PlanOptions, Scene, plan_grasps, plan_many
from gacgn_server.config import ServerConfig
from gacgn_server.convert import CollisionCall, ProposeCall

log = logging.getLogger("gacgn.server")
Call = TypeVar("Call")
Outcome = TypeVar("Outcome")


@dataclass(frozen=True)
class Component:
    """A backend or collision checker as GetServerInfo lists it: its name, description, whether it is the default,
    and the model files it runs."""

    name: str
    description: str
    is_default: bool
    models: tuple[ModelInfo, ...] = ()


@dataclass(frozen=True)
class RegistryInfo:
    """What a registry serves, without its models: backends and checkers, the defaults first-class."""

    backends: tuple[Component, ...]
    checkers: tuple[Component, ...]

    @staticmethod
    def of(registry: Registry) -> RegistryInfo:
        def listed(components: dict, default: str) -> tuple[Component, ...]:
            return tuple(Component(n, c.description, n == default, tuple(getattr(c, "models", ()))) for n, c in components.items())

        return RegistryInfo(listed(registry.backends, registry.default_backend), listed(registry.checkers, registry.default_checker))

    @property
    def default_backend(self) -> str:
        return next((c.name for c in self.backends if c.is_default), "")

    @property
    def default_checker(self) -> str:
        return next((c.name for c in self.checkers if c.is_default), "")


@dataclass(frozen=True)
class ProposeOutcome:
    """plan_many's answer and the names of the backend and checker that gave it ("" where no check ran)."""

    many: ManyPlans
    backend: str
    checker: str


@dataclass(frozen=True)
class CheckOutcome:
    """Per-pose collision results, the checker's name and the stage timings (ms): encode_scene, check."""

    result: CollisionResult
    checker: str
    timings_ms: dict[str, float]


def registry_for(config: ServerConfig) -> Registry:
    """The backends and checkers a server's config names: default_registry with its defaults, weights folder,
    fallback, runtime and device (ValueError naming the device where it names one that is not here)."""
    return default_registry(config.backend, config.collision_checker, config.weights, allow_fallback=config.allow_fallback,
                            runtime=config.runtime, device=resolve_device(config.device), target_contacts=config.target_contacts)


def propose(registry: Registry, call: ProposeCall, deadline: Deadline) -> ProposeOutcome:
    """ProposeGrasps' work: the backend and checker the call names (InvalidInput naming `backend` or
    `options.collision_checker` when unknown), then gacgn.planning.planner.plan_many."""
    generator = registry.backend(call.backend, "backend")
    checks = call.options.check_start or call.options.check_goal
    checker = registry.checker(call.collision_checker, "options.collision_checker") if checks else None
    many = plan_many(call.points_world, call.camera_position_world, call.targets, call.grippers, generator, checker,
                     call.options, call.robot, deadline)
    return ProposeOutcome(many, generator.name, checker.name if checker else "")


def check(registry: Registry, call: CollisionCall, deadline: Deadline) -> CheckOutcome:
    """CheckCollision's work: the checker the call names (InvalidInput naming `collision_checker`), its cost bound
    (CostExceeded), the scene's encoding and the poses' check; the deadline is checked before each of the two."""
    checker = registry.checker(call.collision_checker, "collision_checker")
    if hasattr(checker, "check_cost"):
        checker.check_cost(call.gripper, len(call.T_world_base))
    t1 = time.perf_counter()
    deadline.check("encode_scene")
    model = checker.encode(call.points_world, call.camera_position_world)
    deadline.check("check")
    t2 = time.perf_counter()
    result = model.check(call.T_world_base, call.gripper, call.opening)
    t3 = time.perf_counter()
    return CheckOutcome(result, checker.name, {"encode_scene": 1e3 * (t2 - t1), "check": 1e3 * (t3 - t2)})


def warm_up(registry: Registry) -> None:
    """Run one small request through every backend and checker so that the first real call is not the slow one."""
    rng = np.random.default_rng(0)
    points = np.concatenate(
        [rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.0], (2000, 3)), rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.05], (500, 3))]
    ).astype(np.float32)
    mask = np.arange(len(points)) >= 2000
    scene = Scene.create(points, mask, np.array([0.3, 0.0, 0.5]))
    for generator in registry.backends.values():
        for checker in registry.checkers.values():
            plan_grasps(scene, np.eye(4), PRESETS["panda"], generator, checker, PlanOptions(max_grasps=4))


class Runner(Protocol):
    """Where a server runs its planner calls: `info` lists what it serves; run(work, call, deadline) returns
    work(registry, call, deadline) or raises what it raised."""

    info: RegistryInfo

    def run(self, work: Callable[[Registry, Call, Deadline], Outcome], call: Call, deadline: Deadline) -> Outcome: ...

    def warm_up(self) -> None:
        """Run one small request through every backend and checker (or nothing, where that was done at start)."""
        ...

    def close(self) -> None:
        """Release what the runner holds (worker processes)."""
        ...


class LocalRunner:
    """Runs every call in the server's own process, on the gRPC worker thread that received it (concurrent calls
    share one interpreter lock)."""

    def __init__(self, registry: Registry) -> None:
        self.registry = registry
        self.info = RegistryInfo.of(registry)

    def run(self, work: Callable[[Registry, Call, Deadline], Outcome], call: Call, deadline: Deadline) -> Outcome:
        return work(self.registry, call, deadline)

    def warm_up(self) -> None:
        t0 = time.perf_counter()
        warm_up(self.registry)
        log.info("warm-up done in %.0f ms", 1e3 * (time.perf_counter() - t0))

    def close(self) -> None:
        pass
