"""How many of the benchmark's trials have a feasible grasp at all: a ceiling on its coverage, from label grasps.

The benchmark counts a trial covered when a method's top grasps include one that is free at the start and after
T_target by ground truth (`gacgn-sim-eval run`'s "trials with a feasible grasp"). This asks whether such a grasp
exists for any method. On the benchmark's trials (the same scene indices, seed, cameras and T_target) it takes the
label grasps of the target's true mesh that the gripper's width and finger depth allow (the oracle's candidates),
leaves out those whose hand reaches INTO_TABLE into the table at every opening and insertion tried (ground truth would
find them in collision), samples up to --samples of
the rest per trial, and checks them with ground truth (PyBullet's exact query of the generated hand, the benchmark's
`start_feasible` and `goal_feasible`) at each insertion of INSERTIONS and each opening of OPENINGS, in a random order,
stopping at the first feasible one. A trial with none has no feasible grasp in the sampled label set: the share of
trials with one is a ceiling on what the checker and the ranking can cover, and its interval says how firm it is.

With the records of a benchmark run (--records, its trials.jsonl; the same trial indices), each method's coverage
is set beside the ceiling, and trials a method covered although the sampled labels have no feasible grasp are
counted: where there are any, the label set does not bound what a planner finds there.

    python bench/coverage_ceiling.py --trials 60 --samples 200000 --keep 64 --records docs/reports/sim_eval/trials.jsonl --out runs/coverage_ceiling

With --keep N the search goes on to N feasible label grasps per trial (one per label, each at the first insertion and
opening where it is free) and the deployed occupancy checker is asked about each, as the planner asks it: the trials
where it passes one of them bound what a perfect ranking of perfect candidates would cover through this checker (a
lower bound on that, rising with N).

Writes trials_<gripper>.jsonl (one record per trial, resumable: a rerun continues where a killed one stopped),
ceiling.json (every figure, the commit and the inputs) and report.md, and prints the table.
"""

from __future__ import annotations

import argparse
import functools
import json
import pathlib
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from audit_checker import hand_below, trial_target  # noqa: E402 - the benchmark's trials and table test, shared

ROOT = pathlib.Path(__file__).resolve().parents[1]
INSERTIONS = (0.75, 0.9, 0.5)
"""Where the contacts sit along the fingers (gacgn.core.grippers.base_poses' fraction): the planner's two
(CONTACT_FRACTIONS), then a shallower grasp that it does not try, which keeps the hand higher above the table."""
INTO_TABLE = 0.003
"""m: a grasp whose hand has a box corner this far below the table top at an insertion and opening is not checked there:
ground truth finds it in collision (it allows 1 mm of penetration), so leaving it out changes no verdict."""
OPENINGS = ("planner", "fully open")
"""The planner's opening (the label's width plus 5 mm per finger, capped at the gripper's max_width), then fully open."""


@functools.lru_cache(maxsize=1)
def deployed_checker():
    """The server's default collision checker (the bundled occupancy network at its calibrated threshold)."""
    from gacgn.nets.weights import bundled_weights
    from gacgn.planning.backends import OCCUPANCY_WEIGHTS
    from gacgn.planning.occupancy import OccupancyCollisionChecker

    return OccupancyCollisionChecker(bundled_weights(OCCUPANCY_WEIGHTS))


def trial_record(worker, index: int, gripper_name: str, samples: int, keep: int = 1) -> dict | None:
    """Trial `index`'s search for feasible label grasps (up to `keep`, one per label, each at the first insertion and
    opening where ground truth finds it free), with the deployed checker's verdict on each as the planner asks it (the
    start scene with the target, the goal scene without it); None when the scene failed (the benchmark replaces it)."""
    import pybullet as p

    from gacgn.core.grippers import base_poses
    from gacgn.planning.planner import PlanOptions, Scene, _encode_goal, grasp_frames
    from gacgn_sim_eval.methods import gripper_label_grasps

    target = trial_target(worker, index, gripper_name)
    if target is None:
        return None
    trial, gripper, body, labels = target
    world, obs = trial.world, trial.observation
    c, planner_openings = gripper_label_grasps(labels, obs.T_world_object, gripper)
    T_tcp = grasp_frames(c)
    openings = {"planner": planner_openings, "fully open": np.full(len(c), gripper.max_width)}
    poses = {f: base_poses(T_tcp, gripper, c.depths, f) for f in INSERTIONS}
    table_top = p.getAABB(world.sim.table, physicsClientId=world.client)[1][2]
    above = {(f, o): ~hand_below(poses[f], openings[o], gripper, table_top - INTO_TABLE) for f in INSERTIONS for o in OPENINGS}
    candidates = np.flatnonzero(np.any(list(above.values()), axis=0)) if len(c) else np.zeros(0, dtype=np.int64)
    rng = np.random.default_rng([index, 11])
    order = rng.permutation(candidates)[:samples]
    record = {"trial": index, "target": trial.models[trial.target].spec.object_id, "label_grasps": len(c),
              "above_table": int(len(candidates)), "sampled": int(len(order)), "checks": 0, "feasible": False, "found": None,
              "feasible_found": 0, "checker_kept": 0}
    t0 = time.perf_counter()
    found = []
    for i in order:
        variant = next(((f, o) for f in INSERTIONS for o in OPENINGS if above[(f, o)][i] and _free(world, obs, body, poses[f][i],
                                                                                                    openings[o][i], record)), None)
        if variant is not None:
            found.append((int(i), *variant))
            if len(found) >= keep:
                break
    record["check_s"] = round(time.perf_counter() - t0, 2)
    if found:
        i, f, o = found[0]
        record.update(feasible=True, feasible_found=len(found),
                      found={"label": i, "insertion": f, "opening": o, "width": float(c.widths[i])})
        checker = deployed_checker()
        cam = obs.T_world_camera[:3, 3]
        start = checker.encode(obs.points_world, cam)
        goal, target_hits_goal = _encode_goal(Scene.create(obs.points_world, obs.mask, cam), obs.T_target, checker, PlanOptions())
        T = np.stack([poses[f][i] for i, f, _ in found])
        widths = np.array([openings[o][i] for i, _, o in found])
        free = ~start.check(T, gripper, widths).in_collision & ~goal.check(obs.T_target @ T, gripper, widths).in_collision
        record["checker_kept"] = 0 if target_hits_goal else int(free.sum())
    return record


def _free(world, obs, body, T_world_base: np.ndarray, opening: float, record: dict) -> bool:
    """Whether ground truth finds the hand at T_world_base (4, 4), fingers at `opening` m, free at the start and the goal
    (counting the check in record["checks"])."""
    record["checks"] += 1
    result = world.checker.check(T_world_base, float(opening), world.obstacles, body, obs.T_target)
    return bool(result.start and result.goal)


def run_gripper(gripper_name: str, trials: int, samples: int, split: str, out: pathlib.Path, keep: int = 1) -> str:
    """Records for the first `trials` valid trials of `gripper_name` in out/trials_<gripper>.jsonl (those there are kept)."""
    from gacgn.core.files import append_jsonl, end_torn_line, read_jsonl
    from gacgn.data.objects import library
    from gacgn_sim_eval.runner import BenchmarkConfig, Worker, git_state

    commit, dirty = git_state(ROOT)
    path = out / f"trials_{gripper_name}.jsonl"
    end_torn_line(path)  # a killed run's half-written last record is skipped by read_jsonl, then redone
    done = read_jsonl(path)
    have = {t["trial"] for t in done}
    valid = sum(1 for t in done if t["status"] == "ok")
    specs = [s for s in library() if s.split == split]  # as test_objects() orders the test split
    worker = Worker("", BenchmarkConfig(), out / "cache", specs=specs)
    index, t0 = 0, time.perf_counter()
    try:
        while valid < trials and index < 3 * trials:
            if index not in have:
                row = trial_record(worker, index, gripper_name, samples, keep)
                record = {"gripper": gripper_name, "trial": index, "status": "ok" if row else "scene_failed", "commit": commit,
                          "dirty": dirty, "samples": samples, "keep": keep, **(row or {})}
                append_jsonl(path, [record])
                valid += row is not None
                state = "scene failed" if row is None else ("feasible" if row["feasible"] else "none feasible")
                print(f"{gripper_name} trial {index}: {state} ({time.perf_counter() - t0:.0f} s)", flush=True)
            index += 1
    finally:
        worker.close()
    return gripper_name


def covered_by_method(records_path: pathlib.Path, gripper_name: str) -> dict[str, dict[int, tuple[str, bool]]]:
    """From a benchmark run's trials.jsonl: per method, trial index -> (target id, whether a proposed grasp was free at the
    start and the goal by ground truth), for `gripper_name`'s valid trials."""
    out: dict[str, dict[int, tuple[str, bool]]] = {}
    for line in records_path.read_text().splitlines():
        r = json.loads(line)
        if r.get("gripper") != gripper_name or r.get("status") != "ok":
            continue
        feasible = any(g.get("start_feasible") and g.get("goal_feasible") for g in r.get("grasps", []))
        out.setdefault(r["method"], {})[r["trial"]] = (r["target"], feasible)
    return out


def summarise(trials: list[dict], methods: dict[str, dict[int, tuple[str, bool]]]) -> dict:
    """The ceiling (trials with a feasible sampled label grasp, Wilson 95 %), the trials where the deployed checker passes
    one of the feasible grasps found, and, per method of a benchmark run, its
    coverage on the same trials and the trials it covered where the sampled labels have no feasible grasp."""
    from gacgn_sim_eval.metrics import wilson

    n = len(trials)
    feasible = {t["trial"] for t in trials if t["feasible"]}
    rate, low, high = wilson(len(feasible), n)
    passed = sum(1 for t in trials if t.get("checker_kept", 0) > 0)
    found = [t["found"] for t in trials if t["feasible"]]
    result = {"trials": n, "with_a_feasible_grasp": len(feasible), "ceiling": [rate, low, high],
              "checker_passes_a_found_grasp": passed, "checker_passes": list(wilson(passed, n)),
              "found_at": {f"{f} insertion, {o}": sum(1 for x in found if x["insertion"] == f and x["opening"] == o)
                           for f in INSERTIONS for o in OPENINGS},
              "checks_median": float(np.median([t["checks"] for t in trials])) if trials else 0.0, "methods": {}}
    for method, by_trial in methods.items():
        rows = [(t, by_trial[t["trial"]]) for t in trials if t["trial"] in by_trial]
        mismatched = [t["trial"] for t, (target, _) in rows if target != t["target"]]
        if mismatched:
            raise ValueError(f"the records' targets differ from these trials' at trials {mismatched[:5]} ({method}): "
                             "not the same scenes (seed, objects or code)")
        covered = {t["trial"] for t, (_, ok) in rows if ok}
        m_rate, m_low, m_high = wilson(len(covered), len(rows))
        result["methods"][method] = {"trials": len(rows), "coverage": [m_rate, m_low, m_high],
                                     "covered_of_the_feasible": len(covered & feasible),
                                     "covered_without_a_feasible_label": sorted(covered - feasible)}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=60, help="valid trials per gripper (the benchmark's first ones)")
    parser.add_argument("--samples", type=int, default=3000, help="label grasps checked at most per trial")
    parser.add_argument("--keep", type=int, default=1,
                        help="feasible label grasps collected per trial (one per label) for the deployed checker's verdict")
    parser.add_argument("--grippers", default="panda,panda_large,robotiq_2f_140")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"), help="the objects' split (the benchmark's: test)")
    parser.add_argument("--records", type=pathlib.Path, default=None,
                        help="a benchmark run's trials.jsonl: its methods' coverage on the same trials")
    parser.add_argument("--workers", type=int, default=2, help="grippers searched side by side (one process each)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/coverage_ceiling"))
    args = parser.parse_args(argv)
    if min(args.trials, args.samples, args.workers, args.keep) < 1:
        parser.error(f"--trials, --samples, --keep and --workers must be at least 1 (got {args.trials}, {args.samples}, {args.keep}, "
                     f"{args.workers})")
    if args.records is not None and not args.records.is_file():
        parser.error(f"--records {args.records}: no such file")

    from gacgn.core.files import read_jsonl
    from gacgn_sim_eval.runner import git_state

    grippers = args.grippers.split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.workers == 1 or len(grippers) == 1:
        for name in grippers:
            run_gripper(name, args.trials, args.samples, args.split, args.out, args.keep)
    else:
        with ProcessPoolExecutor(min(args.workers, len(grippers))) as pool:
            n = len(grippers)
            list(pool.map(run_gripper, grippers, [args.trials] * n, [args.samples] * n, [args.split] * n, [args.out] * n,
                          [args.keep] * n))

    commit, dirty = git_state(ROOT)
    result = {"command": "python bench/coverage_ceiling.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "commit": commit, "dirty": dirty, "split": args.split, "samples": args.samples, "keep": args.keep, "insertions": INSERTIONS,
              "openings": OPENINGS, "records": str(args.records) if args.records else None, "grippers": {}}
    made = set()
    for name in grippers:
        records = read_jsonl(args.out / f"trials_{name}.jsonl")
        made |= {(r.get("commit", ""), r.get("dirty", False), r.get("samples"), r.get("keep", 1)) for r in records}
        trials = [t for t in records if t["status"] == "ok"][: args.trials]
        methods = covered_by_method(args.records, name) if args.records else {}
        result["grippers"][name] = summarise(trials, methods)
    result["records_made_at"] = [{"commit": c, "dirty": d, "samples": s, "keep": k} for c, d, s, k in sorted(made, key=str)]
    (args.out / "ceiling.json").write_text(json.dumps(result, indent=2))

    pct = lambda r: f"{100 * r[0]:.0f}% [{100 * r[1]:.0f}, {100 * r[2]:.0f}]"  # noqa: E731
    lines = ["# Trials with a feasible grasp at all: a ceiling on the benchmark's coverage", "",
             f"`{result['command']}` (commit {commit[:7]}{' with local changes' if dirty else ''}; records made at "
             f"{', '.join(c[:7] + (' with local changes' if d else '') + f' ({s} samples, keep {k})' for c, d, s, k in sorted(made, key=str))}). "
             f"Up to {args.samples} label grasps per trial (the target's true mesh, those the gripper can make and whose hand is not {1000 * INTO_TABLE:g} mm or more inside the table "
             f"at some insertion and opening), each checked with ground truth at the insertions {', '.join(map(str, INSERTIONS))} and the "
             f"openings {', '.join(OPENINGS)} until {args.keep} (one per label) are free at the start and the goal; the deployed "
             "occupancy checker is then asked about those (as the planner asks it: the start scene with the target, the goal "
             "scene without it). Rates with Wilson 95 % intervals.", "",
             "| gripper | trials | with a feasible grasp (ceiling) | the checker passes one of those found | found at | checks per trial (median) |",
             "|---|---|---|---|---|---|"]
    for name, r in result["grippers"].items():
        where = ", ".join(f"{k} {v}" for k, v in r["found_at"].items() if v)
        lines.append(f"| {name} | {r['trials']} | {pct(r['ceiling'])} | {pct(r['checker_passes'])} | {where} | {r['checks_median']:.0f} |")
    if args.records:
        lines += ["", f"Each method's coverage in `{args.records}` on the same trials (trials with a proposed grasp free at the start "
                      "and the goal), how many of the ceiling's trials it covered, and the trials it covered where the sampled "
                      "labels have no feasible grasp:", "",
                  "| gripper | method | coverage | covered of the ceiling's | covered without a feasible label |", "|---|---|---|---|---|"]
        for name, r in result["grippers"].items():
            for method, m in r["methods"].items():
                lines.append(f"| {name} | {method} | {pct(m['coverage'])} | {m['covered_of_the_feasible']} of {r['with_a_feasible_grasp']} | "
                             f"{len(m['covered_without_a_feasible_label'])} {m['covered_without_a_feasible_label'][:6] or ''} |")
    (args.out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {args.out / 'ceiling.json'} and {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
