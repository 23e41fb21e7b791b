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
