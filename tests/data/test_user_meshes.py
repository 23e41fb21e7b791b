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
