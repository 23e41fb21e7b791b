"""Shared fixtures: a synthetic table scene and a real in-process server on a free port."""

from __future__ import annotations

import numpy as np
import pytest
from gacgn_client import GraspPlannerClient

from gacgn.data import synthetic
from gacgn_server.app import create_server
from gacgn_server.config import ServerConfig


@pytest.fixture(scope="session")
def table_scene() -> synthetic.SyntheticScene:
    """Four objects on a table; object 0 is a 12 x 5 x 5 cm box."""
    return synthetic.table_scene(seed=0, resolution=(200, 150))


@pytest.fixture(scope="session")
def server_config() -> ServerConfig:
    """The servicer tests' server: calls run in its own process (tests/server/test_workers.py covers the workers)."""
    return ServerConfig(host="127.0.0.1", port=0, workers=4, processes=1, max_points=50_000, max_poses=500, warmup=False)


@pytest.fixture(scope="session")
def running_server(server_config):
    running = create_server(server_config)
    yield running
    running.stop(0).wait()


@pytest.fixture(scope="session")
def eval_server():
    """A server with the default settings (the bundled models), as the benchmark talks to."""
    running = create_server(ServerConfig(host="127.0.0.1", port=0, warmup=False))
    yield running
    running.stop(0).wait()


@pytest.fixture()
def client(running_server):
    with GraspPlannerClient(f"127.0.0.1:{running_server.port}", timeout=60.0, retries=0) as c:
        yield c


def camera_frame_request(scene: synthetic.SyntheticScene, obj: int = 0) -> dict:
    """Keyword arguments of propose_grasps for object `obj`, cloud in the camera frame with the camera pose."""
    return dict(points=scene.points_camera, mask=scene.mask(obj), camera_pose=scene.T_world_camera)


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
