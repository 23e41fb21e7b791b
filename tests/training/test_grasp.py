"""Training the grasp network (gacgn.training.grasp) on a tiny dataset made on the fly: steps, resume, the CLI,
and the learned backend serving the resulting weights."""

import dataclasses
import json
import pathlib

import numpy as np
import pytest
import torch

from gacgn.core.files import read_jsonl
from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.nets.grasp_network import (
    GACGN,
    NetworkConfig,
    width_quantile,
)
from gacgn.planning.collision import PointCloudCollisionChecker
from gacgn.planning.learned import LearnedGraspGenerator
from gacgn.planning.planner import PlanOptions, Scene, plan_grasps
from gacgn.training.grasp import TrainConfig, initialise_from, restrict_to_gripper, train
from tests.training.conftest import SMALL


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
    """As after a kill: a record past the checkpoint (step 3) and a torn line; the resumed run's metrics are an
    uninterrupted run's."""
    root, out, config, _ = trained
    with (out / "metrics.jsonl").open("a") as f:
        f.write(json.dumps({"step": 4, "total": 9.0}) + "\n" + '{"step": 5, "tot')
    with pytest.warns(UserWarning, match="torn line"):
        summary = train(root, out, SMALL, dataclasses.replace(config, max_steps=5), progress=False)
    assert summary["steps"] == 5
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]


def test_loss_plot_skips_a_torn_line(trained, tmp_path):
    """The loss curves of a metrics.jsonl that a kill tore (its last line half-written) are drawn from the rest."""
    from gacgn.training.grasp import plot_losses

    _, out, _, _ = trained
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text((out / "metrics.jsonl").read_text() + '{"step": 9, "tot')
    with pytest.warns(UserWarning, match="torn line"):
        plot_losses(metrics, tmp_path / "loss.png")
    assert (tmp_path / "loss.png").stat().st_size > 5000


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
    generator = LearnedGraspGenerator(out / "weights.pt", runtime="eager")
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
    from gacgn.nets.weights import sha256_of

    assert summary["init_from_sha256"] == sha256_of(out / "weights.pt"), "the file it started from, even if replaced later"
    (line,) = _started_from(str(out / "weights.pt"), summary["init_from_sha256"])
    assert f"sha256 {summary['init_from_sha256'][:12]}" in line
    steps = json.loads((out / "validation.json").read_text())["steps"]
    assert str(out / "weights.pt") in line and f"a run of {steps} steps" in line
    assert _started_from("") == []


def test_learned_backend_asks_whether_the_width_fits_the_gripper(trained):
    _, out, _, _ = trained
    generator = LearnedGraspGenerator(out / "weights.pt", runtime="eager")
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
    # The fingers must clear the 90 % quantile within the range (the planner adds its opening margin on each side).
    generator.fit_threshold = 0.5
    w, fit, opening = generator.widths_for(heads, PRESETS["panda"])
    assert opening[0] == pytest.approx(0.039) and np.isnan(opening[1])  # too wide: the planner's rule
    w, fit, opening = generator.widths_for(heads, PRESETS["panda_large"])
    assert opening[1] == pytest.approx(0.13 + 0.9 * 0.02)


def test_panda_label_filter():
    widths = np.array([0.05, 0.1])
    depths = np.array([[0.01, 0.06], [0.01, 0.02]])
    out = restrict_to_gripper(widths, depths, 0.075, 0.046)
    assert np.isfinite(out[0]).tolist() == [True, False] and np.isnan(out[1]).all()


def test_samples_carry_label_quality_and_the_confidence_learns_it(trained):
    """The dataset made on the fly stores each labelled point's quality; prepare_sample hands it to the loss, whose
    confidence target on a positive is quality_floor + (1 - quality_floor) x that quality (1 with quality_target off)."""
    from gacgn.data.samples import load_sample, sample_paths
    from gacgn.training.grasp import TrainConfig, collate, losses, prepare_sample

    root = trained[0]
    path = sample_paths(root, "train")[0]
    sample = load_sample(path)
    assert len(sample.grasp_quality) == len(sample.grasp_index) > 0
    assert 0.0 <= sample.grasp_quality.min() and sample.grasp_quality.max() <= 1.0 and sample.grasp_quality.std() > 0
    with_quality = prepare_sample(path, SMALL, TrainConfig(), np.random.default_rng(0), augment=False)
    without = prepare_sample(path, SMALL, TrainConfig(quality_target=False), np.random.default_rng(0), augment=False)
    pos = with_quality["positive"]
    assert pos.any() and np.all(with_quality["quality"][~pos] == 0.0) and np.all(without["quality"][pos] == 1.0)
    np.testing.assert_array_less(with_quality["quality"][pos], 1.0 + 1e-6)
    batch = collate([with_quality])
    C = pos.shape[0]
    floor = TrainConfig().quality_floor
    target = np.where(pos, floor + (1 - floor) * with_quality["quality"], 0.0)
    as_quality = torch.logit(torch.from_numpy(np.clip(target, 1e-3, 1 - 1e-3)))[None]
    as_certain = torch.logit(torch.from_numpy(np.where(pos, 1 - 1e-3, 1e-3)))[None]
    K = batch.depth.shape[2]
    rest = {"baseline": batch.baseline, "width": batch.width, "approach_logit": torch.zeros(1, C, K), "depth": batch.depth}
    conf = lambda logits, b: losses({"confidence_logit": logits, **rest}, b, topk=C)["confidence"]  # noqa: E731
    # with qualities the best confidence is the quality; without them, certainty on every positive
    assert conf(as_quality, batch) < conf(as_certain, batch)
    ones = dataclasses.replace(batch, quality=None)
    assert conf(as_certain, ones) < conf(as_quality, ones)


def test_evaluate_cli_scores_weights_on_held_out_samples(trained, tmp_path, capsys):
    """gacgn-train evaluate: the same metrics as the end of training, for any weights file, into JSON."""
    import json

    from gacgn.training import cli

    root, out, _, _ = trained
    target = tmp_path / "m.json"
    assert cli.main(["evaluate", "--weights", str(out / "weights.pt"), "--data", str(root), "--samples", "2", "--out", str(target)]) == 0
    result = json.loads(target.read_text())
    assert len(result["sha256"]) == 64
    assert "val" in result and "test" not in result  # six scenes: train and val only
    for split in ("val",):
        m = result[split]
        assert m["samples"] == 2 and 0.0 <= m["top50_quality"] <= m["top50_precision"] <= 1.0
    assert cli.main(["evaluate", "--weights", str(tmp_path / "none.pt"), "--data", str(root)]) == 2
    assert "--weights" in capsys.readouterr().err
    assert cli.main(["evaluate", "--weights", str(out / "weights.pt"), "--data", str(root), "--label-filter", "nope"]) == 2
    assert "--label-filter" in capsys.readouterr().err


def test_hardest_points_are_the_mispredicted_ones_not_the_soft_targets():
    """confidence_loss ranks points by KL, not BCE: positives predicted at their soft target cost nothing, so the top-k
    goes to a negative scored high (with plain BCE their entropy, about 0.69 at 0.5, would outrank it)."""
    from gacgn.training.grasp import confidence_loss, confidence_targets

    positive = torch.tensor([[True, True, True, False, False]])
    quality = torch.tensor([[0.0, 0.4, 1.0, 0.0, 0.0]])
    target = confidence_targets(positive, quality, 0.5)
    torch.testing.assert_close(target, torch.tensor([[0.5, 0.7, 1.0, 0.0, 0.0]]))
    perfect = torch.logit(target.clamp(1e-4, 1 - 1e-4))
    assert confidence_loss(perfect, target, topk=2) < 1e-3
    logit = perfect.clone().requires_grad_(True)
    wrong = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.5]])  # the last negative scored high: its logit raised by 12
    loss = confidence_loss(logit + wrong * 8.0, target, topk=1)
    loss.backward()
    assert logit.grad[0, 4] > 0 and torch.allclose(logit.grad[0, :3], torch.zeros(3), atol=1e-3)


def test_a_killed_training_resumes_to_the_uninterrupted_result(trained, tmp_path):
    """SIGKILL mid-way (after a checkpoint, steps left to run), then resume: the same weights and metrics
    as a run that was never interrupted (batches drawn per step, the learning rate by step when time is ample)."""
    import signal
    import subprocess
    import sys
    import time

    root, _, _, _ = trained
    config = TrainConfig(max_steps=8, minutes=1000, validate_every=100, val_samples=1, checkpoint_every=2)
    whole = train(root, tmp_path / "whole", SMALL, config, progress=False)
    killed = tmp_path / "killed"
    code = ("import pathlib; from gacgn.training.grasp import TrainConfig, train; from tests.training.conftest import SMALL; "
            f"train(pathlib.Path({str(root)!r}), pathlib.Path({str(killed)!r}), SMALL, TrainConfig(max_steps=8, minutes=1000, "
            "validate_every=100, val_samples=1, checkpoint_every=2), progress=False)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(pathlib.Path(__file__).resolve().parents[2]))
    metrics = killed / "metrics.jsonl"
    end = time.monotonic() + 300
    while time.monotonic() < end and not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (killed / "checkpoint.pt").exists() and not (killed / "weights.pt").exists()
    resumed = train(root, killed, SMALL, config, progress=False)
    assert resumed["steps"] == whole["steps"] == 8
    a, b = (torch.load(d / "weights.pt", weights_only=True)["state_dict"] for d in (tmp_path / "whole", killed))
    assert all(torch.equal(a[k], b[k]) for k in a), "the same weights"
    rows = [[(r["step"], r["total"]) for r in read_jsonl(d / "metrics.jsonl")] for d in (tmp_path / "whole", killed)]
    assert rows[0] == rows[1] and [s for s, _ in rows[0]] == list(range(1, 9))
