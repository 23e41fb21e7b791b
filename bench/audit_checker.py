"""How the collision checks treat grasps that are truly feasible: the benchmark's scenes, its oracle's label grasps.

The benchmark's coverage (trials with a feasible grasp among the top 6) is held back by the start collision check
for every method, the oracle's label grasps included. This audit asks how much of that is the checker and how much
the scenes: on the benchmark's trials (the same scene indices, seed, cameras and T_target as `gacgn-sim-eval run`),
it samples label grasps of the target's true mesh that the gripper can make, checks each with ground truth
(PyBullet's exact query of the generated hand, at the start and after T_target: the benchmark's `start_feasible`
and `goal_feasible`), and compares the server's occupancy checker verdicts on the same poses and openings:

- `net`: the network's largest occupancy over the gripper's query points (every point decoded), start scene
  with the target, goal scene without it (as the planner encodes them);
- `observed`: observed points inside the gripper (the checker's exact test of what the camera saw);
- the moved target's check at the goal (the same for every grasp of a trial).

Variants (each a row of the tables), on the same sampled grasps: the opening (w + 2 x margin, capped at the
gripper's max_width; the planner opens w + 1 cm today; a label's w is its contacts' distance, so fingers that
close only 5 mm outside the contacts can touch a target that bulges beyond them), the network's threshold, and a start check that leaves the target out of the
network's scene (its observed points still checked): how many feasible grasps the target's own blurred
occupancy costs. Grasps are checked at the default insertion only (the planner also tries deeper ones); label
grasps whose hand reaches into the table (a box corner below its top) are counted and left out of the sample.

    python bench/audit_checker.py --trials 30 --samples 300 --out runs/audit_checker
    python bench/audit_checker.py --trials 30 --samples 300 --split val --out runs/audit_checker_val

writes audit.json (every figure below, the commit and model checksums) and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
MARGINS = (0.005, 0.01, 0.02, 1.0)
"""Opening margins per side, m: each finger this far from its contact (the planner's width_margin is 5 mm), capped at
the gripper's max_width (1.0: fully open)."""
THRESHOLDS = (0.45, 0.6, 0.75, 0.9)


def hand_below(T_world_base: np.ndarray, openings: np.ndarray, gripper, z: float) -> np.ndarray:
    """(K,) bool: some corner of the gripper's boxes at base poses T_world_base (K, 4, 4) world frame, fingers at
    openings (K,) m, lies below height z (m, world): the hand is inside the table, infeasible whatever else."""
    from gacgn.planning.collision import BOX_SIDES

    boxes = gripper.boxes(gripper.max_width)
    corners = np.array([[x, y, w] for lo, hi in boxes for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for w in (lo[2], hi[2])])
    sides = np.repeat(np.asarray(BOX_SIDES, dtype=np.float64), 8)  # the finger boxes move along x with the opening
    shift = 0.5 * (np.asarray(openings, dtype=np.float64) - gripper.max_width)  # (K,)
    T = np.asarray(T_world_base, dtype=np.float64).reshape(-1, 4, 4)
    heights = corners @ T[:, 2, :3].transpose() + T[:, 2, 3][None, :]  # (C, K) world z of each corner at max_width
    heights += (sides[:, None] * shift[None, :]) * T[:, 2, 0][None, :]
    return heights.min(axis=0) < z


def trial_target(worker, index: int, gripper_name: str):
    """Trial `index`'s scene for `gripper_name` as the benchmark sets it up (gacgn_sim_eval.runner.Worker.setup) and its
    target: (the trial, the GripperSpec, the target's PyBullet body, its labels), or None when the scene failed (as
    in the benchmark, the index is then replaced)."""
    from gacgn.core.grippers import PRESETS
    from gacgn_sim_eval.methods import object_labels

    trial, _ = worker.setup(index, gripper_name)
    if trial is None:
        return None
    labels = object_labels(trial.models[trial.target], worker.cache / "labels")
    return trial, PRESETS[gripper_name], trial.world.objects[trial.target], labels


def _trial_rows(worker, index: int, gripper_name: str, samples: int, checker, margins: tuple[float, ...]) -> dict | None:
    """Ground truth and checker scores of up to `samples` label grasps of trial `index`, per margin; None when
    the scene failed (as in the benchmark, the index is then replaced)."""
    import pybullet as p

    from gacgn.planning.collision import PointCloudScene
    from gacgn.planning.planner import PlanOptions, Scene, _encode_goal
    from gacgn_sim_eval.methods import label_candidates

    target = trial_target(worker, index, gripper_name)
    if target is None:
        return None
    trial, gripper, body, labels = target
    world, obs = trial.world, trial.observation
    cam = obs.T_world_camera[:3, 3]
    scene = Scene.create(obs.points_world, obs.mask, cam)
    start_all = checker.encode(obs.points_world, cam)
    start_others = checker.encode(obs.points_world[~obs.mask], cam)
    goal, target_hits_goal = _encode_goal(scene, obs.T_target, checker, PlanOptions())
    seen_all = PointCloudScene(obs.points_world, min_points=1, score_points=1)
    out = {"trial": index, "target": trial.models[trial.target].spec.object_id, "target_hits_goal": bool(target_hits_goal), "margins": {}}
    rng = np.random.default_rng([index, 7])
    table_top = p.getAABB(world.sim.table, physicsClientId=world.client)[1][2]
    T_base, _, widths, *_ = label_candidates(labels, obs.T_world_object, gripper)  # the planner's width filter
    variants = {m: np.minimum(gripper.max_width, widths + 2.0 * m) for m in margins}
    low = np.zeros(len(T_base), dtype=bool)
    for openings in variants.values():
        low |= hand_below(T_base, openings, gripper, table_top + 0.002)
    out["label_grasps"], out["below_table"] = len(T_base), int(low.sum())
    keep = np.flatnonzero(~low)
    if len(keep) > samples:
        keep = np.sort(rng.choice(keep, samples, replace=False))
    T_base, T_goal = T_base[keep], obs.T_target @ T_base[keep]
    for margin, openings in variants.items():
        openings = openings[keep]
        if not len(T_base):
            out["margins"][str(margin)] = {}
            continue
        gt = [world.checker.check(T, float(o), world.obstacles, body, obs.T_target) for T, o in zip(T_base, openings, strict=True)]
        out["margins"][str(margin)] = {
            "gt_start": [f.start for f in gt],
            "gt_goal": [f.goal for f in gt],
            "net_start": start_all.check(T_base, gripper, openings).score.tolist(),
            "net_start_without_target": start_others.check(T_base, gripper, openings).score.tolist(),
            "seen_start": seen_all.check(T_base, gripper, openings).in_collision.tolist(),
            "net_goal": goal.check(T_goal, gripper, openings).score.tolist(),
        }
    return out


def _opening(margin: float) -> str:
    return "fully open" if margin >= 1.0 else f"w + {200 * margin:g} cm"


def summarise(trials: list[dict], margin: float, threshold: float, target_in_start: bool = True) -> dict:
    """Shares over the sampled grasps of `trials` (and over the trials) at one margin and threshold: how many are
    feasible by ground truth, how many of those the checker keeps, how many infeasible ones it lets through."""
    free = kept = kept_free = n = 0
    start_free = start_kept_free = 0
    ceiling = covered = 0
    for t in trials:
        row = t["margins"].get(str(margin)) or {}
        if not row:
            continue
        gt = np.array(row["gt_start"]) & np.array(row["gt_goal"])
        net_start = np.array(row["net_start" if target_in_start else "net_start_without_target"])
        seen = np.array(row["seen_start"])
        start_ok = (net_start < threshold) & ~seen
        ok = start_ok & (np.array(row["net_goal"]) < threshold) & (not t["target_hits_goal"])
        n += len(gt)
        free += int(gt.sum())
        kept += int(ok.sum())
        kept_free += int((ok & gt).sum())
        start_free += int(np.sum(row["gt_start"]))
        start_kept_free += int((start_ok & np.array(row["gt_start"])).sum())
        ceiling += bool(gt.any())
        covered += bool((ok & gt).any())
    share = lambda a, b: round(a / b, 3) if b else None  # noqa: E731
    return {"grasps": n, "feasible": share(free, n), "kept_of_feasible": share(kept_free, free),
            "start_kept_of_start_free": share(start_kept_free, start_free),
            "precision": share(kept_free, kept), "trials": len(trials),
            "trials_with_a_feasible_grasp": share(ceiling, len(trials)), "trials_with_a_kept_feasible_grasp": share(covered, len(trials))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=30, help="valid trials per gripper (the benchmark's first ones)")
    parser.add_argument("--samples", type=int, default=300, help="label grasps sampled per trial")
    parser.add_argument("--grippers", default="panda,panda_large,robotiq_2f_140")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"),
                        help="the objects' split: test is the benchmark's; choose settings on val")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/audit_checker"))
    args = parser.parse_args(argv)

    from gacgn.core.files import append_jsonl, end_torn_line, read_jsonl
    from gacgn.nets.weights import bundled_weights
    from gacgn.planning.backends import OCCUPANCY_WEIGHTS
    from gacgn.planning.occupancy import OccupancyCollisionChecker
    from gacgn_sim_eval.runner import BenchmarkConfig, Worker, git_state

    commit, dirty = git_state(ROOT)  # of the code that runs (taken before the trials)
    weights = bundled_weights(OCCUPANCY_WEIGHTS)
    deployed = OccupancyCollisionChecker(weights)
    # Every query point decoded (no early stop at the threshold) and the network alone: its exact largest occupancy.
    checker = dataclasses.replace(deployed, threshold=1.01, observed_points=False)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "trials.jsonl"
    end_torn_line(path)  # a killed run's half-written last record is skipped by read_jsonl, then redone
    done = read_jsonl(path)
    from gacgn.data.objects import library

    specs = [s for s in library() if s.split == args.split]  # as test_objects() orders the test split
    worker = Worker("", BenchmarkConfig(), args.out / "cache", specs=specs)
    t0 = time.perf_counter()
    for name in args.grippers.split(","):
        have = {t["trial"] for t in done if t["gripper"] == name}
        valid, index = sum(1 for t in done if t["gripper"] == name and t["status"] == "ok"), 0
        while valid < args.trials and index < 3 * args.trials:
            if index not in have:
                row = _trial_rows(worker, index, name, args.samples, checker, MARGINS)
                record = {"gripper": name, "trial": index, "status": "ok" if row else "scene_failed", "commit": commit, "dirty": dirty,
                          **(row or {})}
                append_jsonl(path, [record])
                done.append(record)
                valid += row is not None
                print(f"{name} trial {index}: {'ok' if row else 'scene failed'} ({time.perf_counter() - t0:.0f} s)", flush=True)
            index += 1
    worker.close()

    made = sorted({(t.get("commit", ""), t.get("dirty", False)) for t in done})
    result = {"records_made_at": [{"commit": c, "dirty": d} for c, d in made], "command": "python bench/audit_checker.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "commit": commit, "dirty": dirty, "occupancy_sha256": deployed.models[0].sha256, "deployed_threshold": deployed.threshold,
              "samples": args.samples, "split": args.split, "insertion": "default only", "grippers": {}}
    for name in args.grippers.split(","):
        trials = [t for t in done if t["gripper"] == name and t["status"] == "ok"][: args.trials]
        rows = {}
        for margin in MARGINS:
            for threshold in (deployed.threshold, *THRESHOLDS[1:]):
                rows[f"{_opening(margin)}, threshold {threshold:g}"] = summarise(trials, margin, threshold)
            rows[f"{_opening(margin)}, threshold {deployed.threshold:g}, start without the target"] = summarise(
                trials, margin, deployed.threshold, target_in_start=False)
        result["grippers"][name] = rows
    (args.out / "audit.json").write_text(json.dumps(result, indent=2))
    lines = [f"# The occupancy checker on feasible grasps ({args.split} objects)", "",
             f"`{result['command']}` (summarised at commit {commit[:7]}{' with local changes' if dirty else ''}; records made at "
             f"{', '.join(c[:7] + (' with local changes' if d else '') for c, d in made) or 'a commit not recorded'}; occupancy model "
             f"{result['occupancy_sha256'][:12]}, deployed threshold {deployed.threshold:g}): the benchmark's scene indices, "
             f"{args.samples} label grasps sampled per trial from those whose hand stays above the table, checked at the default "
             "insertion. *feasible*: share of the sampled grasps free at start and goal by ground truth; *kept of feasible*: "
             "share of those the checker passes at start and goal; *precision*: feasible share of the passed ones; the last two "
             "columns count trials.", ""]
    for name, rows in result["grippers"].items():
        trials = [t for t in done if t["gripper"] == name and t["status"] == "ok"][: args.trials]
        below = sum(t["below_table"] for t in trials) / max(1, sum(t["label_grasps"] for t in trials))
        lines += [f"## {name} ({len(trials)} trials; {below:.0%} of the label grasps reach into the table)", "",
                  "| opening, check | feasible | kept of feasible | start: kept of start-free | precision | trials with a feasible grasp | "
                  "trials with a kept feasible grasp |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {variant} | {r['feasible']} | {r['kept_of_feasible']} | {r['start_kept_of_start_free']} | {r['precision']} | "
                  f"{r['trials_with_a_feasible_grasp']} | {r['trials_with_a_kept_feasible_grasp']} |" for variant, r in rows.items()]
        lines.append("")
    (args.out / "report.md").write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"wrote {args.out / 'audit.json'} and {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
