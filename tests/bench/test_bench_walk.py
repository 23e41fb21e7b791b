"""bench/bench_walk.py on a small scene: every setting of the walk keeps the same grasps, and the module's settings
are restored after it."""

import json
import sys

from gacgn.nets.weights import WEIGHTS_DIR
from gacgn.planning import planner


def test_the_walk_benchmark_runs_and_restores_the_walk(tmp_path):
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import bench_walk

    before = planner.BATCH_ROUNDS, planner.next_batch_size
    out = tmp_path / "walk.json"
    assert bench_walk.main(["--points", "3000", "--repeats", "1", "--out", str(out)]) == 0
    assert (planner.BATCH_ROUNDS, planner.next_batch_size) == before
    result = json.loads(out.read_text())
    assert set(result["walks"]) == {"doubling", "yield-sized", "default"}
    for g in bench_walk.GRIPPERS:
        assert len({result["walks"][s][g]["grasps_sha256"] for s in result["walks"]}) == 1
        assert all(result["walks"][s][g]["p50_ms"] > 0 for s in result["walks"])
