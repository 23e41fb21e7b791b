"""How well the learned backends' widths match the geometry: signed error and MAE against ray-cast truth.

On synthetic table scenes (gacgn.data.synthetic.table_scene, known meshes) or, with --data, on a
generated dataset's held-out views (its object meshes at their recorded poses), each object in turn is the
target; the backend's candidates on it (before any gripper filter) get a true width by casting a
ray from the contact along the candidate's baseline b (as the backend returns it) into the object's mesh (the distance to where
the ray leaves the object: what the fingers must span along that b). Reports, per backend, the
median signed error (prediction - truth) and the MAE of the gripper-agnostic width (asked for a
gripper that opens to the network's largest width), and for the Panda (asked for the Panda: a
backend with width bins answers with the width within its range where that is likely): the share
of candidates its width filter keeps against the share it would keep with true widths, the
filter's precision (kept candidates whose true width fits) and recall (candidates that truly fit
and are kept), and the width MAE of the kept candidates. With --fit-thresholds T1,T2,... the Panda
columns are repeated for each fit threshold of the width filter (LearnedBackendConfig.fit_threshold:
how likely a grasp's width must be to fit before the Panda is offered it), the same candidates for
each: the precision-recall trade-off of that one setting.

Usage: python bench/eval_widths.py [--scenes 4] [--data data/default --split test] [--backends gacgn,gacgn_panda]
       [--fit-thresholds 0.2,0.3,0.5] [--weights-dir DIR] [--out runs/eval_widths/widths.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np
import trimesh

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import GraspCandidates, PlanOptions, Scene


def true_widths(candidates: GraspCandidates, mesh) -> np.ndarray:
    """(K,) distance (m) from each contact along its baseline to where the ray leaves `mesh`; NaN when it
    misses (the baseline points away from the object)."""
    start = candidates.contacts + 0.002 * candidates.baselines  # just inside the surface
    locations, index, _ = mesh.ray.intersects_location(start, candidates.baselines, multiple_hits=False)
    out = np.full(len(candidates), np.nan)
    out[index] = np.linalg.norm(locations - candidates.contacts[index], axis=1)
    return out


def synthetic_targets(scenes: int):
    """(seed, Scene, mesh) for every object of synthetic table scenes 0..scenes-1 (world frame)."""
    for seed in range(scenes):
        sc = synthetic.table_scene(seed=seed, resolution=(320, 240))
        for obj, mesh in enumerate(sc.meshes):
            yield seed, Scene.create(sc.points_world, sc.mask(obj), sc.T_world_camera[:3, 3]), mesh


def dataset_targets(data: pathlib.Path, split: str, samples: int):
    """(index, Scene, mesh) for every visible object of the first `samples` views of a dataset split."""
    from gacgn.data.samples import load_sample, sample_paths

    paths = sample_paths(data, split)[:samples]  # never a killed writer's temporary
    if not paths:
        raise SystemExit(f"--data: no samples in {data / 'samples' / split}")
    for k, path in enumerate(paths):
        sample = load_sample(path)
        T = sample.T_world_camera
        points = (sample.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        for i, object_id in enumerate(sample.object_ids):
            mask = sample.segmentation == i + 1
            if mask.sum() < 50:
                continue
            mesh = trimesh.load(data / "objects" / f"{object_id}.obj", force="mesh")
            mesh.apply_transform(sample.object_poses[i])
            yield k, Scene.create(points, mask, T[:3, 3]), mesh


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4, help="synthetic scenes (seeds 0..n-1), every object a target")
    parser.add_argument("--data", type=pathlib.Path, default=None, help="a generated dataset instead of synthetic scenes")
    parser.add_argument("--split", default="test")
    parser.add_argument("--samples", type=int, default=20, help="views of the split (with --data)")
    parser.add_argument("--backends", default="", help="comma-separated (default: every learned backend the registry has)")
    parser.add_argument("--weights-dir", type=pathlib.Path, default=None,
                        help="the learned backends' weights from this folder (as gacgn-server --weights) instead of the bundled ones")
    parser.add_argument("--fit-thresholds", default="", help="comma-separated fit thresholds to sweep (default: each backend's own)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/eval_widths/widths.json"))
    args = parser.parse_args(argv)
    try:
        sweep = [float(t) for t in args.fit_thresholds.split(",") if t]
    except ValueError:
        parser.error(f"--fit-thresholds {args.fit_thresholds!r}: not a comma-separated list of numbers")
    if any(not 0.0 < t <= 1.0 for t in sweep):
        parser.error(f"--fit-thresholds {args.fit_thresholds!r}: each must lie in (0, 1]")
    if args.weights_dir is not None and not args.weights_dir.is_dir():
        parser.error(f"--weights-dir {args.weights_dir}: not a folder")
    registry = default_registry(weights_dir=args.weights_dir or "")
    names = [b for b in args.backends.split(",") if b] or [b for b in registry.backends if b.startswith("gacgn")]
    panda = PRESETS["panda"]
    limit = panda.max_width - PlanOptions().width_margin
    results = {}
    for name in names:
        generator = registry.backend(name)
        thresholds = sweep or [generator.fit_threshold]
        # The same seed samples the same candidates for either gripper; only widths and scores differ.
        any_width = dataclasses.replace(panda, max_width=generator.config.max_width + 1.0)
        truths, wide, narrow = [], [], {t: [] for t in thresholds}
        targets = synthetic_targets(args.scenes) if args.data is None else dataset_targets(args.data, args.split, args.samples)
        for seed, scene, mesh in targets:
            cands = generator.generate(scene, any_width, np.random.default_rng(seed))
            on = scene.target_mask[cands.contact_indices]
            cands = cands.subset(on)
            truth = true_widths(cands, mesh)
            ok = np.isfinite(truth)
            truths.append(truth[ok])
            wide.append(cands.widths[ok])
            own = generator.fit_threshold
            for threshold in thresholds:
                generator.fit_threshold = threshold
                narrow[threshold].append(generator.generate(scene, panda, np.random.default_rng(seed)).subset(on).widths[ok])
            generator.fit_threshold = own
        t, w = np.concatenate(truths), np.concatenate(wide)
        for threshold in thresholds:
            p = np.concatenate(narrow[threshold])
            kept, fits = p <= limit, t <= limit
            key = name if len(thresholds) == 1 else f"{name}@{threshold:g}"
            results[key] = {
                "fit_threshold": threshold,
                "weights_sha256": generator.models[0].sha256 if generator.models else "",
                "candidates": int(len(t)),
                "median_signed_error_m": float(np.median(w - t)),
                "mae_m": float(np.abs(w - t).mean()),
                "true_width_median_m": float(np.median(t)),
                "panda_kept_predicted": float(kept.mean()),
                "panda_kept_if_true": float(fits.mean()),
                "panda_precision": float((kept & fits).sum() / max(kept.sum(), 1)),
                "panda_recall": float((kept & fits).sum() / max(fits.sum(), 1)),
                "panda_kept_mae_m": float(np.abs(p - t)[kept].mean()) if kept.any() else float("nan"),
            }
    source = f"{args.scenes} synthetic scenes" if args.data is None else f"{args.samples} {args.split} views of {args.data}"
    print(f"{source}, every object a target; widths along the predicted baseline vs ray-cast truth")
    print(
        f"{'backend':18s}{'n':>7s}{'bias cm':>9s}{'MAE cm':>8s}{'true med cm':>12s}{'Panda keeps':>12s}{'if true':>9s}"
        f"{'precision':>10s}{'recall':>8s}{'kept MAE cm':>12s}"
    )
    for name, r in results.items():
        print(
            f"{name:18s}{r['candidates']:7d}{100 * r['median_signed_error_m']:9.1f}{100 * r['mae_m']:8.1f}"
            f"{100 * r['true_width_median_m']:12.1f}{100 * r['panda_kept_predicted']:11.0f}%{100 * r['panda_kept_if_true']:8.0f}%"
            f"{100 * r['panda_precision']:9.0f}%{100 * r['panda_recall']:7.0f}%{100 * r['panda_kept_mae_m']:12.1f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"source": source, "backends": results}, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
