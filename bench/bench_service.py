"""ProposeGrasps latency over gRPC vs in-process, and throughput with concurrent clients.

Usage: python bench/bench_service.py [--points 20000] [--repeats 30] [--backend geometric] [--out FILE]

Starts `gacgn-server` on loopback in its own process, then, interleaving the two
so that machine noise hits both alike, times the same request (same scene,
gripper and seed) through the Python client and as a direct call of
gacgn.planner.plan_grasps in this process. Prints the figures side by side and
writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
from gacgn_client import GraspPlannerClient
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gacgn import synthetic
from gacgn.backends import default_registry
from gacgn.grippers import PRESETS
from gacgn.planner import PlanOptions, Scene, plan_grasps


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(backend: str) -> tuple[subprocess.Popen, int]:
    port = free_port()
    exe = pathlib.Path(sys.executable).with_name("gacgn-server")
    proc = subprocess.Popen(
        [str(exe), "--host", "127.0.0.1", "--port", str(port), "--backend", backend, "--workers", "4", "--log-level", "WARNING"]
    )
    end = time.monotonic() + 120
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < end:
            try:
                if stub.Check(health_pb2.HealthCheckRequest(), timeout=1).status == health_pb2.HealthCheckResponse.SERVING:
                    return proc, port
            except grpc.RpcError:
                time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not become SERVING")


def rss_mb(pid: int) -> float:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def percentiles(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)), "mean_ms": float(a.mean())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000, help="scene size")
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per path")
    parser.add_argument("--concurrency", type=int, default=4, help="concurrent clients in the throughput test")
    parser.add_argument("--backend", default="geometric", help="backend(s), comma-separated, timed side by side")
    parser.add_argument("--gripper", default="panda")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/service.json"))
    args = parser.parse_args(argv)

    sc = synthetic.table_scene(seed=0, resolution=(200, 150))
    keep = np.sort(np.random.default_rng(0).choice(len(sc.points_world), args.points, replace=False))
    points_camera = sc.points_camera[keep]
    mask = sc.mask(0)[keep]
    T_world_camera = sc.T_world_camera

    registry = default_registry(args.backend)
    generator, checker = registry.backend(""), registry.checker("")
    gripper = PRESETS[args.gripper]
    options = PlanOptions(max_grasps=20, seed=0)

    def in_process() -> int:
        points_world = (points_camera.astype(np.float64) @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]).astype(np.float32)
        scene = Scene.create(points_world, mask, T_world_camera[:3, 3])
        return len(plan_grasps(scene, np.eye(4), gripper, generator, checker, options).grasps)

    proc, port = start_server(args.backend)
    try:
        target = f"127.0.0.1:{port}"
        with GraspPlannerClient(target, timeout=120) as client:

            def over_grpc():
                return client.propose_grasps(points_camera, mask, gripper=args.gripper, camera_pose=T_world_camera, seed=0)

            for _ in range(3):
                in_process(), over_grpc()
            t_inproc, t_grpc, server_side = [], [], []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                n_in = in_process()
                t1 = time.perf_counter()
                reply = over_grpc()
                t2 = time.perf_counter()
                t_inproc.append(t1 - t0)
                t_grpc.append(t2 - t1)
                server_side.append(sum(reply.timings_ms.values()) / 1e3)
            assert n_in == len(reply), "both paths return the same grasps"

            sequential_n = max(8, args.repeats // 2)
            t0 = time.perf_counter()
            for _ in range(sequential_n):
                over_grpc()
            sequential_rps = sequential_n / (time.perf_counter() - t0)

        def worker(count: int) -> None:
            with GraspPlannerClient(target, timeout=300) as c:
                for _ in range(count):
                    c.propose_grasps(points_camera, mask, gripper=args.gripper, camera_pose=T_world_camera, seed=0)

        per_client = max(4, args.repeats // args.concurrency)
        peak = [0.0]
        stop = threading.Event()

        def sample_rss() -> None:
            while not stop.wait(0.05):
                peak[0] = max(peak[0], rss_mb(proc.pid))

        sampler = threading.Thread(target=sample_rss)
        sampler.start()
        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.concurrency) as pool:
            list(pool.map(worker, [per_client] * args.concurrency))
        concurrent_rps = args.concurrency * per_client / (time.perf_counter() - t0)
        stop.set()
        sampler.join()
    finally:
        proc.terminate()
        proc.wait(30)

    inproc, over = percentiles(t_inproc), percentiles(t_grpc)
    transport = np.asarray(t_grpc) - np.asarray(server_side)
    result = {
        "benchmark": "ProposeGrasps",
        "backend": args.backend,
        "gripper": args.gripper,
        "points": args.points,
        "repeats": args.repeats,
        "grasps_returned": n_in,
        "in_process": inproc,
        "grpc": over,
        "grpc_overhead_p50_fraction": (over["p50_ms"] - inproc["p50_ms"]) / inproc["p50_ms"],
        "grpc_transport_ms_p50": float(np.percentile(transport, 50) * 1e3),
        "grpc_transport_fraction_p50": float(np.percentile(transport / np.asarray(t_inproc), 50)),
        "throughput_rps": {"1_client": sequential_rps, f"{args.concurrency}_clients": concurrent_rps},
        "server_peak_rss_mb": peak[0],
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    print(f"ProposeGrasps, {args.points} points, backend={args.backend}, gripper={args.gripper}, {args.repeats} calls each")
    print(f"{'':24s}{'p50 ms':>10s}{'p95 ms':>10s}{'mean ms':>10s}")
    for name, r in (("in-process", inproc), ("gRPC (loopback)", over)):
        print(f"{name:24s}{r['p50_ms']:10.1f}{r['p95_ms']:10.1f}{r['mean_ms']:10.1f}")
    print(f"gRPC overhead (p50 difference / in-process p50): {100 * result['grpc_overhead_p50_fraction']:+.1f} %")
    print(
        f"gRPC transport (client wall - server stages), p50: {result['grpc_transport_ms_p50']:.1f} ms "
        f"= {100 * result['grpc_transport_fraction_p50']:.1f} % of in-process"
    )
    print(
        f"throughput: 1 client {sequential_rps:.2f} req/s, {args.concurrency} concurrent clients {concurrent_rps:.2f} req/s; "
        f"server peak RSS {peak[0]:.0f} MB"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
