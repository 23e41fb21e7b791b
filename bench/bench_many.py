"""Several grippers and several targets in one ProposeGrasps call against one question per call, side by side.

Usage: python bench/bench_many.py [--points 20000] [--repeats 15] [--backend gacgn] [--out FILE]

Starts `gacgn-server` on loopback and, interleaving the paths so that machine noise hits them alike, times
over gRPC (the Python client, same scene and seed as bench/bench_service.py: the four objects of
gacgn.data.synthetic.table_scene(seed=0), 20,000 points):

  1 gripper          the Panda hand, target 0 (the 12 x 5 x 5 cm box) moved by dx -0.15 m, dy -0.15 m and 30 deg
  3 grippers         Panda, double-size hand and Robotiq 2F-140 in one call (propose_many), the same target
  3 calls            the same three as one call each (what a client paid before)
  1 target           the Panda on target 0 with its move (the 1-gripper row)
  4 targets          the Panda on all four objects in one call, each moved by the same planar move about its own centre
  4 calls            the same four as one call each

and prints p50 / p95 with the ratios the API's issue sets (3 grippers / 1 gripper, 4 targets / 1 target).
Then the same three questions in-process (gacgn.planning.planner.plan_many, no server), interleaved, with the
(target, gripper) pairs walked on one lane against on --lanes lanes (gacgn.planning.lanes), to show what
walking the pairs side by side buys on this machine, with the pairs' own walk times summed (each PlanResult's
"collision" stage: on lanes that contend for the cores or the interpreter's lock, each walk takes longer).
It also prints, per target, what the shared network pass costs in grasps: grasps found and best score in
the 4-target call against that target's own call (the learned backend gives each target its share of one
input; see gacgn.planning.learned.LearnedGraspGenerator.generate_many). Writes JSON.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import time
from collections.abc import Callable

import numpy as np
from gacgn_client import GraspPlannerClient

from gacgn.core.files import write_json_atomic
from gacgn.nets.weights import read_checksums
from gacgn_sim_eval.runner import git_state

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_service import bench_scene, bench_targets, percentiles, start_server  # noqa: E402

GRIPPERS = ["panda", "panda_large", "robotiq_2f_140"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=15, help="timed calls per path")
    parser.add_argument("--backend", default="gacgn")
    parser.add_argument("--lanes", type=int, default=0, help="lanes of the in-process comparison (0: torch's threads, the server's choice)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/many.json"))
    args = parser.parse_args(argv)

    sc, keep = bench_scene(args.points)
    points = sc.points_camera[keep]
    masks, moves = bench_targets(sc, keep)
    common = dict(camera_pose=sc.T_world_camera, seed=0, backend=args.backend, max_grasps=20)

    proc, port = start_server(args.backend)
    try:
        with GraspPlannerClient(f"127.0.0.1:{port}", timeout=300) as client:
            ask = grpc_questions(points, masks, moves, common)
            paths = {
                "1 gripper": lambda: ask["1 gripper"](client),
                "3 grippers": lambda: ask["3 grippers"](client),
                "3 calls": lambda: [client.propose_grasps(points, masks[0], moves[0], gripper=g, **common) for g in GRIPPERS],
                "4 targets": lambda: ask["4 targets"](client),
                "4 calls": lambda: [client.propose_grasps(points, m, T, gripper="panda", **common) for m, T in zip(masks, moves, strict=True)],
            }
            for fn in paths.values():  # warm-up
                fn()
            times: dict[str, list[float]] = {name: [] for name in paths}
            last: dict[str, object] = {}
            for _ in range(args.repeats):
                for name, fn in paths.items():
                    t0 = time.perf_counter()
                    last[name] = fn()
                    times[name].append(time.perf_counter() - t0)
    finally:
        proc.terminate()
        proc.wait(30)

    lanes_result = compare_lanes(sc.points_world[keep], sc.T_world_camera[:3, 3], masks, moves, args.backend, args.repeats, args.lanes)
    stats = {name: percentiles(t) for name, t in times.items()}
    one = stats["1 gripper"]["p50_ms"]
    ratios = {
        "3_grippers_over_1": stats["3 grippers"]["p50_ms"] / one,
        "3_calls_over_1": stats["3 calls"]["p50_ms"] / one,
        "4_targets_over_1": stats["4 targets"]["p50_ms"] / one,
        "4_calls_over_1": stats["4 calls"]["p50_ms"] / one,
    }
    many_targets, singles = last["4 targets"].targets, last["4 calls"]
    per_target = [
        {"target": i, "one_call_grasps": len(s), "one_call_best_score": float(s.scores.max()) if len(s) else 0.0,
         "shared_grasps": t.plans[0].grasps_found, "shared_best_score": t.plans[0].best_score}
        for i, (t, s) in enumerate(zip(many_targets, singles, strict=True))
    ]
    per_gripper = [{"gripper": p.gripper_name, "grasps": p.grasps_found, "best_score": p.best_score, "feasible": p.feasible}
                   for p in last["3 grippers"].targets[0].plans]
    commit, dirty = git_state()
    weights = pathlib.Path(__file__).resolve().parents[1] / "gacgn" / "weights"
    result = {
        "benchmark": "ProposeGrasps, several grippers / targets per call",
        "commit": commit, "dirty": dirty, "models": read_checksums(weights),
        "backend": args.backend, "points": args.points, "repeats": args.repeats,
        "paths": stats, "ratios_p50": ratios, "per_target": per_target, "per_gripper": per_gripper,
        "best_gripper": last["3 grippers"].targets[0].best_gripper_name,
        "in_process_lanes": lanes_result,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    print(f"ProposeGrasps over gRPC, backend {args.backend}, {args.points} points, {args.repeats} calls per path (interleaved); "
          f"commit {commit[:7]}{' (dirty)' if dirty else ''}, {os.cpu_count()} CPUs")
    print(f"{'path':14s}{'p50 ms':>9s}{'p95 ms':>9s}{'x 1 gripper':>13s}")
    for name, s in stats.items():
        print(f"{name:14s}{s['p50_ms']:9.1f}{s['p95_ms']:9.1f}{s['p50_ms'] / one:13.2f}")
    print(f"best gripper for target 0: {result['best_gripper']}; " + ", ".join(
        f"{g['gripper']} {g['grasps']} grasps best {g['best_score']:.3f}" for g in per_gripper))
    print(f"{'target':8s}{'own call: grasps':>18s}{'best':>7s}{'4-target call: grasps':>23s}{'best':>7s}")
    for t in per_target:
        print(f"{t['target']:<8d}{t['one_call_grasps']:18d}{t['one_call_best_score']:7.3f}{t['shared_grasps']:23d}{t['shared_best_score']:7.3f}")
    lanes = lanes_result["lanes"]
    print(f"in-process (plan_many), the pairs on 1 lane and on {lanes}, {args.repeats} calls each (interleaved)")
    print(f"{'question':14s}{'1 lane p50':>12s}{f'{lanes} lanes p50':>14s}{'ratio':>8s}{'x 1 gripper':>13s}"
          f"{'walks, 1 lane':>15s}{f'walks, {lanes} lanes':>16s}")
    base = lanes_result["paths"]["1 gripper"][str(lanes)]["p50_ms"]
    for name, by in lanes_result["paths"].items():
        a, b = by["1"]["p50_ms"], by[str(lanes)]["p50_ms"]
        w = lanes_result["walks_sum_ms_p50"][name]
        print(f"{name:14s}{a:12.1f}{b:14.1f}{b / a:8.2f}{b / base:13.2f}{w['1']:15.1f}{w[str(lanes)]:16.1f}")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


def compare_lanes(points_world, camera_position, masks, moves, backend: str, repeats: int, lanes: int) -> dict:
    """p50 / p95 of plan_many in this process for 1 gripper, 3 grippers and 4 targets, each on 1 lane and on `lanes`
    (0: torch's intra-op threads), interleaved; asserts that both give the same grasps."""
    import torch

    from gacgn.planning.backends import default_registry
    from gacgn.planning.planner import PlanOptions, plan_many

    lanes = lanes or torch.get_num_threads()
    registry = default_registry(backend)
    generator, checker = registry.backend(backend), registry.checker("")
    options = PlanOptions(max_grasps=20, seed=0)
    questions = in_process_questions(masks, moves)
    times = {name: {1: [], lanes: []} for name in questions}
    walks = {name: {1: [], lanes: []} for name in questions}  # the pairs' own walk times (PlanResult "collision"), summed
    answers: dict = {}
    for repeat in range(repeats + 1):  # the first round warms up
        for name, (targets, gs) in questions.items():
            for n in (1, lanes):
                t0 = time.perf_counter()
                many = plan_many(points_world, camera_position, targets, gs, generator, checker, options, lanes=n)
                if repeat:
                    times[name][n].append(time.perf_counter() - t0)
                    walks[name][n].append(sum(p.timings_ms["collision"] for row in many.plans for p in row))
                answers[name, n] = [[p.grasps.T_world_base for p in row] for row in many.plans]
        for name in questions:
            for a, b in zip(answers[name, 1], answers[name, lanes], strict=True):
                for x, y in zip(a, b, strict=True):
                    np.testing.assert_array_equal(x, y)  # the lanes change when, not what
    return {"lanes": lanes, "paths": {name: {str(n): percentiles(t) for n, t in by.items()} for name, by in times.items()},
            "walks_sum_ms_p50": {name: {str(n): float(np.median(t)) for n, t in by.items()} for name, by in walks.items()}}


def grpc_questions(points: np.ndarray, masks: list, moves: list, common: dict) -> dict[str, Callable]:
    """The three questions over gRPC, each a function of a GraspPlannerClient: the Panda on target 0 with its move,
    the three grippers on it in one call, the Panda on every target in one call (points (N, 3) camera frame, masks
    (N,) bool and moves (4, 4) world frame per object, common: the other propose arguments)."""
    return {
        "1 gripper": lambda c: c.propose_grasps(points, masks[0], moves[0], gripper="panda", **common),
        "3 grippers": lambda c: c.propose_many(points, [masks[0]], GRIPPERS, moves[0], **common),
        "4 targets": lambda c: c.propose_many(points, masks, ["panda"], T_targets=moves, **common),
    }


def in_process_questions(masks: list, moves: list) -> dict[str, tuple[list, list]]:
    """The three questions of the in-process comparisons, as plan_many's (targets, grippers): the Panda on target 0
    with its move (masks (N,) bool and moves (4, 4) world frame, one per object), the three grippers on it, the Panda
    on every target."""
    from gacgn.core.grippers import PRESETS
    from gacgn.planning.planner import PlanTarget

    grippers = [PRESETS[g] for g in GRIPPERS]
    return {
        "1 gripper": ([PlanTarget(masks[0], moves[0])], grippers[:1]),
        "3 grippers": ([PlanTarget(masks[0], moves[0])], grippers),
        "4 targets": ([PlanTarget(m, T) for m, T in zip(masks, moves, strict=True)], grippers[:1]),
    }


if __name__ == "__main__":
    sys.exit(main())
