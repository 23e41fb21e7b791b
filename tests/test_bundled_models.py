"""The bundled grasp model: file limits, its model card, and the server using it by default."""

import re

import numpy as np
import pytest

from gacgn import synthetic
from gacgn.backends import default_registry
from gacgn.grippers import PRESETS
from gacgn.learned import WEIGHTS_DIR, sha256_of
from tests.conftest import camera_frame_request

WEIGHTS = WEIGHTS_DIR / "gacgn_grasp.pt"


def test_bundled_weights_are_small_and_carded():
    assert WEIGHTS.exists(), "gacgn/weights/gacgn_grasp.pt is bundled"
    assert WEIGHTS.stat().st_size < 20 * 2**20
    card = WEIGHTS.with_suffix(".md").read_text()
    assert sha256_of(WEIGHTS) in card
    assert re.search(r"command: `gacgn-train grasp ", card)


def test_gacgn_is_the_default_backend(client):
    info = client.server_info()
    assert [b.name for b in info.backends if b.is_default] == ["gacgn"]
    assert any(m.sha256 == sha256_of(WEIGHTS) for m in info.models)


@pytest.fixture(scope="module")
def wide_scene():
    """A 14 x 6 x 6 cm box and a 10 cm wide can among other objects."""
    meshes = [
        synthetic.box((0.14, 0.06, 0.06), (0.0, 0.0), yaw=0.3),
        synthetic.cylinder(0.05, 0.12, (0.15, 0.08)),
        synthetic.box((0.05, 0.05, 0.08), (-0.12, 0.1)),
    ]
    return synthetic.render(meshes, np.array([0.45, -0.3, 0.5]), resolution=(200, 150))


def test_learned_grasps_follow_the_gripper(client, wide_scene):
    for obj in (0, 1):
        panda = client.propose_grasps(**camera_frame_request(wide_scene, obj), gripper="panda", max_grasps=50)
        assert np.all(panda.widths <= PRESETS["panda"].max_width), "never wider than the Panda allows"
        assert np.all(panda.finger_depths <= PRESETS["panda"].finger_depth)
    widest = 0.0
    for gripper in ("panda_large", "robotiq_2f_140"):
        for obj in (0, 1):
            grasps = client.propose_grasps(**camera_frame_request(wide_scene, obj), gripper=gripper, max_grasps=50)
            assert grasps.backend == "gacgn"
            assert np.all(grasps.widths <= PRESETS[gripper].max_width)
            widest = max(widest, grasps.widths.max(initial=0.0))
    assert widest > 0.08, "wide objects get grasps beyond the Panda's 8 cm from the larger grippers"


def test_registry_without_weights_falls_back_to_geometric(tmp_path):
    registry = default_registry(weights_dir=tmp_path)
    assert registry.default_backend == "geometric" and "gacgn" not in registry.backends


OCCUPANCY = WEIGHTS_DIR / "gacgn_occupancy.pt"


def test_bundled_occupancy_model_is_small_carded_and_calibrated():
    import torch

    assert OCCUPANCY.exists() and OCCUPANCY.stat().st_size < 20 * 2**20
    card = OCCUPANCY.with_suffix(".md").read_text()
    assert sha256_of(OCCUPANCY) in card and "command: `gacgn-train occupancy " in card
    blob = torch.load(OCCUPANCY, weights_only=True)
    assert 0.0 < blob["threshold"] < 1.0 and 0.0 < blob["collision_threshold"] < 1.0
    assert default_registry().checkers["occupancy"].threshold == blob["collision_threshold"]


def test_occupancy_is_the_default_checker(client):
    info = client.server_info()
    assert [c.name for c in info.collision_checkers if c.is_default] == ["occupancy"]
    assert any(m.sha256 == sha256_of(OCCUPANCY) for m in info.models)


def test_occupancy_checker_sees_occluded_collisions(tmp_path):
    """A small run of the ground-truth evaluation: the learned checker catches more of the collisions with
    geometry the camera never saw than the point-cloud checker, and keeps most free poses."""
    import json
    import sys

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import eval_collision

    assert eval_collision.main(["--scenes", "4", "--poses", "120", "--seed", "0", "--out", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["occluded_collisions"] >= 30
    occ, pc = metrics["checkers"]["occupancy"], metrics["checkers"]["pointcloud"]
    assert occ["occluded_recall"] > pc["occluded_recall"] + 0.2
    assert occ["visible_recall"] >= pc["visible_recall"] - 0.01  # observed points count too
    assert occ["overall"]["free_rejected"] < 0.3 and occ["overall"]["accuracy"] > pc["overall"]["accuracy"]
