"""The collision walk's batches: yield-sized batches with waiting rounds against doubling batches, side by side.

Usage: python bench/bench_walk.py [--points 20000] [--repeats 8] [--out FILE]

On the bench scene of bench/bench_service.py (20,000 points, target 0 moved by dx -0.15 m, dy -0.15 m and 30 deg), the
learned backend's candidates for the three presets (one network pass) and the start and goal scenes (encoded once)
are computed first; then each gripper's walk (gacgn.planning.planner's pipeline after the candidates: filter, rank,
pose, select_free with the occupancy checker) is timed under three settings of the walk, interleaved:

  doubling       each batch twice the one before, checked in one round (the walk before the yield-sized batches)
  yield-sized    the next batch sized from the yield so far (next_batch_size), one round
  default        yield-sized batches, candidates near one ranked before them waiting for its check (BATCH_ROUNDS)

and prints each walk's p50 with the query points the occupancy decoder decoded and the candidates that hit the scene at the
start. Asserts that every setting keeps the same grasps with the same poses (the settings change what a walk costs,
never its answer). Writes JSON.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import pathlib
import platform
import sys
import time

import numpy as np

from gacgn.core.files import write_json_atomic
from gacgn.core.grippers import PRESETS
from gacgn.nets.weights import read_checksums
from gacgn.planning import planner
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import PlanOptions, Scene, SceneModels
from gacgn_sim_eval.runner import git_state

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_service import bench_scene, planar_move  # noqa: E402

GRIPPERS = ("panda", "panda_large", "robotiq_2f_140")


def _doubling(previous: int, kept: int, walked: int, options: PlanOptions) -> int:
    return 2 * previous


SETTINGS = {
    "doubling": (1, _doubling),
    "yield-sized": (1, planner.next_batch_size),
    "default": (planner.BATCH_ROUNDS, planner.next_batch_size),
}
"""Name -> (BATCH_ROUNDS, next_batch_size) of the walk."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=8)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/walk.json"))
    args = parser.parse_args(argv)

    sc, keep = bench_scene(args.points)
    points, camera, mask = sc.points_world[keep], sc.T_world_camera[:3, 3], sc.mask(0)[keep]
    T_target = planar_move(sc.meshes[0].centroid, -0.15, -0.15, 30)
    registry = default_registry("gacgn")
    generator, checker = registry.backend("gacgn"), registry.checker("")
    options = PlanOptions(max_grasps=20, seed=0)
    scene = Scene(points, camera, mask)
    grippers = [PRESETS[g] for g in GRIPPERS]
    candidates = generator.generate_many([scene], grippers, np.random.default_rng(options.seed))[0]
    goal, target_hits_goal = planner._encode_goal(scene, T_target, checker, options)
    models = SceneModels(checker.encode(points, camera), goal)

    decoded = [0]
    occupancy = checker.decoder.occupancy

    def counting(prepared, queries):
        decoded[0] += len(queries)
        return occupancy(prepared, queries)

    def walk(j: int):
        return planner._plan_one(scene, T_target, grippers[j], candidates[j], models, target_hits_goal, False, options, None)

    saved = planner.BATCH_ROUNDS, planner.next_batch_size
    times = {(s, g): [] for s in SETTINGS for g in GRIPPERS}
    outcome: dict[tuple[str, str], dict] = {}
    checker.decoder.occupancy = counting
    try:
        for rep in range(args.repeats + 1):  # the first round warms up
            for name, (rounds, sizing) in (SETTINGS.items() if rep % 2 else reversed(SETTINGS.items())):
                planner.BATCH_ROUNDS, planner.next_batch_size = rounds, sizing
                for j, g in enumerate(GRIPPERS):
                    decoded[0] = 0
                    t0 = time.perf_counter()
                    result = walk(j)
                    if rep:
                        times[(name, g)].append(time.perf_counter() - t0)
                    digest = hashlib.sha256(result.grasps.T_world_base.tobytes() + result.grasps.scores.tobytes()).hexdigest()
                    outcome[(name, g)] = {"decoded_points": decoded[0], "grasps": len(result.grasps), "grasps_sha256": digest,
                                          "start_collision": result.rejected["start_collision"]}
    finally:
        planner.BATCH_ROUNDS, planner.next_batch_size = saved
        checker.decoder.occupancy = occupancy
    for g in GRIPPERS:
        digests = {outcome[(s, g)]["grasps_sha256"] for s in SETTINGS}
        assert len(digests) == 1, f"{g}: the settings kept different grasps"

    commit, dirty = git_state()
    weights = pathlib.Path(__file__).resolve().parents[1] / "gacgn" / "weights"
    walks = {s: {g: {"p50_ms": 1e3 * float(np.median(times[(s, g)])), **outcome[(s, g)]} for g in GRIPPERS} for s in SETTINGS}
    result = {
        "benchmark": "the collision walk's batches", "commit": commit, "dirty": dirty, "models": read_checksums(weights),
        "points": args.points, "repeats": args.repeats, "rounds": planner.BATCH_ROUNDS, "walks": walks,
        "sum_p50_ms": {s: sum(w["p50_ms"] for w in walks[s].values()) for s in SETTINGS},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    print(f"the walk of each gripper after one network pass, {args.points} points, {args.repeats} rounds interleaved; "
          f"commit {commit[:7]}{' (dirty)' if dirty else ''}, {os.cpu_count()} CPUs")
    print(f"{'setting':13s}" + "".join(f"{g:>30s}" for g in GRIPPERS) + f"{'sum ms':>9s}")
    print(f"{'':13s}" + "".join(f"{'ms':>9s}{'decoded':>10s}{'start hits':>11s}" for _ in GRIPPERS))
    for s in SETTINGS:
        print(f"{s:13s}" + "".join(f"{walks[s][g]['p50_ms']:9.1f}{walks[s][g]['decoded_points']:10d}{walks[s][g]['start_collision']:11d}"
                                   for g in GRIPPERS) + f"{result['sum_p50_ms'][s]:9.1f}")
    print("grasps: " + ", ".join(f"{g} {outcome[('default', g)]['grasps']}" for g in GRIPPERS) + " (the same under every setting)")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
