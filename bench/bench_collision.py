"""Collision checking speed: encode a 20,000-point scene and check 200 gripper poses, per checker, side by side.

The poses are grasp-like (bench_collision.grasp_like_poses): TCPs near object points, approaching
from above, so that most query points lie near surfaces, as in ProposeGrasps' checks.

Usage: python bench/bench_collision.py [--points 20000] [--poses 200] [--repeats 10] [--out runs/bench/collision.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.planning.backends import default_registry
from gacgn.planning.occupancy import gripper_query_points


def grasp_like_poses(object_points: np.ndarray, gripper, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 4, 4) base poses as a grasp check sees them: the TCP (3/4 down the fingers) 0-2 cm from an
    object point, approaching within 60 degrees of straight down, any roll about the approach."""
    poses = np.repeat(np.eye(4)[None], count, axis=0)
    for k in range(count):
        tilt, azimuth, roll = np.arccos(rng.uniform(0.5, 1.0)), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)
        a = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
        x = np.cross(a, [0.0, 0.0, 1.0]) if abs(a[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        x = np.cos(roll) * x + np.sin(roll) * np.cross(a, x)
        tcp = object_points[rng.integers(len(object_points))] + rng.uniform(0.0, 0.02) * -a
        poses[k, :3, :3] = np.column_stack([x, np.cross(a, x), a])
        poses[k, :3, 3] = tcp - a * (gripper.palm_height + 0.75 * gripper.finger_depth)
    return poses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--poses", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--gripper", default="panda")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/collision.json"))
    args = parser.parse_args(argv)
    sc = synthetic.table_scene(seed=0, resolution=(200, 150))
    rng = np.random.default_rng(0)
    points = sc.points_world[np.sort(rng.choice(len(sc.points_world), args.points, replace=False))]
    gripper = PRESETS[args.gripper]
    poses = grasp_like_poses(sc.points_world[sc.labels > 0], gripper, args.poses, rng)
    camera = sc.T_world_camera[:3, 3]
    results = {}
    checkers = dict(default_registry().checkers)
    if "occupancy" in checkers:  # the same network without the free-space cull, and its decoder eager
        occupancy = checkers["occupancy"]
        checkers["occupancy (no cull)"] = dataclasses.replace(occupancy, cull_free_space=False)
        if occupancy.decoder.name != "eager":
            checkers["occupancy (eager)"] = dataclasses.replace(occupancy, runtime="eager")
    for name, checker in checkers.items():
        encode, check = [], []
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            model = checker.encode(points, camera)
            t1 = time.perf_counter()
            model.check(poses, gripper, gripper.max_width)
            t2 = time.perf_counter()
            encode.append(t1 - t0)
            check.append(t2 - t1)
        encode_ms, check_ms = 1e3 * np.median(encode[1:]), 1e3 * np.median(check[1:])
        results[name] = {"encode_ms_p50": float(encode_ms), "check_ms_p50": float(check_ms), "total_ms_p50": float(encode_ms + check_ms)}
    spacing = getattr(checkers.get("occupancy"), "spacing", 0.015)
    query = len(gripper_query_points(gripper, gripper.max_width, spacing))
    decoder = getattr(checkers.get("occupancy"), "decoder", None)
    print(f"{args.points} points, {args.poses} poses of {args.gripper} ({query} occupancy query points each), median of {args.repeats}; "
          f"occupancy decoder {decoder.name if decoder else '-'}")
    print(f"{'checker':22s}{'encode ms':>11s}{'check ms':>10s}{'total ms':>10s}")
    for name, r in results.items():
        print(f"{name:22s}{r['encode_ms_p50']:11.1f}{r['check_ms_p50']:10.1f}{r['total_ms_p50']:10.1f}")
    if "occupancy" not in results:
        print("occupancy: not available (gacgn/weights/gacgn_occupancy.pt is not bundled yet)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"points": args.points, "poses": args.poses, "query_points_per_pose": query,
                                           "occupancy_decoder": decoder.name if decoder else None, "checkers": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
