"""The request's k-nearest queries on pykdtree (gacgn.core.neighbours, what the planner uses) against scipy's cKDTree.

Usage: python bench/bench_neighbours.py [--points 20000] [--repeats 10] [--out FILE]

Records every k-nearest query of in-process plan_many calls (the bench scene of bench/bench_service.py: 20,000
points, the Panda on target 0 moved by dx -0.15 m, dy -0.15 m and 30 deg; then three grippers; then four targets),
grouped by the function that asked (the network's groupings, cylinders and surface pooling, the moved target's
test, normals, ...; the observed-point test counts on voxel buckets, gacgn.core.box_points, and asks no tree), then replays them with each index side by side, interleaved, with their
builds: cKDTree with one worker and with `workers=-1` (the cores), and pykdtree on one OpenMP thread (the default,
gacgn.core.neighbours.query_threads) and on the cores; `x` is pykdtree's time on one thread over the better cKDTree.
Checks that the answers have the same distances. Then the whole in-process calls with the index's queries on
cKDTree as before (the cores as workers for the network's ball queries and surface pooling, one for the others)
and on pykdtree with one thread and with the cores, interleaved; asserts the same number of grasps. Writes JSON.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import time
from collections import defaultdict

import numpy as np
from scipy.spatial import cKDTree

from gacgn.core import neighbours
from gacgn.core.files import write_json_atomic
from gacgn.nets.weights import read_checksums
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import PlanOptions, plan_many
from gacgn_sim_eval.runner import git_state

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_many import in_process_questions  # noqa: E402
from bench_service import bench_scene, bench_targets, percentiles  # noqa: E402

_PYKDTREE_QUERY = neighbours.NeighbourIndex.query


CORES = os.cpu_count() or 1

NETWORK_SITES = ("ball_query", "surface_index")
"""The functions whose queries ran on cKDTree's `workers=-1` before; the others ran on one worker."""


def _ckdtree_query(self: neighbours.NeighbourIndex, x: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf):
    """NeighbourIndex.query as it ran before: on a cKDTree of the same points (built once per index), with the
    cores as workers for the network's queries and one worker for the others."""
    tree = self.__dict__.get("_bench_ckdtree")
    if tree is None:
        tree = self.__dict__["_bench_ckdtree"] = cKDTree(self.data, balanced_tree=False, compact_nodes=False)
    workers = -1 if sys._getframe(1).f_code.co_name in NETWORK_SITES else 1
    return tree.query(np.asarray(x, np.float64), k=k, distance_upper_bound=distance_upper_bound, workers=workers)


def record_queries(run) -> dict[str, list[tuple[np.ndarray, np.ndarray, int, float]]]:
    """Every NeighbourIndex.query made by run(): per asking function, (points, queries, k, bound)."""
    calls: dict[str, list] = defaultdict(list)

    def recording(self, x, k=1, distance_upper_bound=np.inf):
        calls[sys._getframe(1).f_code.co_name].append((self.data, np.array(x, np.float64), k, float(distance_upper_bound)))
        return _PYKDTREE_QUERY(self, x, k, distance_upper_bound)

    neighbours.NeighbourIndex.query = recording
    try:
        run()
    finally:
        neighbours.NeighbourIndex.query = _PYKDTREE_QUERY
    return calls


def replay(calls: list[tuple[np.ndarray, np.ndarray, int, float]], repeats: int) -> dict[str, dict[str, float]]:
    """p50 ms (build + queries) of one site's recorded calls on each index, interleaved; asserts equal distances."""
    trees = {
        "ckdtree 1 worker": lambda d: (lambda x, k, b, t=cKDTree(d, balanced_tree=False, compact_nodes=False): t.query(x, k=k, distance_upper_bound=b)),
        "ckdtree all cores": lambda d: (lambda x, k, b, t=cKDTree(d, balanced_tree=False, compact_nodes=False): t.query(x, k=k, distance_upper_bound=b, workers=-1)),
        "pykdtree 1 thread": lambda d: (lambda x, k, b, t=neighbours.NeighbourIndex(d): _PYKDTREE_QUERY(t, x, k, b)),
        "pykdtree cores": lambda d: (lambda x, k, b, t=neighbours.NeighbourIndex(d): _PYKDTREE_QUERY(t, x, k, b)),
    }
    builds: dict[int, object] = {}
    times: dict[str, list[float]] = {name: [] for name in trees}
    for repeat in range(repeats + 1):
        for name, make in trees.items():
            neighbours.set_query_threads(CORES if name == "pykdtree cores" else 1)
            t0 = time.perf_counter()
            for data, _, _, _ in calls:
                if id(data) not in builds:  # each index once per point set, as the planner builds them
                    builds[id(data)] = make(data)
            answers = [builds[id(data)](x, k, bound)[0] for data, x, k, bound in calls]
            if repeat:
                times[name].append(time.perf_counter() - t0)
            builds.clear()
            if name == "ckdtree 1 worker":
                reference = answers
            else:
                for a, b in zip(answers, reference, strict=True):
                    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    return {name: percentiles(t) for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/neighbours.json"))
    args = parser.parse_args(argv)

    sc, keep = bench_scene(args.points)
    points, camera = sc.points_world[keep], sc.T_world_camera[:3, 3]
    masks, moves = bench_targets(sc, keep)
    registry = default_registry("gacgn")
    generator, checker = registry.backend("gacgn"), registry.checker("")
    options = PlanOptions(max_grasps=20, seed=0)
    questions = in_process_questions(masks, moves)

    def call(name: str):
        targets, gs = questions[name]
        return plan_many(points, camera, targets, gs, generator, checker, options)

    call("1 gripper")  # warm-up (compiled runtimes, caches)
    sites = record_queries(lambda: call("1 gripper"))
    per_site = {site: {"calls": len(calls), "queries": int(sum(len(c[1].reshape(-1, c[0].shape[1])) for c in calls)), **replay(calls, args.repeats)}
                for site, calls in sorted(sites.items())}

    libraries = {"ckdtree as before": (_ckdtree_query, 1), "pykdtree 1 thread": (_PYKDTREE_QUERY, 1),
                 "pykdtree cores": (_PYKDTREE_QUERY, CORES)}
    times: dict[str, dict[str, list[float]]] = {q: {lib: [] for lib in libraries} for q in questions}
    answers: dict = {}
    try:
        for repeat in range(args.repeats + 1):
            for q in questions:
                for lib, (query, threads) in libraries.items():
                    neighbours.NeighbourIndex.query = query
                    neighbours.set_query_threads(threads)
                    t0 = time.perf_counter()
                    many = call(q)
                    if repeat:
                        times[q][lib].append(time.perf_counter() - t0)
                    answers[q, lib] = [len(p.grasps) for row in many.plans for p in row]
                assert answers[q, "pykdtree 1 thread"] == answers[q, "pykdtree cores"] == answers[q, "ckdtree as before"], (q, answers)
    finally:
        neighbours.NeighbourIndex.query = _PYKDTREE_QUERY
        neighbours.set_query_threads(1)
    calls = {q: {lib: percentiles(t) for lib, t in by.items()} for q, by in times.items()}

    commit, dirty = git_state()
    weights = pathlib.Path(__file__).resolve().parents[1] / "gacgn" / "weights"
    result = {"benchmark": "k-nearest queries of a request: pykdtree against cKDTree", "commit": commit, "dirty": dirty,
              "models": read_checksums(weights), "points": args.points, "repeats": args.repeats,
              "cores": CORES, "sites": per_site, "calls": calls,
              "grasps": {q: answers[q, "pykdtree 1 thread"] for q in questions},
              "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}}
    print(f"k-nearest queries of one Panda pick-and-place request ({args.points} points), p50 ms of each site's calls "
          f"with their builds, {args.repeats} rounds interleaved; commit {commit[:7]}{' (dirty)' if dirty else ''}, {os.cpu_count()} CPUs")
    names = list(next(iter(per_site.values()))) if per_site else []
    libs = [n for n in names if n not in ("calls", "queries")]
    print(f"{'site':22s}{'calls':>6s}{'queries':>9s}" + "".join(f"{n:>19s}" for n in libs) + f"{'x':>7s}")
    for site, s in per_site.items():
        print(f"{site:22s}{s['calls']:6d}{s['queries']:9d}" + "".join(f"{s[n]['p50_ms']:19.2f}" for n in libs)
              + f"{s['pykdtree 1 thread']['p50_ms'] / min(s['ckdtree 1 worker']['p50_ms'], s['ckdtree all cores']['p50_ms']):7.2f}")
    print("whole calls in-process (plan_many), the index's k-nearest queries on each library, interleaved")
    print(f"{'question':14s}{'ckdtree p50':>13s}{'pykdtree cores p50':>20s}{'pykdtree 1 thread p50':>23s}{'x cores':>9s}  grasps")
    for q, by in calls.items():
        a, b, c = (by[lib]["p50_ms"] for lib in ("ckdtree as before", "pykdtree cores", "pykdtree 1 thread"))
        print(f"{q:14s}{a:13.1f}{b:20.1f}{c:23.1f}{c / b:9.2f}  {sum(result['grasps'][q])}")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
