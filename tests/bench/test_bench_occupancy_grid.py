"""bench/bench_occupancy_grid.py on a small scene: the grid's decisions against the decoder's, per gripper, in JSON."""

import json
import sys

from gacgn.nets.weights import WEIGHTS_DIR


def test_the_grid_experiment_compares_every_gripper_with_the_exact_check(tmp_path):
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import bench_occupancy_grid

    out = tmp_path / "grid.json"
    assert bench_occupancy_grid.main(["--points", "3000", "--poses", "20", "--spacings", "0.01", "--margins", "0,0.05",
                                      "--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result["exact_ms"]) == set(bench_occupancy_grid.GRIPPERS)
    assert result["grids"]["0.01"]["corners"] > 1000
    rows = result["rows"]
    assert len(rows) == 3 * 2
    for r in rows:
        assert r["falsely_free"] + r["falsely_colliding"] <= 20 and 0.0 <= r["agree"] <= 1.0
        # Decisions and counts agree: the disagreements are the share not agreeing.
        assert abs((1 - r["agree"]) * 20 - (r["falsely_free"] + r["falsely_colliding"])) < 1e-6
    # A margin only lowers the threshold: it frees no pose the grid without it calls colliding.
    by = {(r["gripper"], r["margin"]): r for r in rows}
    for g in bench_occupancy_grid.GRIPPERS:
        assert by[g, 0.05]["falsely_free"] <= by[g, 0.0]["falsely_free"]
