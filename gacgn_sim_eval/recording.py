"""Watching trials: one stepping function with per-client hooks, a GIF recorder and a real-time pacer for --gui.

Every physics step of a trial goes through `step(client, n)`; hooks registered for a client run
after each step. `GifRecorder` renders every `every` steps with PyBullet's CPU renderer (no
display or GL context needed) from a fixed camera looking at the table and the arm, and writes an
animated GIF with Pillow; `RealTime` sleeps so that a GUI shows the motion at `speed` x real time.
"""

from __future__ import annotations

import pathlib
import time
from collections.abc import Callable

import numpy as np
import pybullet as p

_hooks: dict[int, list[Callable[[], None]]] = {}

PALETTE = ((0.89, 0.29, 0.2, 1.0), (0.2, 0.55, 0.85, 1.0), (0.95, 0.75, 0.2, 1.0), (0.35, 0.7, 0.35, 1.0),
           (0.6, 0.4, 0.75, 1.0), (0.95, 0.5, 0.7, 1.0), (0.3, 0.75, 0.75, 1.0), (0.55, 0.45, 0.35, 1.0))
"""Object colours of recorded trials, RGBA."""

TIME_STEP = 1.0 / 240.0
"""PyBullet's default physics step, seconds."""


def step(client: int, n: int = 1) -> None:
    """Step the physics of `client` n times, running its hooks after each step."""
    hooks = _hooks.get(client, ())
    for _ in range(n):
        p.stepSimulation(physicsClientId=client)
        for hook in hooks:
            hook()


def add_hook(client: int, hook: Callable[[], None]) -> None:
    _hooks.setdefault(client, []).append(hook)


def clear_hooks(client: int) -> None:
    _hooks.pop(client, None)


class GifRecorder:
    """Frames (H, W, 3) uint8 of one client, every `every` physics steps; `save` writes them as a GIF.

    Camera: looking at `target` (world, m) from `distance` m at `yaw`/`pitch` degrees (PyBullet's
    debug-camera convention), vertical field of view `fov` degrees.
    """

    def __init__(self, client: int, size: tuple[int, int] = (320, 240), every: int = 24, target: tuple[float, float, float] = (-0.1, 0.0, 0.2),
                 distance: float = 1.45, yaw: float = 40.0, pitch: float = -40.0, fov: float = 50.0) -> None:
        self.client, self.size, self.every = client, size, every
        self.view = p.computeViewMatrixFromYawPitchRoll(list(target), distance, yaw, pitch, 0.0, 2, physicsClientId=client)
        self.projection = p.computeProjectionMatrixFOV(fov, size[0] / size[1], 0.05, 5.0, physicsClientId=client)
        self.frames: list[np.ndarray] = []
        self._count = 0
        self._coloured = False

    def __call__(self) -> None:
        self._count += 1
        if self._count % self.every == 0:
            self.capture()

    def colour_objects(self) -> None:
        """Give the free bodies without joints (the objects) distinct colours and the fixed one (the table) a wood tone."""
        c = self.client
        for i in range(p.getNumBodies(physicsClientId=c)):
            body = p.getBodyUniqueId(i, physicsClientId=c)
            if p.getNumJoints(body, physicsClientId=c) > 0:
                continue  # the arm keeps its own colours
            mass = p.getDynamicsInfo(body, -1, physicsClientId=c)[0]
            rgba = PALETTE[i % len(PALETTE)] if mass > 0 else (0.76, 0.64, 0.48, 1.0)
            p.changeVisualShape(body, -1, rgbaColor=rgba, physicsClientId=c)
        self._coloured = True

    def capture(self) -> None:
        if not self._coloured:
            self.colour_objects()
        w, h = self.size
        _, _, rgba, _, _ = p.getCameraImage(w, h, self.view, self.projection, renderer=p.ER_TINY_RENDERER, physicsClientId=self.client)
        self.frames.append(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy())

    def save(self, path: pathlib.Path, speed: float = 2.0) -> pathlib.Path:
        """Write the frames as a looping GIF played at `speed` x simulated time."""
        from PIL import Image

        if not self.frames:
            raise ValueError("no frames were recorded (the trial executed no grasp)")
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        images = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in self.frames]
        duration_ms = max(20, int(round(1000 * self.every * TIME_STEP / speed)))
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration_ms, loop=0, optimize=True)
        return path


class RealTime:
    """A hook that paces the simulation at `speed` x real time, for watching it in the GUI."""

    def __init__(self, speed: float = 1.0) -> None:
        self.period = TIME_STEP / speed
        self._next = time.perf_counter()

    def __call__(self) -> None:
        self._next = max(self._next + self.period, time.perf_counter() - 0.1)
        delay = self._next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
