"""gacgn-data on Ray: a local Ray instance (2 CPUs) makes the same dataset as the local pool, and resumes it."""

import dataclasses
import json

import numpy as np
import pytest

from gacgn.data.dataset import generate
from gacgn.data.samples import load_sample
from tests.data.test_dataset import TINY

pytest.importorskip("ray")
CONFIG = dataclasses.replace(TINY, scenes=2, views=1)


def test_ray_makes_the_local_pools_dataset(tmp_path):
    local = generate(tmp_path / "local", CONFIG, workers=2, progress=False)
    on_ray = generate(tmp_path / "ray", CONFIG, workers=2, progress=False, ray_address="local")
    assert on_ray["samples"] == local["samples"] and sum(local["samples"].values()) > 0
    assert on_ray["objects"] == local["objects"]
    assert json.dumps(on_ray["physics"], sort_keys=True) == json.dumps(local["physics"], sort_keys=True)  # NaN shares alike
    for path in (tmp_path / "local").glob("samples/*/*.npz"):
        x, y = load_sample(path), load_sample(tmp_path / "ray" / path.relative_to(tmp_path / "local"))
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.grasp_index, y.grasp_index)
        np.testing.assert_array_equal(x.grasp_quality, y.grasp_quality)
        np.testing.assert_array_equal(x.occupancy, y.occupancy)
    scene = json.loads((tmp_path / "ray" / "scenes" / "s00000.json").read_text())
    again = generate(tmp_path / "ray", CONFIG, workers=2, progress=False, ray_address="local")  # resumes: nothing to redo
    assert again["samples"] == on_ray["samples"]
    assert json.loads((tmp_path / "ray" / "scenes" / "s00000.json").read_text()) == scene
