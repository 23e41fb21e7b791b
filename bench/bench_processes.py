"""The server's planner processes side by side: single-call latency and throughput with 1 and 4 clients.

Usage: python bench/bench_processes.py [--processes 1,2] [--knn-threads 1] [--repeats 20] [--concurrency 4]
                                       [--out runs/bench/processes.json]

Starts one `gacgn-server` per pair of --processes and --knn-threads values on loopback (each its own default backend,
gacgn, and checker) and sends them bench/bench_service.py's Panda pick-and-place request (20,000 points, the box moved by 15 cm and 30 deg).
The single calls alternate between the servers, so that the machine's noise hits each alike; then each server in
turn gets `--concurrency` clients at once and one client alone, for the same number of calls. Prints, per
setting, the p50 and p95 of single calls, the requests per second with 1 and with N clients, their ratio, the
server's peak RSS (its worker processes included) and its start to SERVING, and writes them as JSON with the commit.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from gacgn_client import GraspPlannerClient

from gacgn.core.files import write_json_atomic

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_service import PeakRSS, bench_scene, percentiles, planar_move, start_server  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", default="1,2", help="comma-separated --processes values, one server each")
    parser.add_argument("--knn-threads", default="1", help="comma-separated --knn-threads values, one server each with every --processes")
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=20, help="single calls per server; also the calls of each throughput test")
    parser.add_argument("--concurrency", type=int, default=4)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/processes.json"))
    args = parser.parse_args(argv)
    values = {}
    for flag in ("processes", "knn_threads"):
        text = getattr(args, flag)
        try:
            values[flag] = [int(v) for v in text.split(",") if v]
        except ValueError:
            parser.error(f"--{flag.replace('_', '-')} {text!r}: not a comma-separated list of integers")
        if not values[flag] or min(values[flag]) < 1:
            parser.error(f"--{flag.replace('_', '-')} {text!r}: each must be at least 1")
    settings = [(n, k) for n in values["processes"] for k in values["knn_threads"]]
    most = max(values["processes"])
    label = {n: f"{n[0]}x{n[1]}" for n in settings}

    sc, keep = bench_scene(args.points)
    points, mask = sc.points_camera[keep], sc.mask(0)[keep]
    T_target = planar_move(sc.meshes[0].centroid, -0.15, -0.15, 30.0)

    def call(client: GraspPlannerClient) -> int:
        return len(client.propose_grasps(points, mask, T_target, gripper="panda", camera_pose=sc.T_world_camera, seed=0))

    servers, started = {}, {}
    try:
        for n in settings:
            t0 = time.perf_counter()
            servers[n] = start_server(None, n[0], knn_threads=n[1])
            started[n] = time.perf_counter() - t0
        clients = {n: GraspPlannerClient(f"127.0.0.1:{port}", timeout=300) for n, (_, port) in servers.items()}
        grasps = {n: call(c) for n, c in clients.items()}
        for c in clients.values():  # warm-up: every worker of every server
            with ThreadPoolExecutor(most) as pool:
                list(pool.map(lambda _, c=c: call(c), range(2 * most)))
        single: dict[tuple[int, int], list[float]] = {n: [] for n in settings}
        for _ in range(args.repeats):
            for n, c in clients.items():
                t0 = time.perf_counter()
                call(c)
                single[n].append(time.perf_counter() - t0)
        rows = {}
        for n, (proc, port) in servers.items():
            def run(count: int, port=port) -> None:
                with GraspPlannerClient(f"127.0.0.1:{port}", timeout=600) as c:
                    for _ in range(count):
                        call(c)

            per_client = max(2, args.repeats // args.concurrency)
            total = per_client * args.concurrency
            with PeakRSS(proc.pid) as peak:
                t0 = time.perf_counter()
                run(total)
                one = total / (time.perf_counter() - t0)
                t0 = time.perf_counter()
                with ThreadPoolExecutor(args.concurrency) as pool:
                    list(pool.map(run, [per_client] * args.concurrency))
                many = total / (time.perf_counter() - t0)
            rows[label[n]] = {"processes": n[0], "knn_threads": n[1], "single_call": percentiles(single[n]), "rps_1_client": one,
                            f"rps_{args.concurrency}_clients": many, "ratio": many / one, "peak_rss_mb": peak.mb,
                            "start_to_serving_s": started[n], "grasps": grasps[n]}
        for c in clients.values():
            c.close()
    finally:
        for proc, _ in servers.values():
            proc.terminate()
            proc.wait(30)

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    base = rows[label[settings[0]]]["single_call"]["p50_ms"]
    print(f"ProposeGrasps over gRPC, gacgn, Panda pick-and-place, {args.points} points; commit {commit}, {os.cpu_count()} CPUs; "
          f"{args.repeats} single calls per server, interleaved")
    print(f"{'processes':>9s}{'knn thr':>8s}{'p50 ms':>9s}{'p95 ms':>9s}{'x p50':>7s}{'1 client':>12s}{f'{args.concurrency} clients':>12s}"
          f"{'ratio':>7s}{'peak RSS':>10s}{'start s':>9s}")
    for r in rows.values():
        s = r["single_call"]
        print(f"{r['processes']:9d}{r['knn_threads']:8d}{s['p50_ms']:9.1f}{s['p95_ms']:9.1f}{s['p50_ms'] / base:7.2f}{r['rps_1_client']:8.2f} r/s"
              f"{r[f'rps_{args.concurrency}_clients']:8.2f} r/s{r['ratio']:7.2f}{r['peak_rss_mb']:7.0f} MB{r['start_to_serving_s']:9.1f}")
    write_json_atomic(args.out, {"benchmark": "processes", "commit": commit, "points": args.points, "repeats": args.repeats,
                                 "concurrency": args.concurrency, "settings": rows,
                                 "machine": {"cpus": os.cpu_count(), "python": platform.python_version()}})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
