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
