"""The occupancy decoded once on a grid, then looked up, against the checker's decode of every query point.

An experiment for the checks that several grippers pay (issues 20 and 22), not the product's checker: on the
benchmarks' scene (bench_service.bench_scene), grasp-like poses of each preset gripper around the target box
(bench_collision.grasp_like_poses) are checked the way the planner checks them
(gacgn.planning.occupancy.OccupancyScene.check: the observed-point test, then the decoder, coarse to fine,
the camera's free space culled). Then the same occupancy network is decoded once at the corners of a regular
grid (world frame, axis-aligned) over the region that every gripper's query points span, as one cache would
serve them all. Each pose's query points then read it by trilinear interpolation (scipy.ndimage.map_coordinates),
and the pose collides where their largest value reaches the threshold less a margin (the observed-point test
unchanged). Printed side by side: each checker's time and its decisions against the exact ones (falsely free:
the grid says free where the decoder says collides), per gripper, spacing and margin; it writes JSON.

Usage: python bench/bench_occupancy_grid.py [--points 20000] [--poses 500] [--spacings 0.0075,0.01]
                                            [--margins 0,0.05] [--repeats 3] [--out runs/bench/occupancy_grid.json]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
from scipy.ndimage import map_coordinates

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_collision import grasp_like_poses  # noqa: E402
from bench_service import bench_scene  # noqa: E402

from gacgn.core.grippers import PRESETS  # noqa: E402
from gacgn.planning.backends import default_registry  # noqa: E402
from gacgn.planning.occupancy import gripper_query_template  # noqa: E402

GRIPPERS = ("panda", "panda_large", "robotiq_2f_140")


def query_points_world(poses: np.ndarray, gripper, spacing: float) -> np.ndarray:
    """(K, Q, 3) world-frame query points of the gripper fully open at poses (K, 4, 4) (gripper_query_template)."""
    q, _ = gripper_query_template(gripper, spacing)
    return np.einsum("kij,qj->kqi", poses[:, :3, :3], q) + poses[:, None, :3, 3]


def grid_occupancy(scene, lo: np.ndarray, hi: np.ndarray, spacing: float) -> np.ndarray:
    """Occupancy (X, Y, Z) at the corners of a grid from lo to hi (3,) m, world frame, `spacing` m apart."""
    axes = [np.arange(a, b + spacing, spacing) for a, b in zip(lo, hi, strict=True)]
    corners = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return scene.occupancy(corners).reshape([len(a) for a in axes])


def grid_max(occupancy: np.ndarray, lo: np.ndarray, spacing: float, points: np.ndarray) -> np.ndarray:
    """(K,) the largest trilinearly interpolated occupancy over each pose's points (K, Q, 3), world frame."""
    index = ((points - lo) / spacing).reshape(-1, 3).T
    return map_coordinates(occupancy, index, order=1, mode="nearest").reshape(len(points), -1).max(axis=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--poses", type=int, default=500, help="per gripper")
    parser.add_argument("--spacings", default="0.0075,0.01", help="grid spacings, m")
    parser.add_argument("--margins", default="0,0.05", help="threshold margins")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats (median)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/occupancy_grid.json"))
    args = parser.parse_args(argv)
    spacings = [float(s) for s in args.spacings.split(",")]
    margins = [float(m) for m in args.margins.split(",")]

    sc, keep = bench_scene(args.points)
    points, camera = sc.points_world[keep], sc.T_world_camera[:3, 3]
    checker = dict(default_registry().checkers)["occupancy"]
    scene = checker.encode(points, camera)
    rng = np.random.default_rng(0)
    target = sc.points_world[sc.mask(0)]
    grippers = {name: PRESETS[name] for name in GRIPPERS}
    poses = {name: grasp_like_poses(target, g, args.poses, rng) for name, g in grippers.items()}
    median = lambda f: float(np.median([f() for _ in range(args.repeats)]))  # noqa: E731

    def timed(f):
        t0 = time.perf_counter()
        value = f()
        return value, 1e3 * (time.perf_counter() - t0)

    exact, exact_ms, seen, world = {}, {}, {}, {}
    for name, g in grippers.items():
        scene.check(poses[name], g, g.max_width)  # warm-up
        exact[name] = scene.check(poses[name], g, g.max_width).in_collision
        exact_ms[name] = median(lambda name=name, g=g: timed(lambda: scene.check(poses[name], g, g.max_width))[1])
        seen[name] = scene.observed.check(poses[name], g, np.full(args.poses, g.max_width)).in_collision
        world[name] = query_points_world(poses[name], g, checker.spacing)
    lo = np.min([w.reshape(-1, 3).min(axis=0) for w in world.values()], axis=0)
    hi = np.max([w.reshape(-1, 3).max(axis=0) for w in world.values()], axis=0)

    rows, grids = [], {}
    for spacing in spacings:
        occupancy, _ = timed(lambda spacing=spacing: grid_occupancy(scene, lo, hi, spacing))
        decode_ms = median(lambda spacing=spacing: timed(lambda: grid_occupancy(scene, lo, hi, spacing))[1])
        grids[str(spacing)] = {"corners": int(occupancy.size), "decode_ms": decode_ms}
        for name, g in grippers.items():
            todo = np.flatnonzero(~seen[name])
            largest, _ = timed(lambda name=name, todo=todo, occupancy=occupancy, spacing=spacing: grid_max(occupancy, lo, spacing, world[name][todo]))
            lookup_ms = median(lambda name=name, g=g, todo=todo, occupancy=occupancy, spacing=spacing: timed(
                lambda: (scene.observed.check(poses[name], g, np.full(args.poses, g.max_width)),
                         grid_max(occupancy, lo, spacing, world[name][todo])))[1])
            for margin in margins:
                hit = seen[name].copy()
                hit[todo] = largest >= checker.threshold - margin
                rows.append({"gripper": name, "spacing": spacing, "margin": margin, "lookup_ms": lookup_ms,
                             "exact_ms": exact_ms[name], "agree": float((hit == exact[name]).mean()),
                             "falsely_free": int((~hit & exact[name]).sum()), "falsely_colliding": int((hit & ~exact[name]).sum()),
                             "colliding": int(exact[name].sum())})

    size = hi - lo
    print(f"{args.points} points, {args.poses} grasp-like poses per gripper around the target box, occupancy decoder "
          f"{checker.decoder.name}, threshold {checker.threshold}; grid region {size[0]:.2f} x {size[1]:.2f} x {size[2]:.2f} m "
          f"(every gripper's query points); median of {args.repeats}")
    print(f"{'spacing mm':>10s} {'corners':>8s} {'grid ms':>8s}")
    for spacing, gr in grids.items():
        print(f"{1e3 * float(spacing):10.1f} {gr['corners']:8d} {gr['decode_ms']:8.1f}")
    print(f"{'gripper':15s} {'spacing mm':>10s} {'margin':>6s} {'exact ms':>8s} {'lookup ms':>9s} {'agree':>6s} "
          f"{'falsely free':>12s} {'falsely coll.':>13s} {'colliding':>9s}")
    for r in rows:
        print(f"{r['gripper']:15s} {1e3 * r['spacing']:10.1f} {r['margin']:6.2f} {r['exact_ms']:8.1f} {r['lookup_ms']:9.1f} "
              f"{r['agree']:6.3f} {r['falsely_free']:12d} {r['falsely_colliding']:13d} {r['colliding']:9d}")
    exact_all = sum(exact_ms.values())
    for spacing, gr in grids.items():
        lookups = sum(r["lookup_ms"] for r in rows if r["spacing"] == float(spacing) and r["margin"] == margins[0])
        print(f"three grippers at {1e3 * float(spacing):.1f} mm: exact {exact_all:.1f} ms, grid {gr['decode_ms']:.1f} + lookups "
              f"{lookups:.1f} = {gr['decode_ms'] + lookups:.1f} ms")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"points": args.points, "poses": args.poses, "decoder": checker.decoder.name,
                                    "threshold": checker.threshold, "region_m": size.tolist(), "grids": grids, "rows": rows,
                                    "exact_ms": exact_ms}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
