"""Soak: several clients call the server in a loop for a while; latency, throughput, errors and the server's memory.

Usage: python bench/soak.py [--clients 8] [--seconds 600] [--backend BACKEND] [--out runs/bench/soak.json]

Starts `gacgn-server` on loopback (its defaults: the bundled models, 4 workers, at most 16 calls in flight)
and runs --clients threads, each with its own client, sending the pick-and-place request of
bench/bench_service.py (20,000 points, the Panda hand, start and goal checks) back to back until --seconds
have passed. Records every call's latency and status code, and samples the server's resident memory every
second. Memory growth is the median RSS of the last tenth of the samples against that of the first tenth
after the warm-up (the first --warmup seconds). Prints the figures and writes JSON. `make soak` runs
8 clients for 10 minutes; the test suite runs 8 clients for 60 s and requires zero errors.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import threading
import time
from collections import Counter

import numpy as np
from gacgn_client import GraspPlannerClient, GraspPlannerError

from gacgn.core.files import write_json_atomic
from gacgn.data import synthetic
from gacgn_server.launch import serve_until_ready

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_service import planar_move, rss_mb  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=600.0)
    parser.add_argument("--warmup", type=float, default=20.0, help="seconds left out of the memory growth")
    parser.add_argument("--backend", default="", help="the server's default when empty")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/soak.json"))
    args = parser.parse_args(argv)

    sc = synthetic.table_scene(seed=0, resolution=(200, 150))
    keep = np.sort(np.random.default_rng(0).choice(len(sc.points_world), 20_000, replace=False))
    points, mask = sc.points_camera[keep], sc.mask(0)[keep]
    T_target = planar_move(sc.meshes[0].centroid, -0.15, -0.15, 30)
    proc, target = serve_until_ready(*(["--backend", args.backend] if args.backend else []), timeout=600)
    latencies: list[float] = []
    codes: Counter = Counter()
    rss: list[tuple[float, float]] = []
    lock = threading.Lock()
    t0 = time.monotonic()
    end = t0 + args.seconds
    stop = threading.Event()

    def client_loop() -> None:
        with GraspPlannerClient(target, timeout=120, retries=0) as client:
            while time.monotonic() < end:
                start = time.perf_counter()
                try:
                    client.propose_grasps(points, mask, T_target, "panda", camera_pose=sc.T_world_camera, seed=0)
                    code = "OK"
                except GraspPlannerError as e:
                    code = e.code.name
                with lock:
                    latencies.append(time.perf_counter() - start)
                    codes[code] += 1

    def sample_rss() -> None:
        while not stop.wait(1.0):
            rss.append((time.monotonic() - t0, rss_mb(proc.pid)))

    sampler = threading.Thread(target=sample_rss, daemon=True)
    sampler.start()
    threads = [threading.Thread(target=client_loop) for _ in range(args.clients)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        stop.set()
        sampler.join()
        proc.terminate()
        proc.wait(30)
    wall = time.monotonic() - t0
    ms = np.asarray(latencies) * 1e3
    after = [m for s, m in rss if s >= args.warmup] or [m for _, m in rss]
    tenth = max(1, len(after) // 10)
    first, last = float(np.median(after[:tenth])), float(np.median(after[-tenth:]))
    result = {
        "benchmark": "soak", "clients": args.clients, "seconds": round(wall, 1), "backend": args.backend or "(server default)",
        "calls": len(latencies), "codes": dict(codes), "errors": sum(v for k, v in codes.items() if k != "OK"),
        "throughput_rps": len(latencies) / wall,
        "latency_ms": {q: float(np.percentile(ms, int(q[1:]))) for q in ("p50", "p95", "p99")} if len(ms) else {},
        "rss_mb": {"after_warmup_first_tenth": first, "last_tenth": last, "growth": last / first - 1.0, "peak": max(m for _, m in rss)},
        "rss_samples": rss,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    print(f"soak: {args.clients} clients, {wall:.0f} s, {len(latencies)} calls, {result['throughput_rps']:.2f} calls/s, codes {dict(codes)}")
    if len(ms):
        lat = result["latency_ms"]
        print(f"latency ms: p50 {lat['p50']:.0f}  p95 {lat['p95']:.0f}  p99 {lat['p99']:.0f}")
    r = result["rss_mb"]
    print(f"server RSS MB: {r['after_warmup_first_tenth']:.0f} after warm-up -> {r['last_tenth']:.0f} at the end "
          f"({100 * r['growth']:+.1f} %), peak {r['peak']:.0f}")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
