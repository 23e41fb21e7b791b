"""`gacgn-data`: generate a dataset, summarise it, draw a sample.

  gacgn-data generate --scenes N --views V --out DIR [--seed S] [--workers W] [--pairs P] ...
  gacgn-data stats DIR            label counts and width / depth histograms -> DIR/stats.png, DIR/stats.json
  gacgn-data show SAMPLE.npz      the sample's points with some label grasps drawn as grippers -> PNG
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.core.transforms import approach_directions
from gacgn.data.dataset import DatasetConfig, generate
from gacgn.data.labels import GraspLabels, LabelConfig
from gacgn.data.objects import SPLITS
from gacgn.data.samples import load_sample, sample_paths
from gacgn.data.scenes import CameraConfig


def _generate(args: argparse.Namespace) -> int:
    for d in args.objects:
        if not d.is_dir():
            print(f"gacgn-data generate: --objects {d}: not a folder", file=sys.stderr)
            return 2
    if args.object_scale <= 0:
        print(f"gacgn-data generate: --object-scale {args.object_scale}: must be a positive number of metres per unit", file=sys.stderr)
        return 2
    if args.physics_samples < 0:
        print(f"gacgn-data generate: --physics-samples {args.physics_samples}: must be 0 (no physics check) or more", file=sys.stderr)
        return 2
    if args.no_library and not args.objects:
        print("gacgn-data generate: --no-library needs at least one --objects folder", file=sys.stderr)
        return 2
    base = DatasetConfig()
    config = dataclasses.replace(
        base,
        scenes=args.scenes,
        views=args.views,
        seed=args.seed,
        num_points=args.points,
        random_objects=args.random_objects,
        object_limit=args.object_limit,
        objects=tuple(str(d) for d in args.objects),
        object_scale=args.object_scale,
        library_objects=not args.no_library,
        labels=dataclasses.replace(LabelConfig(), num_pairs=args.pairs, friction_coefficient=args.mu),
        physics=dataclasses.replace(base.physics, samples=args.physics_samples),
        camera=dataclasses.replace(CameraConfig(), depth_noise=args.depth_noise),
    )
    try:
        manifest = generate(args.out, config, workers=args.workers, progress=not args.quiet, ray_address=args.ray)
    except ValueError as e:
        print(f"gacgn-data generate: {e}", file=sys.stderr)
        return 2
    s = manifest["samples"]
    print(
        f"{args.out}: {sum(s.values())} samples (train {s['train']}, val {s['val']}, test {s['test']}) from "
        f"{manifest['scenes'].get('ok', 0)} scenes; objects {manifest['objects']['ok']} ok, "
        f"{manifest['objects']['rejected']} rejected, {manifest['objects'].get('unused', 0)} not drawn by any scene (never labelled); scenes skipped {sum(v for k, v in manifest['scenes'].items() if k != 'ok')}; "
        f"views skipped {manifest['skipped_views']}; unstable drops redrawn {manifest['unstable_attempts']}; "
        f"{manifest['bytes'] / 2**20:.0f} MiB; "
        f"{manifest['seconds']['total'] / 60:.1f} min (failures.jsonl lists every skip)"
    )
    if manifest.get("physics"):
        o = manifest["physics"]["overall"]
        print(f"shake test: {o['held']} of {o['executed']} executed labels held ({100 * o['share']:.0f} %); per category and "
              "pad-quality bin in manifest.json")
    return 0


def dataset_stats(root: pathlib.Path, max_samples: int = 300) -> dict:
    """Label counts and width / depth distributions of a dataset (object labels and per-point labels)."""
    widths, depths, positives, points = [], [], [], []
    for path in sorted(p for p in (root / "objects").glob("*.npz") if not p.name.startswith(".")):
        labels = GraspLabels.load(path)
        _, _, w, d = labels.directed()
        reachable = np.isfinite(d).any(axis=1)
        widths.append(w[reachable])
        depths.append(np.nanmin(d[reachable], axis=1))
    counts = {}
    for split in SPLITS:
        paths = sample_paths(root, split)
        counts[split] = len(paths)
        for path in paths[: max_samples // len(SPLITS)]:
            sample = load_sample(path)
            positives.append(len(sample.grasp_index))
            points.append(len(sample.points))
    w = np.concatenate(widths) if widths else np.zeros(0)
    d = np.concatenate(depths) if depths else np.zeros(0)
    panda = PRESETS["panda"]
    return {
        "samples": counts,
        "object_label_pairs": int(len(w) // 2),
        "labelled_point_fraction": float(np.sum(positives) / max(1, np.sum(points))),
        "width_percentiles_m": {str(q): float(np.percentile(w, q)) for q in (5, 25, 50, 75, 95, 99)} if len(w) else {},
        "depth_percentiles_m": {str(q): float(np.percentile(d, q)) for q in (5, 25, 50, 75, 95, 99)} if len(d) else {},
        "share_wider_than_panda": float(np.mean(w > panda.max_width)) if len(w) else 0.0,
        "share_deeper_than_panda": float(np.mean(d > panda.finger_depth)) if len(d) else 0.0,
        "_widths": w,
        "_depths": d,
    }


def _stats(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = pathlib.Path(args.dir)
    stats = dataset_stats(root, args.max_samples)
    w, d = stats.pop("_widths"), stats.pop("_depths")
    panda = PRESETS["panda"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].hist(w * 100, bins=60, range=(0, 25), color="tab:blue")
    axes[0].axvline(panda.max_width * 100, color="k", ls="--", label="Panda max width 8 cm")
    axes[0].set(xlabel="required width w (cm)", ylabel="reachable label pairs (both directions)", title="widths")
    axes[1].hist(d * 100, bins=60, range=(0, 20), color="tab:orange")
    axes[1].axvline(panda.finger_depth * 100, color="k", ls="--", label="Panda finger depth 4.6 cm")
    axes[1].set(xlabel="smallest required finger depth d (cm)", title="finger depths")
    for ax in axes:
        ax.legend()
    fig.suptitle(
        f"{root.name}: {sum(stats['samples'].values())} samples, {stats['object_label_pairs']} object label pairs; "
        f"{100 * stats['share_wider_than_panda']:.0f} % wider and {100 * stats['share_deeper_than_panda']:.0f} % deeper than the Panda allows"
    )
    fig.tight_layout()
    out = pathlib.Path(args.out) if args.out else root / "stats.png"
    fig.savefig(out, dpi=110)
    (out.with_suffix(".json")).write_text(json.dumps(stats, indent=2))
    print(json.dumps(stats, indent=2))
    print(f"wrote {out}")
    return 0


def draw_sample(path: pathlib.Path, out: pathlib.Path, grasps: int = 12, seed: int = 0) -> None:
    """Project the sample's points and `grasps` label grasps (as parallel-jaw outlines) into its camera."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sample = load_sample(path)
    K = sample.intrinsics

    def project(p: np.ndarray) -> np.ndarray:
        uvw = p @ K.T
        return uvw[:, :2] / uvw[:, 2:3]

    uv = project(sample.points)
    fig, ax = plt.subplots(figsize=(8, 6))
    ax.scatter(uv[:, 0], uv[:, 1], c=sample.segmentation, s=0.5, cmap="tab20")
    rng = np.random.default_rng(seed)
    if len(sample.grasp_index):
        pick = rng.choice(len(sample.grasp_index), min(grasps, len(sample.grasp_index)), replace=False)
        for i in pick:
            c = sample.points[sample.grasp_index[i]].astype(np.float64)
            b = sample.grasp_baselines[i].astype(np.float64)
            w = float(sample.grasp_widths[i])
            depth = sample.grasp_depths[i]
            k = int(np.nanargmin(np.where(np.isfinite(depth), depth, np.inf)))
            a = approach_directions(b[None], len(depth))[0, k]
            d = max(float(depth[k]), 0.01)
            # Outline: two fingers of length d + 2 cm from the contact level back along -a, and the palm.
            f1, f2 = c, c + w * b
            back = (d + 0.02) * a
            outline = np.array([f1 + 0.01 * a, f1 - back, f2 - back, f2 + 0.01 * a])
            xy = project(outline)
            ax.plot(xy[:, 0], xy[:, 1], "-", lw=1.2)
            ax.plot(*project(c[None])[0], "k.", ms=3)
    ax.set_xlim(0, 2 * K[0, 2])
    ax.set_ylim(2 * K[1, 2], 0)
    ax.set_aspect("equal")
    ax.set_title(f"{path.name}: {len(sample.points)} points, {len(sample.grasp_index)} labelled; {grasps} label grasps")
    fig.tight_layout()
    fig.savefig(out, dpi=80)


def _show(args: argparse.Namespace) -> int:
    path = pathlib.Path(args.sample)
    out = pathlib.Path(args.out) if args.out else path.with_suffix(".png")
    draw_sample(path, out, args.grasps, args.seed)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gacgn-data", description="GACGN training data")
    sub = parser.add_subparsers(dest="command", required=True)
    base = DatasetConfig()
    g = sub.add_parser("generate", help="generate or resume a dataset")
    g.add_argument("--out", required=True, type=pathlib.Path)
    g.add_argument("--scenes", type=int, default=base.scenes)
    g.add_argument("--views", type=int, default=base.views)
    g.add_argument("--seed", type=int, default=base.seed)
    g.add_argument("--workers", type=int, default=None, help="processes, or Ray actors with --ray (default: all cores)")
    g.add_argument("--ray", default="", metavar="ADDRESS",
                   help="run the workers as Ray actors: 'local' (a Ray instance on this machine), 'auto' (the cluster this "
                        "machine is in) or a cluster's address; the output folder must be one shared path on every node")
    g.add_argument("--points", type=int, default=base.num_points, help="points kept per view")
    g.add_argument("--pairs", type=int, default=base.labels.num_pairs, help="antipodal pairs per object (paper: 100000)")
    g.add_argument("--mu", type=float, default=base.labels.friction_coefficient, help="friction coefficient")
    g.add_argument("--physics-samples", type=int, default=base.physics.samples,
                   help="labels per object executed in the shake test (failed ones dropped, the rest weighted by their "
                        "estimated hold probability); 0: no physics check")
    g.add_argument("--random-objects", type=int, default=base.random_objects, help="random_urdfs in the pool")
    g.add_argument("--object-limit", type=int, default=0, help="use only this many objects (quick runs)")
    g.add_argument("--depth-noise", action="store_true", help="add a structured-light depth noise model")
    g.add_argument("--objects", type=pathlib.Path, action="append", default=[],
                   help="a folder of your own .obj / .stl / .ply meshes to add to the objects (repeatable)")
    g.add_argument("--object-scale", type=float, default=1.0, help="metres per mesh unit of --objects (0.001 for millimetres)")
    g.add_argument("--no-library", action="store_true", help="draw the scenes from the --objects meshes alone")
    g.add_argument("--quiet", action="store_true", help="no progress bars")
    g.set_defaults(func=_generate)
    s = sub.add_parser("stats", help="label counts and width / depth histograms")
    s.add_argument("dir")
    s.add_argument("--out", default="")
    s.add_argument("--max-samples", type=int, default=300)
    s.set_defaults(func=_stats)
    v = sub.add_parser("show", help="draw a sample with label grasps")
    v.add_argument("sample")
    v.add_argument("--out", default="")
    v.add_argument("--grasps", type=int, default=12)
    v.add_argument("--seed", type=int, default=0)
    v.set_defaults(func=_show)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
