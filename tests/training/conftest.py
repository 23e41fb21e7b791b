"""A tiny grasp model trained once per session on a dataset made on the fly (shared by the training tests)."""

import dataclasses

import pytest

from gacgn.data.dataset import generate
from gacgn.nets.grasp_network import NetworkConfig
from gacgn.training.grasp import TrainConfig, train
from tests.data.test_dataset import TINY

SMALL = NetworkConfig(num_points=4000, num_contacts=512, centres=(512, 128, 32))


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    """(data root, run folder, TrainConfig, summary) of three training steps on six scenes."""
    root = tmp_path_factory.mktemp("data")
    generate(root, dataclasses.replace(TINY, scenes=6), workers=2, progress=False)
    out = tmp_path_factory.mktemp("run")
    config = TrainConfig(max_steps=3, minutes=5, validate_every=2, val_samples=2, checkpoint_every=1)
    summary = train(root, out, SMALL, config, progress=False)
    return root, out, config, summary
