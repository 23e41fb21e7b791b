"""bench/bench_neighbours.py on a small scene: it records the request's k-nearest queries, replays them on each
library (pykdtree on one thread and on the cores) with equal answers, and times whole calls with the same grasps on each."""

import json
import sys

from gacgn.core import neighbours
from gacgn.nets.weights import WEIGHTS_DIR


def test_the_neighbour_benchmark_runs_and_leaves_the_index_as_it_was(tmp_path):
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import bench_neighbours

    query = neighbours.NeighbourIndex.query
    out = tmp_path / "neighbours.json"
    assert bench_neighbours.main(["--points", "3000", "--repeats", "1", "--out", str(out)]) == 0
    assert neighbours.NeighbourIndex.query is query and neighbours.query_threads() == 1  # the swaps are undone
    result = json.loads(out.read_text())
    assert {"ball_query", "surface_index"} <= set(result["sites"])
    for site in result["sites"].values():
        assert site["calls"] >= 1 and site["queries"] >= 1
        assert {"ckdtree 1 worker", "ckdtree all cores", "pykdtree 1 thread", "pykdtree cores"} <= set(site)
    assert set(result["calls"]) == {"1 gripper", "3 grippers", "4 targets"}
    assert all(set(by) == {"ckdtree as before", "pykdtree 1 thread", "pykdtree cores"} for by in result["calls"].values())
    assert len(result["grasps"]["3 grippers"]) == 3 and len(result["grasps"]["4 targets"]) == 4
