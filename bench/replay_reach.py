"""Replay the kinematic chain check on a benchmark run's unreachable grasps, under other IK budgets.

Usage: python bench/replay_reach.py [--records docs/reports/sim_eval/trials.jsonl] [--method labels_con]
                                    [--postures 4,12] [--restarts 8] [--solver dls] [--out FILE]

A benchmark record holds, per executed grasp, its base pose T_world_base, the trial's T_target and the
chain stage it failed at (gacgn_sim_eval.reach.STAGES). This script takes the grasps of one method that
were ground-truth feasible but failed a purely kinematic stage (pre_grasp_ik, approach, lift, goal_ik,
place) and checks their chains again with gacgn_sim_eval.reach.plan_chain for each --postures budget
(pre-grasp postures per symmetry) with --restarts random IK restarts at the goal, so a change of the
benchmark's IK budget can be judged from records before a full run. The `pre_grasp_blocked` stage needs
the scene (the arm against the obstacles) and is not replayed. Each grasp gets its own generator
(seeded by trial and grasp index), so a replay repeats.

Prints, per gripper and stage, how many grasps each budget recovers, with the unreachable share of
feasible grasps that would remain, and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
from collections import Counter
from dataclasses import replace

import numpy as np

from gacgn.core.files import write_text_atomic
from gacgn.core.grippers import PRESETS
from gacgn_sim_eval.reach import ReachConfig, plan_chain
from gacgn_sim_eval.robot import arm_kinematics

KINEMATIC_STAGES = ("pre_grasp_ik", "approach", "lift", "goal_ik", "place")


def feasible_grasps(records: pathlib.Path, method: str) -> list[tuple[str, int, int, dict, np.ndarray]]:
    """(gripper, trial, grasp index, grasp record, T_target (4, 4)) of every ground-truth feasible grasp."""
    out = []
    for line in records.read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        if r.get("method") != method or not r.get("grasps"):
            continue
        T_target = np.asarray(r["T_target"], dtype=np.float64).reshape(4, 4)
        for i, g in enumerate(r["grasps"]):
            if g.get("start_feasible") and g.get("goal_feasible"):
                out.append((r["gripper"], int(r["trial"]), i, g, T_target))
    return out


def replay(grasps: list[tuple[str, int, int, dict, np.ndarray]], postures: int, restarts: int, solver: str,
           pre_grasp: float, lift: float) -> Counter:
    """Counter of (gripper, stage) -> grasps whose chain is now reachable, over the kinematic-stage failures."""
    kins = {}
    recovered: Counter = Counter()
    config = ReachConfig(pre_grasp=pre_grasp, lift=lift, postures=postures)
    for gripper, trial, i, g, T_target in grasps:
        if g.get("stage") not in KINEMATIC_STAGES:
            continue
        if gripper not in kins:
            kin = arm_kinematics(PRESETS[gripper])
            kin.config = replace(kin.config, restarts=restarts, solver=solver)
            kins[gripper] = kin
        T = np.asarray(g["T_world_base"], dtype=np.float64).reshape(4, 4)
        chain, _ = plan_chain(kins[gripper], T, T_target, np.random.default_rng([trial, i]), config)
        recovered[gripper, g["stage"]] += chain is not None
    return recovered


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=pathlib.Path, default=pathlib.Path("docs/reports/sim_eval/trials.jsonl"))
    ap.add_argument("--method", default="labels_con")
    ap.add_argument("--postures", default="4,12", help="comma-separated pre-grasp posture budgets")
    ap.add_argument("--restarts", type=int, default=8)
    ap.add_argument("--solver", default="dls", choices=("dls", "trac_ik"))
    ap.add_argument("--pre-grasp", type=float, default=0.08, help="m, as the run's TrialConfig")
    ap.add_argument("--lift", type=float, default=0.12, help="m, as the run's TrialConfig")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/replay_reach.json"))
    args = ap.parse_args()
    grasps = feasible_grasps(args.records, args.method)
    if not grasps:
        raise SystemExit(f"--records {args.records}: no feasible grasps of method {args.method!r}")
    feasible = Counter(g[0] for g in grasps)
    unreachable = Counter(g[0] for g in grasps if not g[3].get("reachable"))
    failed = Counter((g[0], g[3].get("stage", "")) for g in grasps if not g[3].get("reachable"))
    budgets = [int(b) for b in args.postures.split(",")]
    results = {}
    for b in budgets:
        t0 = time.perf_counter()
        results[b] = (replay(grasps, b, args.restarts, args.solver, args.pre_grasp, args.lift), time.perf_counter() - t0)
    head = f"{'gripper':<16}{'stage':<18}{'failed':>7}" + "".join(f"{f'{b} postures':>13}" for b in budgets)
    print(f"{args.records} method {args.method}, restarts {args.restarts}, solver {args.solver}: grasps recovered")
    print(head)
    rows = []
    for (gripper, stage), n in sorted(failed.items()):
        if stage not in KINEMATIC_STAGES:
            continue
        got = [results[b][0][gripper, stage] for b in budgets]
        print(f"{gripper:<16}{stage:<18}{n:>7}" + "".join(f"{v:>13}" for v in got))
        rows.append({"gripper": gripper, "stage": stage, "failed": n, "recovered": dict(zip(map(str, budgets), got, strict=True))})
    print("unreachable share of feasible grasps, recorded -> after replay (pre_grasp_blocked kept as recorded):")
    shares = {}
    for gripper in sorted(feasible):
        after = {str(b): (unreachable[gripper] - sum(v for (gg, _), v in results[b][0].items() if gg == gripper)) / feasible[gripper]
                 for b in budgets}
        shares[gripper] = {"feasible": feasible[gripper], "recorded": unreachable[gripper] / feasible[gripper], "after": after}
        print(f"  {gripper:<16}{unreachable[gripper] / feasible[gripper]:>7.1%}  " + "  ".join(f"{b}: {after[str(b)]:.1%}" for b in budgets))
    print("replay seconds: " + ", ".join(f"{b} postures {results[b][1]:.1f}" for b in budgets))
    write_text_atomic(args.out, json.dumps({
        "records": str(args.records), "method": args.method, "restarts": args.restarts, "solver": args.solver,
        "pre_grasp": args.pre_grasp, "lift": args.lift, "rows": rows, "shares": shares,
        "seconds": {str(b): results[b][1] for b in budgets},
    }, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
