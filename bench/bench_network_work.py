"""What the network's work buys: the planner's time against its grasps as the learned backend predicts for fewer
points on the target.

The learned backend predicts grasps at `target_contacts` farthest-point samples of the target (768 by default) and
the planner then filters, ranks and collision-checks every candidate they give, so both the network's second stage
and the collision walk scale with that number. On a generated dataset's held-out views, every visible object
(at least 50 points) in turn is the target of a Panda grasp (T_target the identity: the start check decides), planned
once per setting with the bundled models, the settings interleaved per target so that machine noise hits them alike.
Per setting, side by side from one run: the stage times (median ms of the candidates, the collision walk and the
whole call), the share of targets given at least one grasp (coverage), the grasps per target, and how the returned
grasps agree with the view's ground-truth labels: the share whose contact lies within 1 cm of a labelled point of
the target whose baseline is within 30 deg of the grasp's (label precision, over all grasps returned and over each
target's first), and their labels' mean quality.

Left out, and why: the network's input (num_points) and its grouping (centres, neighbours per ball) are fixed by
its training and its compiled shapes; changing them at inference feeds the layers inputs they never saw, so they
are a retraining question, not a setting.

Usage: python bench/bench_network_work.py [--data data/default] [--split test] [--samples 10]
       [--target-contacts 768,512,384,256] [--out runs/bench/network_work.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import subprocess
import sys
import time

import numpy as np

from gacgn.core.files import write_json_atomic
from gacgn.core.grippers import PRESETS
from gacgn.core.neighbours import kdtree
from gacgn.data.samples import load_sample, sample_paths
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import PlanOptions, Scene, plan_grasps

LABEL_RADIUS = 0.01
"""Metres: a grasp's contact agrees with a label within this distance (the paper's radius)."""
LABEL_ANGLE = np.deg2rad(30.0)
"""Radians: and its baseline within this angle of that label's."""


@dataclasses.dataclass
class Target:
    """One target of a held-out view, world frame: the scene, its labelled points (L, 3) m with their baselines
    (L, 3) unit and qualities (L,)."""

    scene: Scene
    label_points: np.ndarray
    label_baselines: np.ndarray
    label_quality: np.ndarray


def held_out_targets(data: pathlib.Path, split: str, samples: int) -> list[Target]:
    """Every visible object of at least 50 points in the first `samples` views of the split, with its labels."""
    paths = sample_paths(data, split)[:samples]
    if not paths:
        raise SystemExit(f"--data: no samples in {data / 'samples' / split}")
    out = []
    for path in paths:
        s = load_sample(path)
        R, t = s.T_world_camera[:3, :3], s.T_world_camera[:3, 3]
        points = (s.points.astype(np.float64) @ R.T + t).astype(np.float32)
        positive, baselines, _, _ = s.dense_grasp_labels()
        quality = s.dense_quality()
        for i in range(len(s.object_ids)):
            mask = s.segmentation == i + 1
            if mask.sum() < 50:
                continue
            labelled = mask & positive
            out.append(Target(Scene.create(points, mask, t), points[labelled].astype(np.float64),
                              baselines[labelled].astype(np.float64) @ R.T, quality[labelled].astype(np.float64)))
    return out


def agreement(target: Target, contacts: np.ndarray, baselines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For K grasps (contacts (K, 3) m, baselines (K, 3) unit, world frame): (K,) bool, a labelled point of the target
    within LABEL_RADIUS has its baseline within LABEL_ANGLE; (K,) the best such label's quality (0 where none)."""
    agree, quality = np.zeros(len(contacts), bool), np.zeros(len(contacts))
    if not len(target.label_points) or not len(contacts):
        return agree, quality
    near = kdtree(target.label_points).query_ball_point(contacts, LABEL_RADIUS)
    for k, idx in enumerate(near):
        if idx:
            idx = np.asarray(idx)
            ok = target.label_baselines[idx] @ baselines[k] >= np.cos(LABEL_ANGLE)
            if ok.any():
                agree[k], quality[k] = True, float(target.label_quality[idx[ok]].max())
    return agree, quality


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=pathlib.Path, default=pathlib.Path("data/default"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--samples", type=int, default=10, help="held-out views")
    parser.add_argument("--target-contacts", default="768,512,384,256", help="comma-separated settings, the backend's own first")
    parser.add_argument("--backend", default="gacgn")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/network_work.json"))
    args = parser.parse_args(argv)
    try:
        settings = [int(v) for v in args.target_contacts.split(",") if v]
    except ValueError:
        parser.error(f"--target-contacts {args.target_contacts!r}: not a comma-separated list of integers")
    if not settings or min(settings) < 1:
        parser.error(f"--target-contacts {args.target_contacts!r}: each must be at least 1")

    registry = default_registry()
    base = registry.backend(args.backend)
    checker = registry.checker("occupancy")
    generators = {n: base if n == base.target_contacts else dataclasses.replace(base, target_contacts=n) for n in settings}
    gripper = PRESETS["panda"]
    targets = held_out_targets(args.data, args.split, args.samples)
    stats = {n: {"candidates": [], "collision": [], "total": [], "grasps": [], "agree": [], "first_agree": [], "quality": []}
             for n in settings}
    for k, target in enumerate(targets):
        options = PlanOptions(max_grasps=20, seed=k)
        for n, generator in generators.items():
            t0 = time.perf_counter()
            result = plan_grasps(target.scene, np.eye(4), gripper, generator, checker, options)
            total = 1e3 * (time.perf_counter() - t0)
            g = result.grasps
            agree, quality = agreement(target, g.contacts, g.T_world_tcp[:, :3, 0])
            s = stats[n]
            s["candidates"].append(result.timings_ms["candidates"])
            s["collision"].append(result.timings_ms["collision"])
            s["total"].append(total)
            s["grasps"].append(len(g))
            s["agree"].extend(agree.tolist())
            s["quality"].extend(quality.tolist())
            if len(g):
                s["first_agree"].append(bool(agree[0]))
    rows = {}
    for n, s in stats.items():
        grasps = np.asarray(s["grasps"])
        rows[str(n)] = {
            "target_contacts": n,
            "candidates_ms_p50": float(np.median(s["candidates"])),
            "collision_ms_p50": float(np.median(s["collision"])),
            "total_ms_p50": float(np.median(s["total"])),
            "coverage": float((grasps > 0).mean()),
            "grasps_per_target": float(grasps.mean()),
            "label_precision": float(np.mean(s["agree"])) if s["agree"] else float("nan"),
            "first_grasp_label_precision": float(np.mean(s["first_agree"])) if s["first_agree"] else float("nan"),
            "label_quality_mean": float(np.mean(s["quality"])) if s["quality"] else float("nan"),
            "grasps_returned": int(grasps.sum()),
        }
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    record = {
        "benchmark": "network_work",
        "commit": commit,
        "data": str(args.data),
        "split": args.split,
        "views": args.samples,
        "targets": len(targets),
        "backend": args.backend,
        "models": {m.name: m.sha256 for c in (base, checker) for m in c.models},
        "gripper": "panda",
        "settings": rows,
    }
    print(f"{len(targets)} targets of {args.samples} {args.split} views of {args.data}, Panda, grasp only; {args.backend}, commit {commit}")
    print(f"{'target pts':>10s}{'cand ms':>9s}{'coll ms':>9s}{'total ms':>10s}{'coverage':>10s}{'grasps':>8s}{'label prec':>12s}"
          f"{'1st prec':>10s}{'quality':>9s}")
    for r in rows.values():
        print(f"{r['target_contacts']:10d}{r['candidates_ms_p50']:9.1f}{r['collision_ms_p50']:9.1f}{r['total_ms_p50']:10.1f}"
              f"{100 * r['coverage']:9.0f}%{r['grasps_per_target']:8.1f}{100 * r['label_precision']:11.1f}%"
              f"{100 * r['first_grasp_label_precision']:9.1f}%{r['label_quality_mean']:9.3f}")
    write_json_atomic(args.out, record)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
