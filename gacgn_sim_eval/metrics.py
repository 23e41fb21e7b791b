"""Metrics of the pick-and-place benchmark's records, each rate with a Wilson 95 % interval.

Per cell (method x gripper), over the proposed top grasps of its valid trials:
  feasible                 ground truth finds the grasp collision-free at start and at goal
  reachable                feasible, and the arm has a kinematic chain for it (gacgn_sim_eval.reach)
  success_reachable        successes / feasible and reachable grasps                 (paper Fig. 4)
  success_overall          successes / proposed grasps, unreachable ones failures    (paper Fig. 5)
  trial_success            trials in which some proposed grasp succeeded
Success under two criteria, both computed from the recorded errors: `paper` (placed and released,
the object within 5 cm and 30 deg of its goal) and `strict` (2 cm and 15 deg).

Records of an older version (no `reachable` field: every feasible grasp was executed, unreachable
ones failing during the motion) read as reachable when they got past the motion, so the
before / after comparison uses the same definitions.
"""

from __future__ import annotations

import math

import numpy as np

from gacgn_sim_eval.reach import why_unreachable
from gacgn_sim_eval.robot import ROBOT_BASE

CRITERIA = {"paper": (0.05, 30.0), "strict": (0.02, 15.0)}
"""Criterion -> (position tolerance m, angle tolerance deg) of the object's resting pose at its goal."""
IN_HAND = (0.01, 10.0)
"""(m, deg): an object moved in the hand by this much or more during the carry or the place counts as moved there."""
WIDTH_BINS = (0.0, 0.02, 0.04, 0.06, 0.08, math.inf)
"""Edges (m) of the grasp-width bins of the success-by-width table."""
SOURCES = ("procedural", "named", "random_urdfs", "objects_dir")
"""Object sources of the per-source rows, by object id prefix (proc_, named_, random_, mesh_)."""


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float, float]:
    """(rate, low, high) of a binomial proportion with the Wilson score interval; low <= rate <= high."""
    if n == 0:
        return float("nan"), float("nan"), float("nan")
    phat = successes / n
    denom = 1 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    return phat, min(phat, max(0.0, centre - half)), max(phat, min(1.0, centre + half))


def source_of(object_id: str) -> str:
    """The SOURCES entry an object id comes from."""
    for prefix, source in (("proc_", "procedural"), ("named_", "named"), ("random_", "random_urdfs"), ("mesh_", "objects_dir")):
        if object_id.startswith(prefix):
            return source
    return "other"


def feasible(g: dict) -> bool:
    return bool(g["start_feasible"] and g["goal_feasible"])


def reachable(g: dict) -> bool:
    if "reachable" in g:
        return bool(g["reachable"])
    return feasible(g) and g["executed"] and g["failure"] != "unreachable"


def success(g: dict, criterion: str = "paper") -> bool:
    """Placed, released and resting within the criterion's tolerances of the goal (from the recorded errors)."""
    if not g.get("executed") or g["failure"] not in ("", "misplaced"):
        return False
    pos, ang = CRITERIA[criterion]
    e, a = g.get("position_error", math.nan), g.get("angle_error_deg", math.nan)
    return bool(math.isfinite(e) and math.isfinite(a) and e < pos and a < ang)


def _finite(g: dict, key: str) -> float | None:
    v = g.get(key)
    return v if v is not None and math.isfinite(v) else None


def misplaced_where(misplaced: list[dict]) -> dict:
    """Where misplaced grasps went off, from the object's pose with the hand at the place pose (before the fingers let
    go) against the paper's tolerances: set down off the goal (of those, moved in the hand during the carry or during
    the place by more than IN_HAND), or set down within them and moved after, by the release or the retreat (of
    those, still touching the hand after the retreat: not let go). Records before the placed angle was recorded are
    split by position alone (`angle_not_recorded` counts them); records without a placed position are `not_recorded`;
    moves_recorded and release_recorded count the records that carry the moves in the hand and the release's outcome."""
    pos_tol, ang_tol = CRITERIA["paper"]
    out = dict.fromkeys(("misplaced", "set_down_off", "moved_in_carry", "moved_at_place", "moved_after", "not_let_go",
                         "angle_not_recorded", "not_recorded", "moves_recorded", "release_recorded"), 0)
    moved = lambda g, shift, turn: ((_finite(g, shift) or 0.0) >= IN_HAND[0]  # noqa: E731
                                    or (_finite(g, turn) or 0.0) >= IN_HAND[1])
    for g in misplaced:
        out["misplaced"] += 1
        pos, ang = _finite(g, "placed_position_error"), _finite(g, "placed_angle_error_deg")
        if pos is None:
            out["not_recorded"] += 1
            continue
        out["angle_not_recorded"] += ang is None
        if pos >= pos_tol or (ang is not None and ang >= ang_tol):
            out["set_down_off"] += 1
            out["moves_recorded"] += _finite(g, "carry_shift") is not None
            out["moved_in_carry"] += moved(g, "carry_shift", "carry_turn_deg")
            out["moved_at_place"] += moved(g, "place_shift", "place_turn_deg")
        else:
            out["moved_after"] += 1
            out["release_recorded"] += "held_after_retreat" in g
            out["not_let_go"] += bool(g.get("held_after_retreat", False))
    return out


def misplaced_by_error(misplaced: list[dict]) -> dict:
    """What was off in misplaced grasps' resting poses against the paper's tolerances: only the angle, only the
    position, or both (every record has them)."""
    pos_tol, ang_tol = CRITERIA["paper"]
    out = dict.fromkeys(("angle", "position", "both"), 0)
    for g in misplaced:
        far, turned = g["position_error"] >= pos_tol, g["angle_error_deg"] >= ang_tol
        if far or turned:
            out["both" if far and turned else "position" if far else "angle"] += 1
    return out


PAIRED_OUTCOMES = ("succeeded", "slipped", "dropped", "misplaced", "not_let_go", "other")
"""paired_outcomes' counts: succeeded (the paper's criterion), the failure causes of executed grasps, and of the
misplaced ones those the hand still held after the retreat (not_let_go); other: no_path."""


def paired_outcomes(before: list[dict], after: list[dict]) -> dict[tuple[str, str], dict]:
    """The outcomes of the grasps that two runs on the same scenes both executed, per (method, gripper): a grasp pairs
    with the one of the same trial, gripper, method and rank whose base pose is the same (within 1e-6), so a changed
    model or planner pairs only the grasps it kept. Each value: `grasps` (the pairs) and `before` / `after`, counts of
    PAIRED_OUTCOMES (not_let_go None where a misplaced grasp's record has no `held_after_retreat`), so that a change
    to the execution is seen on the same grasps."""
    def executed(records: list[dict]) -> dict:
        return {(r["trial"], r["gripper"], r["method"], i): g for r in records if r.get("status") == "ok"
                for i, g in enumerate(r["grasps"]) if g.get("executed")}

    def outcome(g: dict) -> list[str]:
        if success(g):
            return ["succeeded"]
        cause = g["failure"] if g["failure"] in ("slipped", "dropped", "misplaced") else "other"
        return [cause, "not_let_go"] if cause == "misplaced" and g.get("held_after_retreat") else [cause]

    b, a = executed(before), executed(after)
    out: dict[tuple[str, str], dict] = {}
    unrecorded: set[tuple[tuple[str, str], str]] = set()  # (cell, side) with a misplaced grasp that lacks the field
    for key in sorted(set(b) & set(a)):
        if not np.allclose(b[key]["T_world_base"], a[key]["T_world_base"], atol=1e-6):
            continue
        cell_key = (key[2], key[1])
        cell = out.setdefault(cell_key, {"grasps": 0, "before": dict.fromkeys(PAIRED_OUTCOMES, 0),
                                         "after": dict.fromkeys(PAIRED_OUTCOMES, 0)})
        cell["grasps"] += 1
        for side, g in (("before", b[key]), ("after", a[key])):
            for name in outcome(g):
                cell[side][name] += 1
            if g["failure"] == "misplaced" and "held_after_retreat" not in g:  # records from before the release was recorded
                unrecorded.add((cell_key, side))
    for cell_key, side in unrecorded:
        out[cell_key][side]["not_let_go"] = None
    return out


def cell_metrics(records: list[dict]) -> dict:
    """The metrics of one cell's records (see the module docstring)."""
    ok = [r for r in records if r.get("status") == "ok"]
    scene_failures = sum(r.get("status") == "scene_failed" for r in records)
    grasps = [g for r in ok for g in r["grasps"]]
    feas = [g for g in grasps if feasible(g)]
    reach = [g for g in feas if reachable(g)]
    out: dict = {
        "trials": len(ok),
        "scene_failures": scene_failures,
        "errors": len(records) - len(ok) - scene_failures,
        "proposed": len(grasps),
        "feasible": len(feas),
        "reachable": len(reach),
        "feasible_share": wilson(len(feas), len(grasps)),
        "reachable_share": wilson(len(reach), len(feas)),
        "start_feasible": wilson(sum(bool(g["start_feasible"]) for g in grasps), len(grasps)),
        "goal_feasible": wilson(sum(bool(g["goal_feasible"]) for g in grasps), len(grasps)),
        "coverage": float(np.mean([r["coverage"] for r in ok])) if ok else float("nan"),
        "latency_ms": _median([r.get("latency_ms") for r in ok]),
        "failures": {},
        "unreachable_stages": {},
    }
    for c in CRITERIA:
        out[f"success_reachable_{c}"] = wilson(sum(success(g, c) for g in reach), len(reach))
        out[f"success_feasible_{c}"] = wilson(sum(success(g, c) for g in feas), len(feas))
        out[f"success_overall_{c}"] = wilson(sum(success(g, c) for g in grasps), len(grasps))
        out[f"trial_success_{c}"] = wilson(sum(any(success(g, c) for g in r["grasps"]) for r in ok), len(ok))
    out["trial_feasible"] = wilson(sum(any(feasible(g) for g in r["grasps"]) for r in ok), len(ok))
    executed = [g for g in grasps if g.get("executed") and "approach_flagged" in g]
    out["approach_check"] = {
        "executed": len(executed),
        "flagged": sum(g["approach_flagged"] for g in executed),
        "flagged_failed": sum(g["approach_flagged"] and not success(g) for g in executed),
        "flagged_succeeded": sum(g["approach_flagged"] and success(g) for g in executed),
        "failed": sum(not success(g) for g in executed),
    }
    misplaced = [g for g in grasps if g["failure"] == "misplaced"]
    out["misplaced_where"], out["misplaced_by_error"] = misplaced_where(misplaced), misplaced_by_error(misplaced)
    out["no_grasp_rejected"] = {}
    for r in ok:
        if r.get("failure") == "no_grasp":
            for stage, count in r.get("rejected", {}).items():
                out["no_grasp_rejected"][stage] = out["no_grasp_rejected"].get(stage, 0) + int(count)
    for r in ok:
        if r.get("failure"):
            out["failures"][r["failure"]] = out["failures"].get(r["failure"], 0) + 1
    for g in grasps:
        if g["failure"]:
            out["failures"][g["failure"]] = out["failures"].get(g["failure"], 0) + 1
        if g["failure"] == "unreachable" and feasible(g):
            stage = g.get("stage") or "?"
            out["unreachable_stages"][stage] = out["unreachable_stages"].get(stage, 0) + 1
    out["unreachable_reasons"] = {}
    for r in ok:
        for g in r["grasps"]:
            reason = unreachable_reason(r, g)
            if reason:
                key = f"{g['stage']}/{reason}"
                out["unreachable_reasons"][key] = out["unreachable_reasons"].get(key, 0) + 1
    out["success_by_width"] = [
        (*wilson(sum(success(g) for g in b), len(b)), len(b))
        for b in ([g for g in reach if lo <= g["width"] < hi] for lo, hi in zip(WIDTH_BINS[:-1], WIDTH_BINS[1:], strict=True))
    ]
    return out


def unreachable_reason(record: dict, g: dict) -> str:
    """gacgn_sim_eval.reach.why_unreachable of a feasible grasp recorded unreachable (its goal pose for the goal
    stages), "" for any other grasp or a record without the poses."""
    if g["failure"] != "unreachable" or not feasible(g) or len(g.get("T_world_base", ())) != 16 or "T_target" not in record:
        return ""
    T = np.asarray(g["T_world_base"], dtype=float).reshape(4, 4)
    if g.get("stage") in ("goal_ik", "place"):
        T = np.asarray(record["T_target"], dtype=float).reshape(4, 4) @ T
    return why_unreachable(T, ROBOT_BASE)


def _median(values: list) -> float:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return float(np.median(v)) if v else float("nan")


def summarise(records: list[dict]) -> dict:
    """method -> gripper -> cell_metrics."""
    cells: dict = {}
    for r in records:
        cells.setdefault(r["method"], {}).setdefault(r["gripper"], []).append(r)
    return {m: {g: cell_metrics(rs) for g, rs in by_g.items()} for m, by_g in cells.items()}


def summarise_by_source(records: list[dict]) -> dict:
    """method -> source of the target -> cell_metrics over every gripper (valid trials only)."""
    cells: dict = {}
    for r in records:
        if r.get("status") == "ok":
            cells.setdefault(r["method"], {}).setdefault(source_of(r["target"]), []).append(r)
    return {m: {s: cell_metrics(rs) for s, rs in by_s.items()} for m, by_s in cells.items()}


def current(records: list[dict]) -> list[dict]:
    """The records that count: per (trial, gripper, method) the last one, an error record only where no
    other record of that key exists (a rerun retries errors and appends what it gets)."""
    last: dict[tuple, dict] = {}
    for r in records:
        key = (r["trial"], r["gripper"], r["method"])
        if r["status"] != "error" or key not in last or last[key]["status"] == "error":
            last[key] = r
    return list(last.values())


def scene_status(records: list[dict]) -> dict[tuple[str, int], bool]:
    """(gripper, trial index) -> whether its scene was usable (no record of it says scene_failed)."""
    usable: dict[tuple[str, int], bool] = {}
    for r in records:
        key = (r["gripper"], r["trial"])
        usable[key] = usable.get(key, True) and r["status"] != "scene_failed"
    return usable


def trial_indices(records: list[dict], gripper: str, trials: int) -> list[int]:
    """The first `trials` scene indices with a usable scene for `gripper`, in order (fewer if not run yet)."""
    usable = scene_status(records)
    return sorted(i for (g, i), ok in usable.items() if g == gripper and ok)[:trials]


def select_trials(records: list[dict], trials: int) -> list[dict]:
    """The records a report of `trials` valid trials per cell uses: per gripper, those of the first
    `trials` usable scene indices and of the failed scenes before the last of them."""
    keep: dict[str, int] = {}
    for g in {r["gripper"] for r in records}:
        indices = trial_indices(records, g, trials)
        keep[g] = indices[-1] if len(indices) == trials else max(r["trial"] for r in records if r["gripper"] == g)
    return [r for r in records if r["trial"] <= keep[r["gripper"]]]
