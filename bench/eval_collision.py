"""Collision checkers against ground truth: the learned occupancy checker vs the point-cloud checker.

Usage: python bench/eval_collision.py [--scenes 30] [--poses 200] [--split test] [--out runs/eval_collision]
       python bench/eval_collision.py --split val --calibrate    # choose the occupancy checker's threshold

On held-out scenes (test-split objects, settled in PyBullet, one random view), gripper base poses
are sampled near the objects (TCP 0-8 cm off a surface point, random approach and opening) and
labelled with PyBullet's exact collision query of the generated hand (gacgn_sim_eval.ground_truth).
A ground-truth collision is *occluded* when none of its contact points lies within 5 mm of an
observed point: the camera never saw what the gripper hits. For each checker the report gives
precision, recall and accuracy overall, recall on occluded collisions, and the share of free poses
it rejects, and for the occupancy checker the same at a sweep of thresholds. With --split val
--calibrate, the threshold with the best occluded balanced accuracy (the mean of the recall on
occluded collisions, the checker's purpose, and the share of free poses kept; the observed points
catch visible collisions either way) on validation objects is written into the bundled weights as
`collision_threshold`, which the checker then uses; the test split reports it. Writes report.md and
metrics.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
import pybullet as p
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gacgn.core.grippers import PRESETS
from gacgn.data.objects import build_with_mass, library
from gacgn.data.scenes import CameraConfig, SceneConfig, Simulator, UnstableScene, render, sample_camera
from gacgn.nets.weights import sha256_of
from gacgn.planning.backends import default_registry
from gacgn_sim_eval.ground_truth import GroundTruthChecker

THRESHOLDS = np.round(np.arange(0.3, 0.96, 0.05), 2)
"""Occupancy thresholds of the sweep."""


def sample_poses(meshes: list[trimesh.Trimesh], gripper, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Base poses (count, 4, 4) whose TCP lies 0-8 cm off the objects' surfaces, and openings (count,)."""
    areas = np.array([m.area for m in meshes])
    which = rng.choice(len(meshes), count, p=areas / areas.sum())
    poses = np.zeros((count, 4, 4))
    for i, k in enumerate(which):
        point, face = trimesh.sample.sample_surface(meshes[k], 1, seed=int(rng.integers(2**31)))
        R = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        if R[2, 2] > 0:  # mostly approach from above, as grasps do
            R[:, 1:] *= -1
        # From touching the surface to 8 cm off it: most poses collide (about 88 % with panda_large), many of them
        # only slightly, which is where checkers disagree; the balanced accuracy of --calibrate ignores the ratio.
        tcp = point[0] + meshes[k].face_normals[face[0]] * rng.uniform(0.0, 0.08)
        depth = gripper.palm_height + gripper.finger_depth * rng.uniform(0.5, 1.0)
        poses[i] = np.eye(4)
        poses[i, :3, :3] = R
        poses[i, :3, 3] = tcp - depth * R[:, 2]
    openings = rng.uniform(0.3, 1.0, count) * gripper.max_width
    return poses, openings


def update_card(card: pathlib.Path, old_digest: str, new_digest: str, best: dict, args: argparse.Namespace) -> None:
    """Keep the model card true to the rewritten weights: the new sha256 and the calibrated threshold."""
    if not card.exists():
        return
    lines = [ln for ln in card.read_text().replace(old_digest, new_digest).splitlines() if not ln.startswith("- collision threshold:")]
    at = next((i + 1 for i, ln in enumerate(lines) if ln.startswith("- command:")), len(lines))
    lines.insert(at, f"- collision threshold: {best['threshold']} (`python bench/eval_collision.py --split val --calibrate --scenes {args.scenes} "
                     f"--poses {args.poses} --gripper {args.gripper}`: best occluded balanced accuracy {best['occluded_balanced_accuracy']:.3f} on validation objects: "
                     f"recall {best['recall']:.3f}, on occluded collisions {best['occluded_recall']:.3f}, free poses rejected {best['free_rejected']:.3f})")
    card.write_text("\n".join(lines) + "\n")


def rates(pred: np.ndarray, truth: np.ndarray) -> dict:
    tp, fp = int((pred & truth).sum()), int((pred & ~truth).sum())
    fn, tn = int((~pred & truth).sum()), int((~pred & ~truth).sum())
    return {
        "precision": tp / (tp + fp) if tp + fp else float("nan"),
        "recall": tp / (tp + fn) if tp + fn else float("nan"),
        "accuracy": (tp + tn) / len(pred) if len(pred) else float("nan"),
        "free_rejected": fp / (fp + tn) if fp + tn else float("nan"),
        "counts": {"tp": tp, "fp": fp, "fn": fn, "tn": tn},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--poses", type=int, default=200, help="poses per scene")
    parser.add_argument("--gripper", default="panda_large")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="test", choices=("val", "test"), help="objects of this split of the library")
    parser.add_argument("--calibrate", action="store_true", help="(val only) store the best threshold in the occupancy weights")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/eval_collision"))
    args = parser.parse_args(argv)
    if args.calibrate and args.split != "val":
        parser.error("--calibrate chooses a threshold on validation objects: use it with --split val")
    args.out.mkdir(parents=True, exist_ok=True)
    gripper = PRESETS[args.gripper]
    registry = default_registry()
    checkers = registry.checkers
    sim = Simulator(args.out / "objects", SceneConfig())
    camera = CameraConfig()
    specs = [s for s in library() if s.split == args.split]
    truth, occluded, predictions = [], [], {name: [] for name in checkers}
    scores = {name: [] for name in checkers}
    rng = np.random.default_rng(args.seed)
    for scene_index in range(args.scenes):
        n = int(rng.integers(4, 8))
        models = [build_with_mass(specs[i]) for i in rng.choice(len(specs), n, replace=False)]
        try:
            settled = sim.settle(models, rng)
        except UnstableScene:
            continue
        meshes = settled.posed_meshes()
        view = render(meshes, sample_camera(camera, rng), camera)
        T_wc = view.T_world_camera
        points_world = view.points_camera.astype(np.float64) @ T_wc[:3, :3].T + T_wc[:3, 3]
        observed = cKDTree(points_world)
        gt = GroundTruthChecker(sim.client, gripper)
        obstacles = [sim.table, *sim.bodies]
        poses, openings = sample_poses(meshes, gripper, args.poses, rng)
        for T, opening in zip(poses, openings, strict=True):
            gt._place(T, float(opening))
            contacts = [pt for o in obstacles for pt in p.getClosestPoints(gt.hand, o, distance=0.0, physicsClientId=sim.client) if pt[8] < -gt.tolerance]
            truth.append(bool(contacts))
            if contacts:
                on_b = np.array([pt[6] for pt in contacts])
                dist, _ = observed.query(on_b, k=1)
                occluded.append(bool((dist > 0.005).all()))
            else:
                occluded.append(False)
        for name, checker in checkers.items():
            model = checker.encode(points_world.astype(np.float32), T_wc[:3, 3])
            result = model.check(poses, gripper, openings)
            predictions[name].append(result.in_collision)
            scores[name].append(result.score)
        print(f"scene {scene_index + 1}/{args.scenes}: {sum(truth)} of {len(truth)} poses colliding so far", flush=True)
    truth_a, occluded_a = np.array(truth), np.array(occluded)
    metrics = {"poses": len(truth_a), "colliding": int(truth_a.sum()), "occluded_collisions": int(occluded_a.sum()), "checkers": {}}
    for name, preds in predictions.items():
        pred = np.concatenate(preds) if preds else np.zeros(0, bool)
        metrics["checkers"][name] = {
            "overall": rates(pred, truth_a),
            "occluded_recall": float(pred[occluded_a].mean()) if occluded_a.any() else float("nan"),
            "visible_recall": float(pred[truth_a & ~occluded_a].mean()) if (truth_a & ~occluded_a).any() else float("nan"),
        }
    sweep = []
    if "occupancy" in checkers and scores["occupancy"]:
        occ = np.concatenate(scores["occupancy"])
        for t in THRESHOLDS:
            r = rates(occ >= t, truth_a)
            occluded_recall = float((occ[occluded_a] >= t).mean()) if occluded_a.any() else float("nan")
            kept = 1.0 - r["free_rejected"]
            sweep.append({"threshold": float(t), "recall": r["recall"], "occluded_recall": occluded_recall, "free_rejected": r["free_rejected"],
                          "accuracy": r["accuracy"], "balanced_accuracy": 0.5 * (r["recall"] + kept), "occluded_balanced_accuracy": 0.5 * (occluded_recall + kept)})
        metrics["occupancy_sweep"] = sweep
        if args.calibrate:
            best = max(sweep, key=lambda row: row["occluded_balanced_accuracy"])
            weights = checkers["occupancy"].weights
            blob = torch.load(weights, map_location="cpu", weights_only=True)
            blob["collision_threshold"] = best["threshold"]
            old_digest = sha256_of(weights)
            torch.save(blob, weights)
            update_card(weights.with_suffix(".md"), old_digest, sha256_of(weights), best, args)
            metrics["calibrated_threshold"] = best["threshold"]
            print(f"wrote collision_threshold {best['threshold']} into {weights}")
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    lines = [
        "# Collision checkers against ground truth",
        "",
        f"`python bench/eval_collision.py --scenes {args.scenes} --poses {args.poses} --gripper {args.gripper} --seed {args.seed} --split {args.split}"
        f"{' --calibrate' if args.calibrate else ''}`: {args.split}-split objects, {metrics['poses']} poses, {metrics['colliding']} colliding, {metrics['occluded_collisions']} of them with occluded geometry only.",
        "",
        "| checker | precision | recall | accuracy | recall, occluded collisions | recall, visible collisions | free poses rejected |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics["checkers"].items():
        o = m["overall"]
        lines.append(
            f"| {name} | {o['precision']:.3f} | {o['recall']:.3f} | {o['accuracy']:.3f} | {m['occluded_recall']:.3f} | "
            f"{m['visible_recall']:.3f} | {o['free_rejected']:.3f} |"
        )
    if sweep:
        lines += ["", f"The occupancy checker at other thresholds (in use: {checkers['occupancy'].threshold}):", "",
                  "| threshold | recall | recall, occluded | free poses rejected | accuracy | balanced accuracy | occluded balanced accuracy |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['threshold']:.2f} | {r['recall']:.3f} | {r['occluded_recall']:.3f} | {r['free_rejected']:.3f} | {r['accuracy']:.3f} | "
                  f"{r['balanced_accuracy']:.3f} | {r['occluded_balanced_accuracy']:.3f} |" for r in sweep]
        if args.calibrate:
            lines += ["", f"Calibrated: `collision_threshold` = {metrics['calibrated_threshold']} stored in `{checkers['occupancy'].weights.name}`."]
    (args.out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
