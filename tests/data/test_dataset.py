"""A tiny dataset made on the fly: generation, resume, loading, stats and the sample drawing."""

import dataclasses
import json
import pathlib

import numpy as np
import pytest

from gacgn.core.grippers import PRESETS
from gacgn.data import cli as datagen_cli
from gacgn.data.dataset import DatasetConfig, generate
from gacgn.data.labels import GraspLabels, LabelConfig
from gacgn.data.physics import PhysicsConfig
from gacgn.data.samples import load_sample, sample_paths
from gacgn.data.scenes import CameraConfig

TINY = DatasetConfig(
    scenes=3,
    views=2,
    num_points=4000,
    object_limit=9,
    random_objects=3,
    labels=LabelConfig(num_pairs=1500),
    physics=PhysicsConfig(samples=6),
    camera=dataclasses.replace(CameraConfig(), width=200, height=150, fx=170.0, fy=170.0),
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    manifest = generate(root, TINY, workers=2, progress=False)
    return root, manifest


def test_manifest_counts(tiny):
    root, manifest = tiny
    assert manifest["status"] == "complete" and manifest["version"]
    counts = manifest["objects"]
    assert counts["total"] == counts["ok"] + counts["rejected"] + counts["unused"] == 9
    drawn = {o for path in (root / "scenes").glob("*.json") for o in json.loads(path.read_text()).get("objects", [])}
    assert drawn and counts["ok"] >= len(drawn)  # labelled lazily: the objects the scenes drew (in some attempt), not the whole pool
    statuses = {r["object_id"]: r["status"] for r in json.loads((root / "objects.json").read_text())}
    assert all(statuses[o] == "ok" for o in drawn)
    assert {p.stem for p in (root / "objects").glob("*.npz")} == {o for o, st in statuses.items() if st == "ok"}
    assert sum(manifest["samples"].values()) == len(list(root.glob("samples/*/*.npz"))) > 0
    assert json.loads((root / "manifest.json").read_text())["samples"] == manifest["samples"]
    records = [r for r in json.loads((root / "objects.json").read_text()) if r["status"] == "ok"]
    # the shake test ran on every object; its failed pairs are the only ones dropped
    assert all(1500 - 6 <= r["pairs"] <= 1500 and r["physics"]["executed"] + r["physics"]["blocked"] == 6 for r in records)
    overall = manifest["physics"]["overall"]
    assert overall["executed"] == sum(r["physics"]["executed"] for r in records) > 0
    assert overall["held"] == sum(r["physics"]["held"] for r in records)
    assert sum(b["executed"] for b in manifest["physics"]["quality_bins"]) == overall["executed"]


def test_samples_learn_the_labels_hold_probability(tiny):
    """A checked object's labels carry hold probabilities, and a sample's label qualities are those probabilities
    (what the network's confidence learns), not the pad quality."""
    root, _ = tiny
    labels = {p.stem: GraspLabels.load(p) for p in (root / "objects").glob("*.npz")}
    assert labels and all(lab.physics is not None and (lab.physics > 0).all() for lab in labels.values())
    known = np.unique(np.concatenate([lab.physics.astype(np.float16) for lab in labels.values()]))
    for split in ("train", "val", "test"):
        for path in sample_paths(root, split)[:2]:
            q = load_sample(path).grasp_quality.astype(np.float16)
            assert np.isin(q, known).all()


def test_samples_hold_labels_in_the_camera_frame(tiny):
    root, _ = tiny
    path = next(p for split in ("train", "val", "test") for p in sample_paths(root, split))
    s = load_sample(path)
    assert s.points.shape == (4000, 3) and s.points.dtype == np.float32
    assert (s.points[:, 2] > 0).all(), "camera frame: points in front of the camera"
    positive, b, w, d = s.dense_grasp_labels()
    assert positive.sum() > 0
    assert np.all(s.segmentation[positive] > 0), "labels sit on objects, never on the table"
    np.testing.assert_allclose(np.linalg.norm(b[positive], axis=1), 1.0, atol=2e-3)
    assert np.all(np.isfinite(d[positive]).any(axis=1)), "every labelled point has a valid approach"
    assert (w[positive] > 0).all() and (w[positive] <= 0.25).all()
    # Occupancy: the table below z = 0 in the world frame is occupied, the air high above is not.
    world = s.occupancy_points @ s.T_world_camera[:3, :3].T + s.T_world_camera[:3, 3]
    assert s.occupancy[(world[:, 2] < -0.005) & (np.abs(world[:, :2]) < 0.3).all(axis=1)].all()
    assert not s.occupancy[world[:, 2] > 0.34].any()
    assert 0.0 < s.occupancy.mean() < 1.0


def test_resume_keeps_finished_work(tiny):
    root, manifest = tiny
    before = {p: p.stat().st_mtime_ns for p in root.glob("samples/*/*.npz")}
    (root / "scenes" / "s00001.json").unlink()
    split = next(p.parent for p in before)
    stale = split / ".s00001_v00.npz.123.abcd1234.tmp.npz"  # what a worker killed mid-write leaves
    stale.write_bytes(b"\0" * 4096)
    again = generate(root, TINY, workers=1, progress=False)
    assert again["samples"] == manifest["samples"]
    assert not stale.exists(), "swept at the start"
    assert again["bytes"] == sum(p.stat().st_size for p in root.rglob("*.npz")), "and never counted"
    after = {p: p.stat().st_mtime_ns for p in root.glob("samples/*/*.npz")}
    untouched = [p for p in before if "s00001" not in p.name]
    assert all(before[p] == after[p] for p in untouched), "only the unfinished scene was redone"


def test_other_configuration_refuses_the_folder(tiny):
    root, _ = tiny
    with pytest.raises(ValueError, match="another configuration"):
        generate(root, dataclasses.replace(TINY, seed=5), workers=1, progress=False)


def test_stats_and_show_write_pngs(tiny, tmp_path):
    root, _ = tiny
    assert datagen_cli.main(["stats", str(root), "--out", str(tmp_path / "stats.png")]) == 0
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["width_percentiles_m"]["99"] > PRESETS["panda"].max_width, "labels go beyond the Panda's width"
    assert (tmp_path / "stats.png").stat().st_size > 10_000
    sample = next(p for split in ("train", "val", "test") for p in sample_paths(root, split))
    assert datagen_cli.main(["show", str(sample), "--out", str(tmp_path / "show.png")]) == 0
    assert (tmp_path / "show.png").stat().st_size > 10_000


def test_empty_scene_is_skipped_with_a_message(tmp_path):
    from gacgn.data import dataset

    dataset._init_worker(str(tmp_path), TINY)
    (tmp_path / "scenes").mkdir()
    record = dataset.scene_task((0, []))
    assert record["status"] == "empty" and "empty scene" in record["failures"][0]


def test_camera_that_sees_no_object_is_skipped(tmp_path):
    from gacgn.data import dataset, objects
    from gacgn.data.scene_labels import SceneGraspLabels
    from gacgn.data.scenes import SettledScene

    model = objects.build_with_mass(next(s for s in objects.library() if s.category == "can"))
    pose = np.eye(4)
    pose[:3, 3] = (3.0, 3.0, 0.1)  # far outside every camera's view
    settled = SettledScene((model,), pose[None])
    empty = SceneGraspLabels(np.zeros(0, np.int16), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 12)), np.zeros(0))
    sample, reason = dataset._render_view(settled, settled.posed_meshes(), empty, TINY, np.random.default_rng(0))
    assert sample is None and "sees no object" in reason


def test_generation_is_reproducible(tiny, tmp_path):
    root, _ = tiny
    config = dataclasses.replace(TINY, scenes=1, views=1)
    a = generate(tmp_path / "a", config, workers=1, progress=False)
    b = generate(tmp_path / "b", config, workers=2, progress=False)
    assert a["samples"] == b["samples"]
    for path in (tmp_path / "a").glob("samples/*/*.npz"):
        x, y = load_sample(path), load_sample(tmp_path / "b" / path.relative_to(tmp_path / "a"))
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.grasp_index, y.grasp_index)
        np.testing.assert_array_equal(x.occupancy, y.occupancy)


def test_samples_read_without_the_simulator():
    """Training reads samples through gacgn.data.samples, which needs no pybullet."""
    import subprocess
    import sys

    code = "import sys, gacgn.data.samples, gacgn.training.grasp; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_a_killed_generation_resumes_to_the_uninterrupted_dataset(tiny, tmp_path):
    """SIGKILL a generation once its first sample is written, then resume: the same samples as a run never
    interrupted (the `tiny` fixture's), no temporaries left, the manifest complete."""
    import signal
    import subprocess
    import sys
    import time

    root, manifest = tiny
    killed = tmp_path / "killed"
    code = ("import pathlib; from gacgn.data.dataset import generate; from tests.data.test_dataset import TINY; "
            f"generate(pathlib.Path({str(killed)!r}), TINY, workers=2, progress=False)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(pathlib.Path(__file__).resolve().parents[2]))
    end = time.monotonic() + 600
    while time.monotonic() < end and not list(killed.glob("samples/*/s*_v*.npz")) and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "still running when killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    again = generate(killed, TINY, workers=2, progress=False)
    assert again["status"] == "complete" and again["samples"] == manifest["samples"]
    assert not [p for p in killed.rglob(".*") if p.is_file() and ".tmp" in p.name]
    names = sorted(p.relative_to(root) for p in root.glob("samples/*/*.npz"))
    assert names == sorted(p.relative_to(killed) for p in killed.glob("samples/*/*.npz"))
    for name in names:
        x, y = load_sample(root / name), load_sample(killed / name)
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.grasp_index, y.grasp_index)
