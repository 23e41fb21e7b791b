"""The registry (gacgn.planning.backends): defaults with and without the bundled weights."""

from gacgn.nets.weights import WEIGHTS_DIR, sha256_of
from gacgn.planning.backends import default_registry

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
