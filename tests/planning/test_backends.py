"""The registry (gacgn.planning.backends): defaults with and without the bundled weights."""

import numpy as np
import pytest

from gacgn.core.grippers import PRESETS
from gacgn.nets.weights import WEIGHTS_DIR, sha256_of
from gacgn.planning.backends import default_registry
from gacgn.planning.learned import LearnedGraspGenerator

WEIGHTS = WEIGHTS_DIR / "gacgn_grasp.pt"


def test_gacgn_is_the_default_backend(client):
    info = client.server_info()
    assert [b.name for b in info.backends if b.is_default] == ["gacgn"]
    assert any(m.sha256 == sha256_of(WEIGHTS) for m in info.models)


def test_registry_without_weights_falls_back_to_geometric(tmp_path):
    registry = default_registry(weights_dir=tmp_path)
    assert registry.default_backend == "geometric" and "gacgn" not in registry.backends


OCCUPANCY = WEIGHTS_DIR / "gacgn_occupancy.pt"


def test_occupancy_is_the_default_checker(client):
    info = client.server_info()
    assert [c.name for c in info.collision_checkers if c.is_default] == ["occupancy"]
    assert any(m.sha256 == sha256_of(OCCUPANCY) for m in info.models)


def test_the_learned_backends_take_fewer_prediction_points_on_the_target(table_scene):
    """default_registry(target_contacts=N) gives every learned backend N prediction points on the target (named in
    its description), fewer than the default's 768 on a target of more points, and still candidates; more than the
    network's num_contacts use them all; fewer than 1 is refused by name."""
    from gacgn.planning.planner import Scene

    few = default_registry(target_contacts=64)
    assert all(few.backend(name).target_contacts == 64 and "up to 64 prediction points" in few.backend(name).description
               for name in ("gacgn", "gacgn_panda"))
    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    on_target = [len(g.prepare(scene, np.random.default_rng(0)).on_target) for g in (default_registry().backend("gacgn"), few.backend("gacgn"))]
    assert 64 <= on_target[1] < on_target[0], on_target
    assert len(few.backend("gacgn").generate(scene, PRESETS["panda"], np.random.default_rng(0))) > 0
    assert "up to 2048 prediction points" in LearnedGraspGenerator(WEIGHTS, target_contacts=5000).description
    for bad in (0, -1):
        with pytest.raises(ValueError, match=f"target_contacts {bad}: must be at least 1"):
            LearnedGraspGenerator(WEIGHTS, target_contacts=bad)
