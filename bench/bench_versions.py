"""The same ProposeGrasps requests against the servers of two commits, side by side in one run.

Usage: python bench/bench_versions.py --before REV [--after REV] [--repeats 10] [--out FILE]

The machine's speed moves from day to day and within a day (a virtual machine's neighbours), so a change is measured
against the code before it in one run, the requests interleaved, never against a figure of another day. This starts
one `gacgn-server` per commit on loopback (each from a `git worktree` of its commit, put first on PYTHONPATH, so both
run on this environment's packages: compare commits whose requirements match), warms both, then alternates between
them, per round, the requests of bench/bench_many.py on its scene:

  1 gripper     the Panda hand, target 0 moved by dx -0.15 m, dy -0.15 m and 30 deg (make bench's request)
  3 grippers    Panda, double-size hand and Robotiq 2F-140 in one call, the same target
  4 targets     the Panda on all four objects in one call, each moved by the same planar move about its own centre

and prints each request's p50 under both, their ratio, each commit's several-question ratios, and whether the two
answer the single request with the same grasps. --after defaults to the working tree (its changes included). Writes
JSON with both commits.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator

import numpy as np
from gacgn_client import GraspPlannerClient

from gacgn.core.files import write_json_atomic
from gacgn_server.launch import serve_until_ready
from gacgn_sim_eval.runner import git_state

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_many import grpc_questions  # noqa: E402
from bench_service import bench_scene, bench_targets, percentiles  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def checkout(rev: str | None) -> Iterator[tuple[pathlib.Path, str]]:
    """(the source folder, its commit) of `rev` in a temporary git worktree, removed afterwards; None: this tree."""
    if rev is None:
        commit, dirty = git_state()
        yield REPO, commit + ("+dirty" if dirty else "")
        return
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", rev], check=True, capture_output=True, text=True).stdout.strip()
    folder = pathlib.Path(tempfile.mkdtemp(prefix="gacgn-version-"))
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(folder), commit], check=True)
    try:
        yield folder, commit
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(folder)], check=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="the earlier commit (any git revision)")
    parser.add_argument("--after", default=None, help="the later commit (default: the working tree)")
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=10, help="timed rounds")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/versions.json"))
    args = parser.parse_args(argv)

    sc, keep = bench_scene(args.points)
    points = sc.points_camera[keep]
    masks, moves = bench_targets(sc, keep)
    common = dict(camera_pose=sc.T_world_camera, seed=0, backend="gacgn", max_grasps=20)
    requests = grpc_questions(points, masks, moves, common)
    with contextlib.ExitStack() as stack:
        servers: dict[str, GraspPlannerClient] = {}
        for label, rev in (("before", args.before), ("after", args.after)):
            folder, commit = stack.enter_context(checkout(rev))
            env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(folder), os.environ.get("PYTHONPATH")])))
            proc, target = serve_until_ready("--workers", "4", env=env, timeout=900)
            stack.callback(proc.wait, 30)
            stack.callback(proc.terminate)
            servers[f"{label} {commit[:7]}"] = stack.enter_context(GraspPlannerClient(target, timeout=300))
        times: dict[str, dict[str, list[float]]] = {name: {s: [] for s in servers} for name in requests}
        last: dict[tuple[str, str], object] = {}
        for repeat in range(args.repeats + 1):  # the first round warms up
            for name, ask in requests.items():
                for s, client in servers.items():
                    t0 = time.perf_counter()
                    last[name, s] = ask(client)
                    if repeat:
                        times[name][s].append(time.perf_counter() - t0)
    stats = {name: {s: percentiles(t) for s, t in by.items()} for name, by in times.items()}
    labels = list(servers)
    same = bool(np.array_equal(last["1 gripper", labels[0]].base_poses, last["1 gripper", labels[1]].base_poses))
    ratios = {s: {q: stats[q][s]["p50_ms"] / stats["1 gripper"][s]["p50_ms"] for q in ("3 grippers", "4 targets")} for s in labels}
    result = {"benchmark": "ProposeGrasps against two commits' servers, interleaved", "servers": labels, "points": args.points,
              "repeats": args.repeats, "requests": stats, "ratios_p50": ratios, "same_single_grasps": same,
              "cpus": os.cpu_count()}
    print(f"ProposeGrasps over gRPC, gacgn, {args.points} points, {args.repeats} rounds interleaved, {os.cpu_count()} CPUs; p50 ms")
    print(f"{'request':12s}" + "".join(f"{s:>18s}" for s in labels) + f"{'after/before':>14s}")
    for name in requests:
        a, b = (stats[name][s]["p50_ms"] for s in labels)
        print(f"{name:12s}{a:18.1f}{b:18.1f}{b / a:14.2f}")
    for s in labels:
        print(f"{s}: 3 grippers {ratios[s]['3 grippers']:.2f}x one gripper's call, 4 targets {ratios[s]['4 targets']:.2f}x")
    print(f"the single request's grasps the same under both: {same}")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
