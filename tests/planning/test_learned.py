"""The learned backend (gacgn.planning.learned) with the bundled weights: widths per gripper, snapped baselines, camera-side scores."""

import numpy as np
import pytest

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import Scene
from tests.conftest import camera_frame_request


def test_panda_only_model_proposes_panda_widths(client, wide_scene):
    grasps = client.propose_grasps(
        **camera_frame_request(wide_scene, 0), gripper="robotiq_2f_140", max_grasps=50, backend="gacgn_panda"
    )
    assert len(grasps) > 0 and grasps.backend == "gacgn_panda"
    assert np.median(grasps.widths) < PRESETS["panda"].max_width, "trained on grasps the Panda can make"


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


def test_learned_baselines_snap_to_the_observed_surface_normal():
    """A baseline within snap_angle of the inward normal at its contact takes the normal, its approach
    made orthogonal again; one further off (or snap_angle 0) keeps the network's."""
    import dataclasses

    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-0.05, 0.05, (400, 2)), np.zeros(400)]  # a face seen from above: inward is -z
    scene = Scene.create(plane.astype(np.float32), np.ones(400, bool), np.array([0.0, 0.0, 0.6]))
    generator = default_registry().backend("gacgn")
    tilt = np.deg2rad([20.0, 45.0])
    baselines = np.c_[np.sin(tilt), np.zeros(2), -np.cos(tilt)]
    approaches = np.c_[np.cos(tilt), np.zeros(2), np.sin(tilt)]  # orthogonal to each baseline
    b, a = generator.snap_to_surface(scene, np.array([10, 20]), baselines, approaches)
    np.testing.assert_allclose(b[0], [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(a[0], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(b[1], baselines[1])
    np.testing.assert_allclose(np.einsum("ij,ij->i", a, b), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0)
    off = dataclasses.replace(generator, snap_angle=0.0)
    np.testing.assert_array_equal(off.snap_to_surface(scene, np.array([10, 20]), baselines, approaches)[0], baselines)


def test_learned_scores_favour_approaches_from_the_cameras_side():
    """view_factor: 1 for a gripper coming down the camera's line of sight, 1 - view_weight facing away or across."""
    import dataclasses

    generator = default_registry().backend("gacgn")
    contacts = np.zeros((4, 3))
    approaches = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -np.sqrt(0.5), -np.sqrt(0.5)]])
    camera = np.array([0.0, 0.0, 0.7])
    w = generator.view_weight
    np.testing.assert_allclose(generator.view_factor(contacts, approaches, camera), [1.0, 1.0 - w, 1.0 - w, 1.0 - w + w * np.sqrt(0.5)])
    off = dataclasses.replace(generator, view_weight=0.0)
    np.testing.assert_allclose(off.view_factor(contacts, approaches, camera), 1.0)


def test_prepare_predict_decode_compose_generate(wide_scene):
    """generate = decode(prepare, predict): one prediction decodes for any gripper as generate would."""
    backend = default_registry().backend("gacgn")
    scene = Scene.create(wide_scene.points_world, wide_scene.mask(0), wide_scene.T_world_camera[:3, 3])
    net_input = backend.prepare(scene, np.random.default_rng(3))
    cfg = backend.config
    assert net_input.xyz.shape == (cfg.num_points, 3) and len(net_input.keep) == cfg.num_points
    assert set(np.flatnonzero(scene.target_mask)) <= set(net_input.keep.tolist()), "every target point is kept (few of them)"
    np.testing.assert_allclose(net_input.R_world_view.T @ net_input.R_world_view, np.eye(3), atol=1e-9)
    pred = backend.predict(net_input)
    T = len(net_input.on_target)
    assert pred.confidence.shape == (T,) and pred.approach_probability.shape == (T, cfg.num_approach_bins)
    for name in ("panda", "robotiq_2f_140"):
        decoded = backend.decode(scene, net_input, pred, PRESETS[name])
        direct = backend.generate(scene, PRESETS[name], np.random.default_rng(3))
        np.testing.assert_array_equal(decoded.contact_indices, direct.contact_indices)
        np.testing.assert_allclose(decoded.scores, direct.scores)
        np.testing.assert_allclose(decoded.widths, direct.widths)
        assert scene.target_mask[decoded.contact_indices].all()
