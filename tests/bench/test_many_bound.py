"""bench/many_bound.py on a small scene: the work of each question (CPU time with one thread per pool) and its bound."""

import json
import sys

from gacgn.nets.weights import WEIGHTS_DIR


def test_the_bound_is_the_work_over_the_cores_and_more_questions_are_more_work(tmp_path):
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import many_bound

    out = tmp_path / "bound.json"
    assert many_bound.main(["--points", "3000", "--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    rows = result["questions"]
    assert set(rows) == {"1 gripper", "3 grippers", "4 targets"}
    for row in rows.values():
        assert row["work_ms"] > 0 and abs(row["bound_ms"] * result["cores"] - row["work_ms"]) < 1e-6
        # one thread per pool: at most two threads work at once (the call's lane and the encodings beside the network)
        assert row["work_ms"] <= 2.0 * row["one_thread_wall_ms"]
    assert rows["3 grippers"]["work_ms"] > rows["1 gripper"]["work_ms"] and rows["4 targets"]["work_ms"] > rows["1 gripper"]["work_ms"]
    assert rows["3 grippers"]["target_ratio"] == 1.4 and rows["4 targets"]["target_ratio"] == 1.5
