"""The bundled grasp model: file limits, its model card, and the server using it by default."""

import re

import numpy as np
import pytest

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.nets.weights import WEIGHTS_DIR, sha256_of
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import Scene
from tests.conftest import camera_frame_request

WEIGHTS = WEIGHTS_DIR / "gacgn_grasp.pt"


def test_bundled_weights_are_small_and_carded():
    assert WEIGHTS.exists(), "gacgn/weights/gacgn_grasp.pt is bundled"
    assert WEIGHTS.stat().st_size < 20 * 2**20
    card = WEIGHTS.with_suffix(".md").read_text()
    assert sha256_of(WEIGHTS) in card
    assert re.search(r"command: `gacgn-train grasp ", card)


PANDA_WEIGHTS = WEIGHTS_DIR / "gacgn_grasp_panda.pt"


def test_panda_only_model_is_bundled_carded_and_trained_like_the_main_one():
    """The paper's CGN stand-in: gacgn_grasp's architecture and two runs, trained on Panda-feasible labels only."""
    import torch

    assert PANDA_WEIGHTS.exists() and PANDA_WEIGHTS.stat().st_size < 20 * 2**20
    card = PANDA_WEIGHTS.with_suffix(".md").read_text()
    assert sha256_of(PANDA_WEIGHTS) in card and "--label-filter panda" in card
    from gacgn.nets.grasp_network import NetworkConfig

    main, panda = (NetworkConfig.from_dict(torch.load(w, weights_only=True)["config"]) for w in (WEIGHTS, PANDA_WEIGHTS))
    assert main == panda, "the same architecture"
    steps = [re.search(r"^- training: (\d+) steps", w.with_suffix(".md").read_text(), re.M) for w in (WEIGHTS, PANDA_WEIGHTS)]
    assert steps[0] and steps[1] and steps[0].group(1) == steps[1].group(1), "as many steps as the main model's last run"
    assert "- started from: " in card, "and from a first run of its own, as the main model"
    assert "gacgn_panda" in default_registry().backends


def test_panda_only_model_proposes_panda_widths(client, wide_scene):
    grasps = client.propose_grasps(
        **camera_frame_request(wide_scene, 0), gripper="robotiq_2f_140", max_grasps=50, backend="gacgn_panda"
    )
    assert len(grasps) > 0 and grasps.backend == "gacgn_panda"
    assert np.median(grasps.widths) < PRESETS["panda"].max_width, "trained on grasps the Panda can make"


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


def test_fused_batchnorm_gives_the_trained_networks_outputs():
    """The backend serves the network with its BatchNorms folded into the Linears: the same outputs."""
    import torch

    from gacgn.nets.weights import load_network

    plain = load_network(WEIGHTS_DIR / "gacgn_grasp.pt")
    fused = load_network(WEIGHTS_DIR / "gacgn_grasp.pt", fuse=True)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in fused.modules())
    for a, b in ((plain.stage_one[0], fused.stage_one[0]), (plain.stage_two[0], fused.stage_two[0])):
        inp = torch.randn(3, 7, a.layers[0].in_features)
        with torch.no_grad():
            torch.testing.assert_close(a(inp), b(inp), rtol=1e-4, atol=1e-5)
    sc = synthetic.table_scene(seed=0, resolution=(120, 90))
    from gacgn.nets.grasp_network import collate_groupings, group_cloud

    n = plain.config.num_points
    xyz = np.resize(sc.points_world - sc.T_world_camera[:3, 3], (n, 3)).astype(np.float32)
    grouping = collate_groupings([group_cloud(xyz, plain.config)])
    x = torch.from_numpy(xyz)[None]
    with torch.no_grad():
        a = plain(x, grouping)
        # Stage two's cylinders follow the baseline: pool both around the same axes (a rounding
        # difference in a baseline can move a point across a cylinder's edge).
        teacher = (a["baseline"], torch.ones(a["baseline"].shape[:2], dtype=torch.bool))
        a = plain(x, grouping, teacher=teacher)
        b = fused(x, grouping, teacher=teacher)
    for key in ("confidence_logit", "baseline", "approach_logit", "depth"):
        torch.testing.assert_close(a[key], b[key], atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(torch.softmax(a["width_logit"], -1), torch.softmax(b["width_logit"], -1), atol=1e-4, rtol=1e-3)
    # Served end to end: the same contacts (widths are medians and approaches the best bins, which a
    # rounding difference may flip where two modes or bins tie, so those are compared above).
    scene = Scene.create(sc.points_world, sc.mask(0), sc.T_world_camera[:3, 3])
    generator = default_registry().backend("gacgn")
    served = generator.generate(scene, PRESETS["panda"], np.random.default_rng(0))
    generator._model = plain
    reference = generator.generate(scene, PRESETS["panda"], np.random.default_rng(0))
    np.testing.assert_array_equal(np.unique(served.contact_indices), np.unique(reference.contact_indices))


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


def test_occupancy_check_decides_as_decoding_every_query_point():
    """The checker's shortcuts (observed points first, coarse query points before the rest, free-space cull)
    give exactly the decisions of decoding all of a pose's query points and adding the observed-point test."""
    import sys

    from gacgn.planning.occupancy import gripper_query_points

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    from bench_collision import grasp_like_poses

    sc = synthetic.table_scene(seed=1, resolution=(120, 90))
    checker = default_registry().checkers["occupancy"]
    gripper = PRESETS["panda"]
    model = checker.encode(sc.points_world, sc.T_world_camera[:3, 3])
    poses = grasp_like_poses(sc.points_world[sc.labels > 0], gripper, 60, np.random.default_rng(1))
    poses[:10, 2, 3] += 0.3  # some poses well above the table: free
    openings = np.random.default_rng(2).uniform(gripper.min_width, gripper.max_width, 60)  # every pose its own opening
    result = model.check(poses, gripper, openings)

    expected = np.zeros(len(poses), dtype=bool)
    for k, (T, opening) in enumerate(zip(poses, openings, strict=True)):
        q = gripper_query_points(gripper, float(opening), checker.spacing)
        occupancy = model.occupancy(q @ T[:3, :3].T + T[:3, 3]).max()
        expected[k] = occupancy >= checker.threshold
    expected |= model.observed.check(poses, gripper, openings).in_collision
    assert 0 < expected.sum() < len(poses), "the poses mix free and colliding ones"
    np.testing.assert_array_equal(result.in_collision, expected)
    assert np.all(result.score[expected] >= checker.threshold) and np.all(result.score[~expected] < checker.threshold)


def test_width_evaluation_measures_the_bundled_backends(tmp_path):
    """bench/eval_widths.py on one synthetic scene: ray-cast true widths for every learned backend's candidates."""
    import json
    import sys

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import eval_widths

    assert eval_widths.main(["--scenes", "1", "--out", str(tmp_path / "w.json")]) == 0
    results = json.loads((tmp_path / "w.json").read_text())["backends"]
    assert "gacgn" in results
    for r in results.values():
        assert r["candidates"] > 100 and 0.02 < r["true_width_median_m"] < 0.15
        assert abs(r["median_signed_error_m"]) < 0.1 and 0.0 <= r["panda_kept_predicted"] <= 1.0
        assert 0.0 <= r["panda_precision"] <= 1.0 and 0.0 <= r["panda_recall"] <= 1.0
