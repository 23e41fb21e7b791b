"""bench/eval_widths.py on the bundled backends."""

from gacgn.nets.weights import WEIGHTS_DIR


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


def test_fit_threshold_sweep_trades_precision_for_recall(tmp_path):
    """--fit-thresholds: the same candidates under each threshold; a lower one keeps more and recalls more."""
    import json
    import sys

    import pytest

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import eval_widths

    out = tmp_path / "w.json"
    assert eval_widths.main(["--scenes", "1", "--backends", "gacgn", "--fit-thresholds", "0.2,0.6", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["backends"]
    low, high = results["gacgn@0.2"], results["gacgn@0.6"]
    assert low["candidates"] == high["candidates"] and low["mae_m"] == high["mae_m"]
    assert len(low["weights_sha256"]) == 64
    assert low["panda_kept_predicted"] > high["panda_kept_predicted"]
    assert low["panda_recall"] > high["panda_recall"]
    with pytest.raises(SystemExit):
        eval_widths.main(["--scenes", "1", "--fit-thresholds", "0,0.5", "--out", str(out)])
    with pytest.raises(SystemExit):
        eval_widths.main(["--scenes", "1", "--weights-dir", str(tmp_path / "none"), "--out", str(out)])


def test_a_killed_writers_temporary_is_not_read_as_a_sample(tmp_path):
    """--data: the half-written temporaries a killed generation leaves are not samples."""
    import sys

    import pytest

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import eval_widths

    from gacgn.core.files import temporary_sibling

    folder = tmp_path / "samples" / "test"
    folder.mkdir(parents=True)
    temporary_sibling(folder / "s00000_v00.npz", suffix=".npz").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(SystemExit, match="no samples"):
        list(eval_widths.dataset_targets(tmp_path, "test", 10))
