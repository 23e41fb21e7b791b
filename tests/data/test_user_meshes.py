"""The user's own meshes (gacgn.data.user_meshes) and the benchmark on them (`gacgn-sim-eval run --objects DIR`)."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from gacgn.data.user_meshes import build_object, folder_objects


@pytest.fixture(scope="module")
def mesh_folder(tmp_path_factory) -> pathlib.Path:
    """Meshes in millimetres, as CAD exports them: three usable ones, one too large, one unreadable."""
    d = tmp_path_factory.mktemp("meshes")
    trimesh.creation.box((40, 60, 100)).export(d / "box.stl")
    trimesh.creation.cylinder(radius=30, height=90, sections=24).export(d / "can.ply")
    ell = trimesh.boolean.union([trimesh.creation.box((60, 20, 20)), trimesh.creation.box((20, 20, 60), transform=trimesh.transformations.translation_matrix((20, 0, 20)))], engine="manifold")
    ell.export(d / "ell.obj")
    trimesh.creation.box((900, 900, 900)).export(d / "huge.stl")
    (d / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    return d


def test_folder_objects_scale_decompose_and_skip(mesh_folder, tmp_path):
    specs, skipped = folder_objects([mesh_folder], 0.001, tmp_path)
    assert [s.object_id for s in specs] == ["mesh_box", "mesh_can", "mesh_ell"]
    assert set(skipped) == {str(mesh_folder / "huge.stl"), str(mesh_folder / "broken.obj")}
    assert "outside" in skipped[str(mesh_folder / "huge.stl")] and "cannot be read" in skipped[str(mesh_folder / "broken.obj")]
    assert all(s.split == "test" and s.source == "mesh" and 0 < s.mass <= 1.0 for s in specs)
    box = build_object(specs[0], tmp_path)
    np.testing.assert_allclose(sorted(box.mesh.extents), [0.04, 0.06, 0.1], atol=1e-9)  # metres, centred
    np.testing.assert_allclose(box.mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
    assert box.mesh.is_watertight
    ell = build_object(specs[2], tmp_path)
    assert len(ell.pieces) >= 2, "CoACD splits the L into convex pieces"
    assert all(p.is_convex for p in ell.pieces)
    # The pieces cover the label mesh: every surface point lies in (or on) some piece.
    pts = ell.mesh.sample(200, seed=0) * 0.98
    inside = np.zeros(len(pts), bool)
    for piece in ell.pieces:
        inside |= piece.contains(pts) | (np.abs(trimesh.proximity.signed_distance(piece, pts)) < 3e-3)
    assert inside.mean() > 0.95
    cached = sorted((tmp_path / "pieces").glob("*.npz"))
    assert len(cached) == 3
    again = folder_objects([mesh_folder], 0.001, tmp_path)[0]  # from the cache: same ids and pieces
    assert [s.params["hash"] for s in again] == [s.params["hash"] for s in specs]
    assert sorted((tmp_path / "pieces").glob("*.npz")) == cached


def test_bad_scale_is_refused(mesh_folder, tmp_path):
    with pytest.raises(ValueError, match="object scale"):
        folder_objects([mesh_folder], -1.0, tmp_path)


@pytest.mark.slow
def test_benchmark_runs_on_a_mesh_folder(mesh_folder, tmp_path, eval_server):
    out = tmp_path / "run"
    cli = [sys.executable, "-m", "gacgn_sim_eval.cli", "run", "--server", f"127.0.0.1:{eval_server.port}", "--out", str(out),
           "--objects", str(mesh_folder), "--object-scale", "0.001", "--trials", "2", "--grippers", "panda_large",
           "--methods", "labels_con,geometric", "--workers", "1", "--quiet"]
    done = subprocess.run(cli, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    ok = [r for r in records if r["status"] == "ok"]
    assert len({r["trial"] for r in ok}) == 2 and not [r for r in records if r["status"] == "error"]
    assert all(o.startswith("mesh_") for r in records for o in r["objects"])
    report = (out / "report.md").read_text()
    assert "## Meshes skipped" in report and "huge.stl" in report and "objects_dir" in report


def test_dataset_from_a_mesh_folder(mesh_folder, tmp_path):
    """`gacgn-data generate --objects DIR --no-library`: the user's meshes (mm) make labelled scenes,
    each mesh in the split of its id; the unusable ones are listed with their reason."""
    import dataclasses

    from gacgn.data.dataset import DatasetConfig, generate
    from gacgn.data.labels import GraspLabels, LabelConfig
    from gacgn.data.physics import PhysicsConfig
    from gacgn.data.samples import load_sample, sample_paths
    from gacgn.data.scenes import CameraConfig

    config = DatasetConfig(
        scenes=2, views=1, num_points=3000, objects=(str(mesh_folder),), object_scale=0.001, library_objects=False,
        labels=LabelConfig(num_pairs=800), physics=PhysicsConfig(samples=5),
        camera=dataclasses.replace(CameraConfig(), width=160, height=120, fx=136.0, fy=136.0),
    )
    root = tmp_path / "mine"
    manifest = generate(root, config, workers=1, progress=False)
    records = {r["object_id"]: r for r in json.loads((root / "objects.json").read_text())}
    assert set(records) == {"mesh_box", "mesh_can", "mesh_ell"}
    assert all(r["status"] == "ok" and r["split"] == "train" and r["source"] == "mesh" for r in records.values())
    box = GraspLabels.load(root / "objects" / "mesh_box.npz")
    assert 800 - 5 <= len(box) <= 800 and box.physics is not None  # the shake test's failed pairs dropped
    assert manifest["objects"]["categories"] == {"mesh": 3}
    skipped = json.loads((root / "failures_meshes.json").read_text())
    assert set(skipped) == {str(mesh_folder / "huge.stl"), str(mesh_folder / "broken.obj")}
    paths = sample_paths(root, "train")
    assert paths, manifest
    sample = load_sample(paths[0])
    assert sample.points.shape[1] == 3 and (sample.grasp_widths[np.isfinite(sample.grasp_widths)] > 0).all()


def test_dataset_cli_refuses_bad_object_arguments(tmp_path, capsys):
    from gacgn.data import cli

    assert cli.main(["generate", "--out", str(tmp_path / "x"), "--objects", str(tmp_path / "nowhere")]) == 2
    assert "--objects" in capsys.readouterr().err
    assert cli.main(["generate", "--out", str(tmp_path / "x"), "--no-library"]) == 2
    assert "--no-library" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["generate", "--out", str(tmp_path / "y"), "--objects", str(empty), "--no-library", "--quiet"]) == 2
    assert "no usable mesh" in capsys.readouterr().err
