"""Training on a tiny dataset made on the fly: steps, resume, validation metrics, loss curve, and the
learned backend serving the resulting weights through the planner."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.data.dataset import generate
from gacgn.nets.grasp_network import (
    GACGN,
    NetworkConfig,
    collate_groupings,
    group_cloud,
    width_fraction,
    width_quantile,
    width_targets,
    widths_for_range,
)
from gacgn.nets.pointnet2 import SharedMLP, gather
from gacgn.planning.collision import PointCloudCollisionChecker
from gacgn.planning.learned import LearnedGraspGenerator
from gacgn.planning.planner import PlanOptions, Scene, plan_grasps
from gacgn.training.grasp import TrainConfig, initialise_from, restrict_to_gripper, train
from tests.test_dataset import TINY

SMALL = NetworkConfig(num_points=4000, num_contacts=512, centres=(512, 128, 32))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    generate(root, dataclasses.replace(TINY, scenes=6), workers=2, progress=False)
    out = tmp_path_factory.mktemp("run")
    config = TrainConfig(max_steps=3, minutes=5, validate_every=2, val_samples=2, checkpoint_every=1)
    summary = train(root, out, SMALL, config, progress=False)
    return root, out, config, summary


def test_training_writes_its_artifacts(trained):
    _, out, _, summary = trained
    assert summary["steps"] == 3
    for name in ("checkpoint.pt", "weights.pt", "metrics.jsonl", "loss.png", "validation.json"):
        assert (out / name).exists(), name
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3] and np.isfinite([r["total"] for r in rows]).all()
    assert "val" in rows[1]
    metrics = summary["test"] or summary["val"]
    assert {"contact_ap", "top50_precision", "width_mae_m", "depth_mae_m", "approach_top1_accuracy"} <= set(metrics)
    assert {"panda_fit_precision", "panda_fit_recall"} <= set(metrics)


def test_training_resumes(trained):
    root, out, config, _ = trained
    summary = train(root, out, SMALL, dataclasses.replace(config, max_steps=5), progress=False)
    assert summary["steps"] == 5
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]


def test_weights_load_with_weights_only(trained):
    _, out, _, _ = trained
    blob = torch.load(out / "weights.pt", weights_only=True)
    assert NetworkConfig.from_dict(blob["config"]) == SMALL


def test_learning_rate_anneals_over_a_step_budget(trained):
    _, out, config, _ = trained
    lr = [json.loads(line)["lr"] for line in (out / "metrics.jsonl").read_text().splitlines()][:3]
    assert lr[0] == pytest.approx(config.learning_rate)
    assert lr[2] == pytest.approx(0.25 * config.learning_rate, rel=0.02)  # 2 of 3 steps done: cos(2 pi / 3)


def test_train_cli_takes_the_architecture_of_saved_weights(trained, tmp_path):
    from gacgn.training.cli import _network_of

    _, out, _, _ = trained
    assert _network_of(out / "weights.pt") == SMALL
    with pytest.raises(SystemExit, match="--network-like: no weights file"):
        _network_of(tmp_path / "missing.pt")


def test_learned_backend_plans_on_the_target(trained):
    _, out, _, _ = trained
    generator = LearnedGraspGenerator(out / "weights.pt")
    sc = synthetic.table_scene(seed=0, resolution=(120, 90))
    scene = Scene.create(sc.points_world, sc.mask(0), sc.T_world_camera[:3, 3])
    cands = generator.generate(scene, PRESETS["panda"], np.random.default_rng(0))
    assert len(cands) > 0 and scene.target_mask[cands.contact_indices].all()
    np.testing.assert_allclose(np.einsum("kj,kj->k", cands.baselines, cands.approaches), 0.0, atol=1e-6)
    result = plan_grasps(scene, np.eye(4), PRESETS["panda_large"], generator, PointCloudCollisionChecker(), PlanOptions())
    assert result.rejected["candidates"] == len(cands)
    g = result.grasps
    assert np.all(g.openings >= g.widths - 1e-9) and np.all(g.openings <= PRESETS["panda_large"].max_width + 1e-9)
    assert generator.models[0].sha256


def test_network_output_shapes_and_ranges():
    net = GACGN(SMALL).eval()
    xyz = np.random.default_rng(0).uniform(-0.2, 0.2, (4000, 3)).astype(np.float32) + np.float32([0, 0, 0.8])
    grouping = collate_groupings([group_cloud(xyz, SMALL)])
    with torch.no_grad():
        out = net(torch.from_numpy(xyz)[None], grouping)
    assert out["contacts"].shape == (1, 512, 3) and out["approach_logit"].shape == (1, 512, SMALL.num_approach_bins)
    np.testing.assert_allclose(out["baseline"].norm(dim=2).numpy(), 1.0, atol=1e-5)
    assert (out["width"] >= 0).all() and (out["width"] <= SMALL.max_width).all()
    assert out["width_logit"].shape == (1, 512, len(SMALL.width_edges) - 1)


def test_width_bins_targets_quantiles_and_fractions():
    edges = SMALL.width_edges
    centres = 0.5 * (np.asarray(edges[1:]) + np.asarray(edges[:-1]))
    widths = torch.tensor([0.012, 0.05, 0.0555, 0.16])
    target = width_targets(widths, edges)
    torch.testing.assert_close(target.sum(dim=1), torch.ones(4, dtype=target.dtype))
    np.testing.assert_allclose(target.numpy() @ centres, widths.numpy(), atol=1e-6)  # expectation = the width
    assert ((target > 0).sum(dim=1) <= 2).all()
    # Half the mass in 3-4 cm, half in 13-15 cm: the median sits between, the Panda's range keeps the narrow half.
    prob = np.zeros((2, len(edges) - 1))
    prob[0, 3] = prob[0, 12] = 0.5
    prob[1, 12] = 1.0
    np.testing.assert_allclose(width_quantile(prob, edges, 0.5), [0.04, 0.14])
    np.testing.assert_allclose(width_fraction(prob, edges, 0.0, 0.075), [0.5, 0.0])
    np.testing.assert_allclose(width_fraction(prob, edges, 0.035, 0.14), [0.5, 0.5])  # half of each bin
    within = width_quantile(prob, edges, 0.5, 0.0, 0.075)
    assert within[0] == pytest.approx(0.035) and np.isnan(within[1])
    # A regressed width fits where it lies in the range.
    w, fit = widths_for_range(np.array([0.05, 0.09]), None, (), 0.0, 0.075)
    np.testing.assert_allclose(w, [0.05, 0.09])
    np.testing.assert_allclose(fit, [1.0, 0.0])


def test_networks_without_width_bins_regress_one_width():
    old = NetworkConfig.from_dict({k: v for k, v in SMALL.as_dict().items() if k != "width_edges"})
    assert old.width_edges == ()
    net = GACGN(old).eval()
    xyz = np.random.default_rng(0).uniform(-0.2, 0.2, (4000, 3)).astype(np.float32) + np.float32([0, 0, 0.8])
    with torch.no_grad():
        out = net(torch.from_numpy(xyz)[None], collate_groupings([group_cloud(xyz, old)]))
    assert "width_logit" not in out and out["width"].shape == (1, 512)


def test_a_run_starts_from_weights_with_another_width_head(trained, tmp_path):
    _, out, _, _ = trained
    regressed = dataclasses.replace(SMALL, width_edges=())
    model = GACGN(regressed)
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    left = initialise_from(out / "weights.pt", model)
    assert left == ["stage_two.1.bias", "stage_two.1.weight"]  # the head whose outputs differ
    source = torch.load(out / "weights.pt", weights_only=True)["state_dict"]
    torch.testing.assert_close(model.state_dict()["sa.0.mlp.layers.0.weight"], source["sa.0.mlp.layers.0.weight"])
    torch.testing.assert_close(model.state_dict()["stage_two.1.weight"], fresh["stage_two.1.weight"])
    with pytest.raises(FileNotFoundError, match="init_from"):
        initialise_from(tmp_path / "missing.pt", model)


def test_train_cli_regressed_width_run_started_from_another(trained, tmp_path):
    """gacgn-train grasp --no-width-bins --init-from: the two-stage recipe of the bundled model's card."""
    from gacgn.training.cli import _started_from, main

    root, out, _, _ = trained
    args = ["grasp", "--data", str(root), "--out", str(tmp_path / "run"), "--max-steps", "1", "--quiet"]
    assert main([*args, "--no-width-bins", "--init-from", str(out / "weights.pt")]) == 0
    blob = torch.load(tmp_path / "run" / "weights.pt", weights_only=True)
    assert NetworkConfig.from_dict(blob["config"]).width_edges == ()
    summary = json.loads((tmp_path / "run" / "validation.json").read_text())
    assert summary["train_config"]["init_from"] == str(out / "weights.pt")
    (line,) = _started_from(str(out / "weights.pt"))
    steps = json.loads((out / "validation.json").read_text())["steps"]
    assert str(out / "weights.pt") in line and f"a run of {steps} steps" in line
    assert _started_from("") == []


def test_learned_backend_asks_whether_the_width_fits_the_gripper(trained):
    _, out, _, _ = trained
    generator = LearnedGraspGenerator(out / "weights.pt")
    edges = generator.config.width_edges
    logits = np.full((1, 2, len(edges) - 1), -30.0)
    logits[0, 0, 3], logits[0, 0, 12] = np.log(0.6), np.log(0.4)  # 3-4 cm (60 %) or 13-15 cm
    logits[0, 1, 12] = 0.0  # 13-15 cm
    prob = torch.softmax(torch.from_numpy(logits), dim=-1).numpy()
    heads = {"width_logit": torch.from_numpy(logits), "width": torch.from_numpy(width_quantile(prob, edges, 0.5))}
    w, fit, _ = generator.widths_for(heads, PRESETS["panda"])
    np.testing.assert_allclose(fit, [0.6, 0.0], atol=1e-6)
    assert w[0] == pytest.approx(0.035) and w[1] == pytest.approx(0.14)  # the narrow mode; the unrestricted median
    generator.fit_threshold = 0.7
    w, fit, _ = generator.widths_for(heads, PRESETS["panda"])
    assert w[0] == pytest.approx(0.03 + 0.01 * 0.5 / 0.6)  # not likely enough: the unrestricted median
    w, fit, _ = generator.widths_for(heads, PRESETS["panda_large"])
    assert fit[1] == pytest.approx(1.0) and w[1] == pytest.approx(0.14)
    # The fingers approach opened to the 90 % quantile within the range, plus the margin on each side.
    generator.fit_threshold = 0.5
    w, fit, opening = generator.widths_for(heads, PRESETS["panda"])
    assert opening[0] == pytest.approx(0.039 + 2 * generator.width_margin) and np.isnan(opening[1])  # too wide: the planner's rule
    w, fit, opening = generator.widths_for(heads, PRESETS["panda_large"])
    assert opening[1] == pytest.approx(min(0.13 + 0.9 * 0.02 + 2 * generator.width_margin, 0.16))


def test_surface_pooling_sees_the_points_along_the_axis_and_old_configs_load():
    net = GACGN(SMALL).eval()
    assert SMALL.surface_radius > 0 and net.surface is not None
    # A flat patch along x: a grasp axis along +x from its edge finds points; one along +z (off the patch) does not.
    x, y = np.meshgrid(np.linspace(0, 0.1, 51), np.linspace(-0.01, 0.01, 11))
    xyz = torch.from_numpy(np.c_[x.ravel(), y.ravel(), np.full(x.size, 0.8)].astype(np.float32))[None]
    contacts = torch.tensor([[[0.0, 0.0, 0.8], [0.0, 0.0, 0.8]]])
    axis = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    _, missing = net.surface_index(xyz, contacts, axis)
    positions = np.asarray(SMALL.cylinder_positions)
    along_x = ~missing[0, 0].reshape(len(positions), -1).numpy().all(axis=1)
    assert along_x[positions <= 0.1].all() and not along_x[positions > 0.1 + SMALL.surface_radius].any()
    assert missing[0, 1].reshape(len(positions), -1)[positions > SMALL.surface_radius].all()
    assert net.surface_features(xyz, contacts, axis).shape == (1, 2, SMALL.surface_channels)
    old = {k: v for k, v in SMALL.as_dict().items() if k != "surface_radius"}
    assert NetworkConfig.from_dict(old).surface_radius == 0.0 and GACGN(NetworkConfig.from_dict(old)).surface is None


def test_grasp_heads_on_a_subset_match_the_full_forward():
    """The backend runs stage two for the target's contacts only: same numbers as for all contacts."""
    net = GACGN(SMALL).eval()
    xyz = np.random.default_rng(1).uniform(-0.2, 0.2, (4000, 3)).astype(np.float32) + np.float32([0, 0, 0.8])
    grouping = collate_groupings([group_cloud(xyz, SMALL)])
    x = torch.from_numpy(xyz)[None]
    with torch.no_grad():
        full = net(x, grouping)
        contacts, feat = net.encode(x, grouping)
        select = torch.tensor([[3, 17, 200, 511]])
        sub = net.grasp_heads(x, contacts, feat, full["baseline"][:, select[0]], select)
    for key in ("width", "width_logit", "approach_logit", "depth"):
        torch.testing.assert_close(sub[key], full[key][:, select[0]], atol=1e-5, rtol=1e-5)


def test_gathered_mlp_matches_the_mlp_of_the_gathered_features():
    """SharedMLP.forward_gathered (first layer's feature part before the gather) gives the MLP of the
    concatenation, in training (BatchNorm statistics of the same rows, same gradients) and in fused eval mode."""
    torch.manual_seed(0)
    mlp = SharedMLP([3 + 8, 16, 4])
    geometry = torch.randn(2, 5, 6, 3)
    features = torch.randn(2, 7, 8, requires_grad=True)
    index = torch.randint(0, 7, (2, 5, 6))
    concat = torch.cat([geometry, gather(features, index)], dim=3)
    for mode in ("train", "eval", "fused"):
        mlp.train(mode == "train")
        if mode == "fused":
            mlp.fuse_batchnorm()
        expected, got = mlp(concat), mlp.forward_gathered(geometry, features, index)
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
        if mode == "train":
            g_expected = torch.autograd.grad(expected.square().sum(), features)[0]
            g_got = torch.autograd.grad(got.square().sum(), features)[0]
            torch.testing.assert_close(g_got, g_expected, atol=1e-5, rtol=1e-5)


def test_panda_label_filter():
    widths = np.array([0.05, 0.1])
    depths = np.array([[0.01, 0.06], [0.01, 0.02]])
    out = restrict_to_gripper(widths, depths, 0.075, 0.046)
    assert np.isfinite(out[0]).tolist() == [True, False] and np.isnan(out[1]).all()


def test_occupancy_training_and_checker(trained, tmp_path):
    from gacgn.planning.occupancy import OccupancyCollisionChecker, gripper_query_points
    from gacgn.training.occupancy import OccupancyTrainConfig
    from gacgn.training.occupancy import train as train_occupancy

    root = trained[0]
    config = OccupancyTrainConfig(max_steps=2, batch_size=2, input_points=2000, queries_per_sample=512, validate_every=2, val_samples=1)
    summary = train_occupancy(root, tmp_path, config=config, progress=False)
    assert summary["steps"] == 2 and 0.0 <= summary["val"]["iou"] <= 1.0 and "iou_occluded" in summary["val"]
    blob = torch.load(tmp_path / "weights.pt", weights_only=True)
    assert 0.0 < blob["threshold"] < 1.0
    checker = OccupancyCollisionChecker(tmp_path / "weights.pt")
    sc = synthetic.table_scene(seed=0, resolution=(120, 90))
    model = checker.encode(sc.points_world, sc.T_world_camera[:3, 3])
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 2, 3] = (0.05, 0.3, 0.6)
    result = model.check(poses, PRESETS["panda"], 0.08)
    assert result.in_collision.shape == (3,) and ((result.score >= 0) & (result.score <= 1)).all()
    q = gripper_query_points(PRESETS["panda"], 0.08)
    lo, hi = PRESETS["panda"].boxes(0.08)[:, 0].min(axis=0), PRESETS["panda"].boxes(0.08)[:, 1].max(axis=0)
    assert (q >= lo - 1e-9).all() and (q <= hi + 1e-9).all() and len(q) > 100


def test_occupancy_cli_takes_the_network_sizes(trained, tmp_path):
    from gacgn.training.cli import main

    root = trained[0]
    argv = ["occupancy", "--data", str(root), "--out", str(tmp_path), "--max-steps", "1", "--batch-size", "1"]
    assert main([*argv, "--hidden", "16", "--decoder-blocks", "1", "--quiet"]) == 0
    config = torch.load(tmp_path / "weights.pt", weights_only=True)["config"]
    assert config["hidden"] == 16 and config["decoder_blocks"] == 1 and config["channels"] == 32
