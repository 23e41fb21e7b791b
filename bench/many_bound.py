"""A lower bound on the time of one call for several targets or grippers: the work it cannot share, over the cores.

Usage: python bench/many_bound.py [--points 20000] [--repeats 10] [--out FILE]

The issue's targets divide a several-question call's p50 by one question's (three grippers at most 1.4x one
gripper's call, four targets at most 1.5x one target's). Whatever the scheduling, a call on C cores takes at least
its work divided by C, its work being the CPU time its stages need on one thread each. This script measures both, on
the bench scene of bench/bench_many.py (gacgn backend, the default occupancy checker, in-process plan_many):

  1. in a process as the server runs (torch's threads on every core): the p50 of each question's call;
  2. in a process whose every thread pool has one thread (OMP_NUM_THREADS=1, torch.set_num_threads(1), one lane):
     each question's CPU time (time.process_time over the call: every thread of the process, the encodings beside
     the network included; one thread per pool, so no thread spins while it waits for work). That is the work.

and prints, per question, the work, the work over the cores (the lower bound) and that bound over one question's
p50 from step 1, next to the measured ratio. Where the bound's ratio exceeds a target, no scheduling of this work
on these cores meets it: only less work does (a cheaper network, checker or walk). Writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
TARGETS = {"3 grippers": 1.4, "4 targets": 1.5}


def measure(points: int, repeats: int, single_thread: bool) -> dict:
    """{question: {"wall_ms": [...], "cpu_ms": [...]}} of plan_many on the bench scene (interleaved questions)."""
    import numpy as np
    import torch

    sys.path.insert(0, str(HERE))
    from bench_many import in_process_questions
    from bench_service import bench_scene, bench_targets

    from gacgn.planning.backends import default_registry
    from gacgn.planning.planner import PlanOptions, plan_many

    if single_thread:
        torch.set_num_threads(1)
    sc, keep = bench_scene(points)
    masks, moves = bench_targets(sc, keep)
    registry = default_registry("gacgn")
    generator, checker = registry.backend("gacgn"), registry.checker("")
    options = PlanOptions(max_grasps=20, seed=0)
    questions = in_process_questions(masks, moves)
    out = {name: {"wall_ms": [], "cpu_ms": []} for name in questions}
    for repeat in range(repeats + 1):  # the first round warms up
        for name, (targets, grippers) in questions.items():
            c0, t0 = time.process_time(), time.perf_counter()
            plan_many(sc.points_world[keep], sc.T_world_camera[:3, 3], targets, grippers, generator, checker, options,
                      lanes=1 if single_thread else 0)
            if repeat:
                out[name]["wall_ms"].append(1e3 * (time.perf_counter() - t0))
                out[name]["cpu_ms"].append(1e3 * (time.process_time() - c0))
    return {name: {k: float(np.median(v)) for k, v in d.items()} for name, d in out.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/many_bound.json"))
    parser.add_argument("--worker", choices=["served", "single"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(measure(args.points, args.repeats, args.worker == "single")))
        return 0

    def run(kind: str) -> dict:
        env = dict(os.environ, **({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"} if kind == "single" else {}))
        done = subprocess.run([sys.executable, __file__, "--worker", kind, "--points", str(args.points), "--repeats", str(args.repeats)],
                              env=env, check=True, capture_output=True, text=True)
        return json.loads(done.stdout.strip().splitlines()[-1])

    served, single = run("served"), run("single")
    from gacgn.core.files import write_json_atomic
    from gacgn.nets.weights import read_checksums
    from gacgn_sim_eval.runner import git_state

    cores = os.cpu_count() or 1
    base = served["1 gripper"]["wall_ms"]
    rows = {}
    for name in served:
        work = single[name]["cpu_ms"]
        rows[name] = {"p50_ms": served[name]["wall_ms"], "ratio": served[name]["wall_ms"] / base, "work_ms": work,
                      "one_thread_wall_ms": single[name]["wall_ms"], "bound_ms": work / cores, "bound_ratio": work / cores / base,
                      "target_ratio": TARGETS.get(name)}
    commit, dirty = git_state()
    result = {"benchmark": "work and lower bound of several questions per call", "commit": commit, "dirty": dirty,
              "models": read_checksums(HERE.parent / "gacgn" / "weights"), "points": args.points, "repeats": args.repeats,
              "cores": cores, "questions": rows}
    print(f"plan_many in-process, gacgn, {args.points} points, p50 of {args.repeats} calls; commit {commit[:7]}"
          f"{' (dirty)' if dirty else ''}, {cores} CPUs; work: CPU time with one thread per pool")
    print(f"{'question':12s}{'p50 ms':>9s}{'x 1':>7s}{'work ms':>10s}{'bound ms':>10s}{'bound x 1':>11s}{'target':>8s}")
    for name, r in rows.items():
        target = f"{r['target_ratio']:.1f}" if r["target_ratio"] else "-"
        print(f"{name:12s}{r['p50_ms']:9.1f}{r['ratio']:7.2f}{r['work_ms']:10.1f}{r['bound_ms']:10.1f}{r['bound_ratio']:11.2f}{target:>8s}")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
