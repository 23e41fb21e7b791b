"""ProposeGrasps latency of a server that is already running (a container, a deployment), over gRPC only.

Usage: python bench/bench_remote.py --address HOST:PORT [--label NAME] [--repeats 20] [--backend gacgn]
       [--gripper panda] [--move DX,DY,YAW] [--out FILE]

Sends `make bench`'s pick-and-place request (bench/bench_service.py: the same 20,000-point scene, box target, move
and seed) `--repeats` times after three warm-up calls, one at a time, and prints its p50 / p95 with the grasps
returned, the server's stage timings of the last call and where the server says its networks run (GetServerInfo's
backend and checker descriptions: compiled or eager, the device). Writes them as JSON (`--label` names the run,
for a table of several servers). It neither starts the server nor times the call in-process, so transport to a
remote host is part of the figures.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import time

from gacgn_client import GraspPlannerClient

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_service import bench_scene, percentiles, planar_move  # noqa: E402 - the request make bench times

from gacgn.core.files import write_json_atomic  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--address", required=True, help="the server, HOST:PORT")
    parser.add_argument("--label", default="", help="what the server is (printed and written with the figures)")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls")
    parser.add_argument("--points", type=int, default=20_000, help="scene size")
    parser.add_argument("--backend", default="gacgn")
    parser.add_argument("--gripper", default="panda")
    parser.add_argument("--move", default="-0.15,-0.15,30", help="T_target: the target's planar move DX,DY (m) and yaw (deg)")
    parser.add_argument("--timeout", type=float, default=300.0, help="per-call deadline, s")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/remote.json"))
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats {args.repeats}: must be at least 1")

    sc, keep = bench_scene(args.points)
    T_target = planar_move(sc.meshes[0].centroid, *(float(v) for v in args.move.split(",")))
    request = dict(gripper=args.gripper, camera_pose=sc.T_world_camera, T_target=T_target, seed=0, backend=args.backend)
    points_camera, mask = sc.points_camera[keep], sc.mask(0)[keep]
    with GraspPlannerClient(args.address, timeout=args.timeout) as client:
        info = client.server_info()
        described = {b.name: b.description for b in info.backends}
        if args.backend not in described:
            parser.error(f"--backend {args.backend!r}: the server at {args.address} has {', '.join(sorted(described))}")
        checkers = {c.name: c.description for c in info.collision_checkers}
        for _ in range(3):
            client.propose_grasps(points_camera, mask, **request)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            reply = client.propose_grasps(points_camera, mask, **request)
            times.append(time.perf_counter() - t0)
    result = {
        "benchmark": "ProposeGrasps, a running server",
        "label": args.label,
        "address": args.address,
        "backend": args.backend,
        "backend_description": described[args.backend],
        "collision_checkers": checkers,
        "gripper": args.gripper,
        "points": args.points,
        "move": args.move,
        "repeats": args.repeats,
        "grpc": percentiles(times),
        "grasps_returned": len(reply),
        "server_stage_ms_last": reply.timings_ms,
        "client_machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    t = result["grpc"]
    print(f"{args.label or args.address}: ProposeGrasps, {args.points} points, {args.backend}, gripper={args.gripper}, "
          f"move {args.move}; {args.repeats} calls: p50 {t['p50_ms']:.1f} ms, p95 {t['p95_ms']:.1f} ms, {len(reply)} grasps")
    print(f"  {args.backend}: {described[args.backend]}")
    for name, description in checkers.items():
        print(f"  {name}: {description}")
    print("  server stage ms (last call): " + "  ".join(f"{k} {v:.0f}" for k, v in reply.timings_ms.items()))
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
