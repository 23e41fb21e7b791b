"""Fixtures of the benchmark's tests: the Panda's kinematics and a settled one-box scene."""

import numpy as np
import pytest

from gacgn.core.grippers import PRESETS
from gacgn.data import objects
from gacgn.data.scenes import SceneConfig, Simulator
from gacgn_sim_eval.robot import arm_kinematics


@pytest.fixture(scope="module")
def kin():
    return arm_kinematics(PRESETS["panda"])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(simulator, settled scene) of one box on the table."""
    sim = Simulator(tmp_path_factory.mktemp("objects"), SceneConfig(drop_half_size=0.02))
    specs = {s.object_id: s for s in objects.library()}
    models = [objects.build_with_mass(specs["proc_box_000"])]
    settled = sim.settle(models, np.random.default_rng(0))
    yield sim, settled
    sim.close()
