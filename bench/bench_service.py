"""ProposeGrasps latency over gRPC vs in-process, and throughput with concurrent clients.

Usage: python bench/bench_service.py [--points 20000] [--repeats 30] [--backend gacgn,gacgn+reach,geometric] [--move DX,DY,YAW]
       [--processes N] [--out FILE]

Starts `gacgn-server` on loopback in its own process, then, interleaving the two
so that machine noise hits both alike, times the same request (same scene,
gripper and seed) through the Python client and as a direct call of
gacgn.planning.planner.plan_grasps in this process. The request is a pick-and-place task: the
target (a 12 x 5 x 5 cm box) is to be moved on the table by --move (start and goal checks both
run). A backend named NAME+reach is NAME with the robot: the Panda preset standing 45 cm behind the world
origin (as in the pick-and-place benchmark), so only grasps it can execute come back (the reach stage).
Prints the figures side by side, with the grasps returned, the server's stage timings and the
candidates each stage rejected, and writes them as JSON.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from gacgn_client import GraspPlannerClient

from gacgn.core.files import write_json_atomic
from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.nets.runtime import resolve_device
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import PlanOptions, Scene, plan_grasps
from gacgn.planning.robots import make_robot
from gacgn_server.config import ServerConfig
from gacgn_server.launch import serve_until_ready


def start_server(backend: str | None, processes: int | None = None, knn_threads: int | None = None) -> tuple[subprocess.Popen, int]:
    """`gacgn-server` on a free loopback port with `backend` as its default (None: the server's), `processes` planner
    processes and `knn_threads` threads per k-nearest query (None: the server's defaults); returns it once SERVING
    (allowing 10 minutes: a first start compiles the networks)."""
    flags = (*(("--backend", backend) if backend else ()), *(("--processes", str(processes)) if processes else ()),
             *(("--knn-threads", str(knn_threads)) if knn_threads else ()))
    proc, target = serve_until_ready(*flags, "--workers", "4", timeout=600)
    return proc, int(target.rsplit(":", 1)[1])


ROBOT_BASE = np.eye(4)
ROBOT_BASE[:3, 3] = (-0.45, 0.0, 0.0)
"""T_world_robot of the +reach rows: the Panda's base 45 cm behind the world origin."""


def rss_mb(pid: int) -> float:
    """Resident memory (MB) of process `pid` and all its descendants (the server's worker processes)."""
    total = 0.0
    try:
        for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                total += int(line.split()[1]) / 1024.0
        for task in pathlib.Path(f"/proc/{pid}/task").iterdir():
            for child in (task / "children").read_text().split():
                total += rss_mb(int(child))
    except (FileNotFoundError, ProcessLookupError):  # exited meanwhile
        pass
    return total


class PeakRSS:
    """A context that samples rss_mb(pid) every 50 ms while it is open; `mb` is the largest seen."""

    def __init__(self, pid: int) -> None:
        self.pid, self.mb = pid, rss_mb(pid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample)

    def _sample(self) -> None:
        while not self._stop.wait(0.05):
            self.mb = max(self.mb, rss_mb(self.pid))

    def __enter__(self) -> PeakRSS:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def bench_scene(points: int) -> tuple[synthetic.SyntheticScene, np.ndarray]:
    """The benchmarks' scene (gacgn.data.synthetic.table_scene(seed=0), object 0 the 12 x 5 x 5 cm box) and the
    sorted indices (points,) of the points kept of it."""
    sc = synthetic.table_scene(seed=0, resolution=(200, 150))
    return sc, np.sort(np.random.default_rng(0).choice(len(sc.points_world), points, replace=False))


def bench_targets(sc: synthetic.SyntheticScene, keep: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The masks (points,) bool over the kept points and the moves (4, 4), world frame, of every object of the bench
    scene: each moved by dx -0.15 m, dy -0.15 m and 30 deg about its own centre (the several-target benchmarks)."""
    return ([sc.mask(i)[keep] for i in range(len(sc.meshes))], [planar_move(m.centroid, -0.15, -0.15, 30) for m in sc.meshes])


def percentiles(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)), "mean_ms": float(a.mean())}


def planar_move(centre: np.ndarray, dx: float, dy: float, yaw_deg: float) -> np.ndarray:
    """T_target (4, 4), world frame: rotate by yaw_deg about the vertical through centre (3,), then shift by (dx, dy) m."""
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = centre - T[:3, :3] @ centre + np.array([dx, dy, 0.0])
    return T


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000, help="scene size")
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per path")
    parser.add_argument("--concurrency", type=int, default=4, help="concurrent clients in the throughput test")
    parser.add_argument(
        "--backend", default="", help="backends, comma-separated, timed side by side (default: every one the server has)"
    )
    parser.add_argument("--gripper", default="panda")
    parser.add_argument("--processes", type=int, default=None, help="the server's planner processes (default: its own default)")
    parser.add_argument(
        "--move", default="-0.15,-0.15,30", help="T_target: the target's planar move DX,DY (m) and yaw (deg) about its centre"
    )
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/service.json"))
    args = parser.parse_args(argv)

    sc, keep = bench_scene(args.points)
    points_camera = sc.points_camera[keep]
    mask = sc.mask(0)[keep]
    T_world_camera = sc.T_world_camera

    gripper = PRESETS[args.gripper]
    options = PlanOptions(max_grasps=20, seed=0)
    T_target = planar_move(sc.meshes[0].centroid, *(float(v) for v in args.move.split(",")))
    points_world = (points_camera.astype(np.float64) @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]).astype(np.float32)

    asked = [b for b in args.backend.split(",") if b]
    t_start = time.perf_counter()  # the server first, so that its start pays what a fresh machine's does (compiles)
    proc, port = start_server(asked[0].removesuffix("+reach") if asked else None, args.processes)
    cold = {"start_to_serving_s": time.perf_counter() - t_start}  # process start, model loads, compiled packages, warm-up
    target = f"127.0.0.1:{port}"
    results: dict[str, dict] = {}
    try:
        registry = default_registry(device=resolve_device("auto"))  # where the server's networks run
        backends = asked or sorted(registry.backends, key=lambda b: b != registry.default_backend)
        if not args.backend and "gacgn" in registry.backends:
            backends.insert(backends.index("gacgn") + 1, "gacgn+reach")
        checker = registry.checker("")
        for backend in backends:
            name, reach = backend.removesuffix("+reach"), backend.endswith("+reach")
            generator = registry.backend(name)
            robot = make_robot("panda", T_world_robot=ROBOT_BASE) if reach else None

            def in_process(generator=generator, robot=robot) -> int:
                scene = Scene.create(points_world, mask, T_world_camera[:3, 3])
                return len(plan_grasps(scene, T_target, gripper, generator, checker, options, robot).grasps)

            def over_grpc(client, name=name, reach=reach):
                return client.propose_grasps(
                    points_camera,
                    mask,
                    gripper=args.gripper,
                    camera_pose=T_world_camera,
                    T_target=T_target,
                    seed=0,
                    backend=name,
                    robot={"preset": "panda", "T_world_robot": ROBOT_BASE} if reach else None,
                )

            with GraspPlannerClient(target, timeout=300) as client:
                described = {c.name: c.description for c in client.server_info().backends}
                if "first_call_ms" not in cold:  # the server's first call after SERVING, before any other
                    t0 = time.perf_counter()
                    over_grpc(client)
                    cold["first_call_ms"] = 1e3 * (time.perf_counter() - t0)
                for _ in range(3):
                    in_process(), over_grpc(client)
                t_inproc, t_grpc, server_side = [], [], []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    n_in = in_process()
                    t1 = time.perf_counter()
                    reply = over_grpc(client)
                    t2 = time.perf_counter()
                    t_inproc.append(t1 - t0)
                    t_grpc.append(t2 - t1)
                    server_side.append(sum(reply.timings_ms.values()) / 1e3)
                if n_in != len(reply):
                    print(f"note: {backend}: in-process returned {n_in} grasps, gRPC {len(reply)}")
                sequential_n = max(4, args.repeats // 3)
                t0 = time.perf_counter()
                for _ in range(sequential_n):
                    over_grpc(client)
                sequential_rps = sequential_n / (time.perf_counter() - t0)

            def worker(count: int, over_grpc=over_grpc) -> None:
                with GraspPlannerClient(target, timeout=600) as c:
                    for _ in range(count):
                        over_grpc(c)

            per_client = max(2, args.repeats // args.concurrency)
            with PeakRSS(proc.pid) as peak:
                t0 = time.perf_counter()
                with ThreadPoolExecutor(args.concurrency) as pool:
                    list(pool.map(worker, [per_client] * args.concurrency))
                concurrent_rps = args.concurrency * per_client / (time.perf_counter() - t0)
            inproc, over = percentiles(t_inproc), percentiles(t_grpc)
            transport = np.asarray(t_grpc) - np.asarray(server_side)
            results[backend] = {
                "grasps_returned": len(reply),
                "in_process": inproc,
                "grpc": over,
                "grpc_overhead_p50_fraction": (over["p50_ms"] - inproc["p50_ms"]) / inproc["p50_ms"],
                "grpc_transport_ms_p50": float(np.percentile(transport, 50) * 1e3),
                "grpc_transport_fraction_p50": float(np.percentile(transport / np.asarray(t_inproc), 50)),
                "throughput_rps": {"1_client": sequential_rps, f"{args.concurrency}_clients": concurrent_rps},
                "server_peak_rss_mb": peak.mb,
                "server_description": described.get(name, ""),
                "server_stage_ms_last": reply.timings_ms,
                "rejected_last": reply.rejected,
            }
    finally:
        proc.terminate()
        proc.wait(30)

    result = {
        "benchmark": "ProposeGrasps",
        "gripper": args.gripper,
        "points": args.points,
        "repeats": args.repeats,
        "move": args.move,
        "backends": results,
        "cold_start": cold,
        "server_processes": args.processes or ServerConfig.processes,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    print(
        f"ProposeGrasps, {args.points} points, gripper={args.gripper}, move {args.move} (dx, dy m, yaw deg), "
        f"{args.repeats} calls per path and backend"
    )
    print(f"cold start ({backends[0]} the default backend, runtime {os.environ.get('GACGN_RUNTIME', 'auto')}): process start to SERVING {cold['start_to_serving_s']:.1f} s "
          f"(model loads, compiled packages, the warm-up request), first call {cold['first_call_ms']:.0f} ms")
    for backend, r in results.items():
        print(f"{backend}: {r['server_description']}")  # names where its network runs (runtime, device)
    print(f"{'backend':12s}{'path':18s}{'p50 ms':>9s}{'p95 ms':>9s}{'mean ms':>9s}")
    for backend, r in results.items():
        for name, key in (("in-process", "in_process"), ("gRPC (loopback)", "grpc")):
            t = r[key]
            print(f"{backend:12s}{name:18s}{t['p50_ms']:9.1f}{t['p95_ms']:9.1f}{t['mean_ms']:9.1f}")
    print(f"throughput: the server with {result['server_processes']} planner process(es) (--processes)")
    print(f"{'backend':12s}{'gRPC overhead':>15s}{'transport':>16s}{'1 client':>12s}{f'{args.concurrency} clients':>12s}{'peak RSS':>10s}")
    for backend, r in results.items():
        rps = list(r["throughput_rps"].values())
        print(
            f"{backend:12s}{100 * r['grpc_overhead_p50_fraction']:+14.1f}%"
            f"{r['grpc_transport_ms_p50']:9.1f} ms {100 * r['grpc_transport_fraction_p50']:4.1f}%"
            f"{rps[0]:8.2f} r/s{rps[1]:8.2f} r/s{r['server_peak_rss_mb']:7.0f} MB"
        )
    print(f"{'backend':12s}{'grasps':>7s}  server stage ms (last call)")
    for backend, r in results.items():
        stages = "  ".join(f"{k} {v:.0f}" for k, v in r["server_stage_ms_last"].items())
        print(f"{backend:12s}{r['grasps_returned']:7d}  {stages}")
    print(f"{'backend':12s}  candidates rejected by stage (last call)")
    for backend, r in results.items():
        print(f"{backend:12s}  " + "  ".join(f"{k} {v}" for k, v in r["rejected_last"].items()))
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
