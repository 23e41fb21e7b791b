"""The benchmark's report: report.md with the paper's tables, metrics.json, and a bar chart, from one version's records.

Records carry the id of their run's provenance (versions.json); a report of records from more than
one version is refused unless allow_mixed, and then says so in its header.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from gacgn.planning.planner import REJECTION_STAGES
from gacgn_sim_eval import metrics as M
from gacgn_sim_eval.methods import METHODS
from gacgn_sim_eval.reach import REASONS, STAGES
from gacgn_sim_eval.runner import GRIPPERS as GRIPPERS_ORDER
from gacgn_sim_eval.runner import BenchmarkConfig
from gacgn_sim_eval.trial import FAILURES


class MixedVersions(ValueError):
    """Records of several code or model versions were given to one table."""


def _fmt(metric, n: int) -> str:
    rate, lo, hi = metric
    if math.isnan(rate):
        return "– (0)"
    return f"{100 * rate:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] ({n})"


def _versions(out: pathlib.Path, records: list[dict], allow_mixed: bool) -> tuple[list[str], dict]:
    ids = sorted({r.get("version", "") for r in records})
    known = json.loads((out / "versions.json").read_text()) if (out / "versions.json").exists() else {}
    if len(ids) > 1 and not allow_mixed:
        raise MixedVersions(f"the records come from {len(ids)} versions {ids}: rerun them with one version, or pass --allow-mixed")
    return ids, known


def write_report(out: pathlib.Path, records: list[dict], config: BenchmarkConfig, command: str, allow_mixed: bool = False) -> pathlib.Path:
    """report.md, metrics.json and success.png in `out`, from the records of config.trials valid trials per cell."""
    records = M.select_trials(M.current(records), config.trials)
    ids, known = _versions(out, records, allow_mixed)
    summary = M.summarise(records)
    by_source = M.summarise_by_source(records)
    availability = json.loads((out / "availability.json").read_text()) if (out / "availability.json").exists() else {}
    (out / "metrics.json").write_text(json.dumps({"versions": ids, "cells": summary, "by_source": by_source}, indent=2))
    grippers = list(config.grippers)
    methods = [m for m in config.methods if m in summary or availability.get(m)]
    t = config.trial
    lines = ["# Pick-and-place benchmark", ""]
    if len(ids) > 1:
        lines += [f"**Mixed versions** (`--allow-mixed`): these tables combine records of {len(ids)} versions ({', '.join(ids)}); "
                  "their figures are not one run's.", ""]
    for v in ids:
        prov = known.get(v, {})
        models = ", ".join(f"{k} {s[:12]}" for k, s in sorted(prov.get("models", {}).items()))
        lines.append(f"- version `{v}`: commit {prov.get('commit', '?')[:12]}{' (dirty tree)' if prov.get('dirty') else ''}, "
                     f"package {prov.get('package_version', '?')}, models: {models or '?'}")
    runs = out / "runs.jsonl"
    for entry in (json.loads(line) for line in runs.read_text().splitlines() if line.strip()) if runs.exists() else ():
        lines.append(f"- run `{entry['command']}` ({entry['version']}), started {entry['started']}, {entry['seconds']:.0f} s, "
                     f"{entry['workers']} workers, {entry['new_records']} new records")
    lines += [
        "",
        f"Report: `{command}`. {config.trials} valid trials per cell requested (a scene index whose scene failed "
        f"to settle, had no free-standing target, or hid it is replaced by the next index); seed {config.seed}; top "
        f"{t.grasps_per_trial} grasps per trial checked with ground truth at start and goal, each feasible one's "
        "kinematic chain (pre-grasp, approach, lift, goal, place; the grasp or its 180 deg twin) checked, and each "
        "reachable one executed. Success, the paper's criterion: placed and released, the object within "
        f"{100 * t.position_tolerance:.0f} cm and {t.angle_tolerance_deg:.0f} deg of its goal; strict: "
        f"{100 * t.strict_position_tolerance:.0f} cm and {t.strict_angle_tolerance_deg:.0f} deg. "
        "Cells: rate [Wilson 95 % interval] (n).",
        f"Collision checker of the server: `{availability.get('_checker', '?')}`.",
        "",
    ]
    usable = M.scene_status(records)
    for g in grippers:
        indices = sorted(i for (gg, i) in usable if gg == g)
        if indices:
            failed = sum(not usable[(g, i)] for i in indices)
            lines.append(f"- {g}: scene indices 0-{indices[-1]}, {len(indices) - failed} valid, {failed} failed scenes replaced")
    lines.append("")
    header = "| method | " + " | ".join(grippers) + " |"
    rule = "|---|" + "---|" * len(grippers)

    def table(title: str, key: str, count: str) -> None:
        lines.extend([f"## {title}", "", header, rule])
        for m in methods:
            why = availability.get(m, "")
            if why:
                lines.append(f"| {METHODS[m]} | " + " | ".join(f"not available: {why}" for _ in grippers) + " |")
                continue
            cells = [_fmt(summary[m][g][key], summary[m][g][count]) if g in summary.get(m, {}) else "– (no trials)" for g in grippers]
            lines.append(f"| {METHODS[m]} | " + " | ".join(cells) + " |")
        lines.append("")

    table("Success of feasible and reachable grasps, paper's criterion (paper Fig. 4)", "success_reachable_paper", "reachable")
    table("Success of feasible and reachable grasps, strict criterion", "success_reachable_strict", "reachable")
    table("Overall success of the top grasps as proposed, paper's criterion (paper Fig. 5)", "success_overall_paper", "proposed")
    table("Overall success of the top grasps as proposed, strict criterion", "success_overall_strict", "proposed")
    table("Trials with a successful grasp, paper's criterion", "trial_success_paper", "trials")
    table("Trials with a feasible grasp among the top ones (ground truth at start and goal)", "trial_feasible", "trials")
    table("Feasible share: ground truth finds the grasp collision-free at start and goal", "feasible_share", "proposed")
    table("Reachable share of the feasible grasps: the arm has a kinematic chain", "reachable_share", "feasible")
    table("Start feasibility (ground truth)", "start_feasible", "proposed")
    table("Goal feasibility (ground truth)", "goal_feasible", "proposed")
    lines += ["## Coverage and latency", "", "| method | " + " | ".join(f"{g} coverage / latency" for g in grippers) + " |", rule]
    for m in methods:
        if availability.get(m) or m not in summary:
            continue
        cells = [f"{100 * summary[m][g]['coverage']:.0f}% / {summary[m][g]['latency_ms']:.0f} ms" if g in summary[m] else "–" for g in grippers]
        lines.append(f"| {METHODS[m]} | " + " | ".join(cells) + " |")
    lines += ["", "## Failure causes (counts over proposed grasps; no_grasp over trials)", "",
              "| method | gripper | " + " | ".join(FAILURES) + " |", "|---|---|" + "---|" * len(FAILURES)]
    for m in methods:
        for g, cell in summary.get(m, {}).items():
            lines.append(f"| {METHODS[m]} | {g} | " + " | ".join(str(cell["failures"].get(f, 0)) for f in FAILURES) + " |")
    lines += ["", "## Misplaced grasps: set down off the goal, or moved after (the object's pose with the hand at the place "
              "pose, before the fingers let go, against the paper's 5 cm and 30 deg; older records without the placed angle are "
              "split by position alone, those without the placed position are not recorded)", "",
              "| method | gripper | misplaced | set down off the goal | of them moved in the hand: carry | : place | "
              "moved after (release, retreat) | of them not let go | split by position alone | not recorded |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        for g, cell in summary.get(m, {}).items():
            w = cell.get("misplaced_where", {})
            shown = lambda k, recorded, w=w: str(w.get(k, 0)) if w.get(recorded, 0) else "–"  # noqa: E731
            lines.append(f"| {METHODS[m]} | {g} | {w.get('misplaced', 0)} | {w.get('set_down_off', 0)} | "
                         f"{shown('moved_in_carry', 'moves_recorded')} | {shown('moved_at_place', 'moves_recorded')} | "
                         f"{w.get('moved_after', 0)} | {shown('not_let_go', 'release_recorded')} | "
                         f"{w.get('angle_not_recorded', 0)} | {w.get('not_recorded', 0)} |")
    lines += ["", "## Misplaced grasps: what was off at rest (against the paper's 5 cm and 30 deg)", "",
              "| method | gripper | misplaced | the angle only | the position only | both |", "|---|---|---|---|---|---|"]
    for m in methods:
        for g, cell in summary.get(m, {}).items():
            e = cell.get("misplaced_by_error", {})
            lines.append(f"| {METHODS[m]} | {g} | {cell.get('misplaced_where', {}).get('misplaced', 0)} | "
                         + " | ".join(str(e.get(k, 0)) for k in ("angle", "position", "both")) + " |")
    lines += ["", "## Where feasible grasps are unreachable (kinematic chain stage)", "",
              "| method | gripper | " + " | ".join(STAGES) + " |", "|---|---|" + "---|" * len(STAGES)]
    for m in methods:
        for g, cell in summary.get(m, {}).items():
            lines.append(f"| {METHODS[m]} | {g} | " + " | ".join(str(cell["unreachable_stages"].get(s, 0)) for s in STAGES) + " |")
    stages = [k for k in REJECTION_STAGES if any(c.get("no_grasp_rejected", {}).get(k) for m in methods for c in summary.get(m, {}).values())]
    if stages:
        lines += ["", "## Where the planner's candidates went in trials with no grasp (sums over those trials; "
                  "`candidates` is the backend's output, the rest are rejections in pipeline order)", "",
                  "| method | gripper | trials | " + " | ".join(stages) + " |", "|---|---|---|" + "---|" * len(stages)]
        for m in methods:
            for g, cell in summary.get(m, {}).items():
                if cell.get("no_grasp_rejected"):
                    lines.append(f"| {METHODS[m]} | {g} | {cell['failures'].get('no_grasp', 0)} | "
                                 + " | ".join(str(cell["no_grasp_rejected"].get(k, 0)) for k in stages) + " |")
    if any(c.get("approach_check", {}).get("executed") for m in methods for c in summary.get(m, {}).values()):
        lines += ["", f"## The approach check on the executed grasps (the server's checker along the last {100 * t.pre_grasp:.0f} cm of "
                  "each approach and place, as `options.approach_distance` would check them)", "",
                  "| method | gripper | executed | failed (paper's criterion) | flagged | flagged and failed (saved) | "
                  "flagged but succeeded (lost) |", "|---|---|---|---|---|---|---|"]
        for m in methods:
            for g, cell in summary.get(m, {}).items():
                a = cell.get("approach_check", {})
                if a.get("executed"):
                    lines.append(f"| {METHODS[m]} | {g} | {a['executed']} | {a['failed']} | {a['flagged']} | {a['flagged_failed']} | "
                                 f"{a['flagged_succeeded']} |")
    keys = [f"{st}/{why}" for st in STAGES for why in REASONS]
    totals = {k: sum(c["unreachable_reasons"].get(k, 0) for m in methods for c in summary.get(m, {}).values()) for k in keys}
    keys = [k for k in keys if totals[k]]
    lines += ["", "## Why (stage / geometric reason, gacgn_sim_eval.reach.why_unreachable; all grippers)", "",
              "| method | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for m in methods:
        if m in summary:
            lines.append(f"| {METHODS[m]} | " + " | ".join(str(sum(c["unreachable_reasons"].get(k, 0) for c in summary[m].values())) for k in keys) + " |")
    sources = [s for s in (*M.SOURCES, "other") if any(s in by_source.get(m, {}) for m in methods)]
    lines += ["", "## By object source (all grippers): success of feasible and reachable grasps, paper's criterion; trials", "",
              "| method | " + " | ".join(sources) + " |", "|---|" + "---|" * len(sources)]
    for m in methods:
        if m not in by_source:
            continue
        cells = [f"{_fmt(by_source[m][s]['success_reachable_paper'], by_source[m][s]['reachable'])}; {by_source[m][s]['trials']} trials"
                 if s in by_source[m] else "–" for s in sources]
        lines.append(f"| {METHODS[m]} | " + " | ".join(cells) + " |")
    bins = [f"{100 * lo:.0f}-{100 * hi:.0f} cm" if math.isfinite(hi) else f">= {100 * lo:.0f} cm" for lo, hi in zip(M.WIDTH_BINS[:-1], M.WIDTH_BINS[1:], strict=True)]
    lines += ["", "## Success of feasible and reachable grasps by grasp width (paper's criterion)", "",
              "| method | gripper | " + " | ".join(bins) + " |", "|---|---|" + "---|" * len(bins)]
    for m in methods:
        for g, cell in summary.get(m, {}).items():
            lines.append(f"| {METHODS[m]} | {g} | " + " | ".join(_fmt(b[:3], b[3]) for b in cell["success_by_width"]) + " |")
    skipped = out / "skipped_objects.json"
    if skipped.exists() and json.loads(skipped.read_text()):
        lines += ["", "## Meshes skipped", "", "| mesh | reason |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in json.loads(skipped.read_text()).items()]
    lines += ["", "![success rates](success.png)", ""]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    _bar_chart(out / "success.png", summary, config, methods)
    return report


COMPARED = (
    ("unreachable share of feasible grasps", lambda c: _complement(c["reachable_share"]), "feasible"),
    ("success of feasible grasps, strict", lambda c: c["success_feasible_strict"], "feasible"),
    ("success of feasible and reachable grasps, paper", lambda c: c["success_reachable_paper"], "reachable"),
    ("overall success, paper", lambda c: c["success_overall_paper"], "proposed"),
    ("overall success, strict", lambda c: c["success_overall_strict"], "proposed"),
)
"""Rows of the before / after comparison: (name, metric of a cell, its count)."""


def _complement(metric):
    rate, lo, hi = metric
    return 1 - rate, 1 - hi, 1 - lo


def _count(n: int | None) -> str:
    """A count of the paired-outcomes table, "–" where the records do not say."""
    return "–" if n is None else str(n)


def write_comparison(before: list[dict], after: list[dict], trials: int, path: pathlib.Path, command: str) -> pathlib.Path:
    """Markdown tables of two runs on the same scenes (same seed, trial indices and objects), per method and gripper: the
    rates of each, then the outcomes of the grasps both executed (metrics.paired_outcomes)."""
    before, after = M.select_trials(M.current(before), trials), M.select_trials(M.current(after), trials)
    scenes_b = {(r["trial"], r["gripper"]): r.get("objects") for r in before if r["status"] == "ok"}
    scenes_a = {(r["trial"], r["gripper"]): r.get("objects") for r in after if r["status"] == "ok"}
    shared = [k for k in scenes_a if k in scenes_b]
    same = sum(scenes_a[k] == scenes_b[k] for k in shared)
    sb, sa = M.summarise(before), M.summarise(after)
    lines = [f"# Before / after on the same scenes (`{command}`)", "",
             f"{same} of {len(shared)} (trial, gripper) scenes shared by both runs hold the same objects; "
             f"before: versions {sorted({r.get('version', '') or 'unversioned' for r in before})}, "
             f"after: {sorted({r.get('version', '') or 'unversioned' for r in after})}. Cells: rate [Wilson 95 %] (n).", "",
             "| method | gripper | " + " | ".join(f"{name}: before | after" for name, _, _ in COMPARED) + " |",
             "|---|---|" + "---|---|" * len(COMPARED)]
    for m in METHODS:
        for g in GRIPPERS_ORDER:
            if g not in sb.get(m, {}) or g not in sa.get(m, {}):
                continue
            cells = []
            for _, metric, count in COMPARED:
                cells += [_fmt(metric(sb[m][g]), sb[m][g][count]), _fmt(metric(sa[m][g]), sa[m][g][count])]
            lines.append(f"| {METHODS[m]} | {g} | " + " | ".join(cells) + " |")
    paired = M.paired_outcomes(before, after)
    lines += ["", "The grasps both runs executed (the same trial, gripper, method, rank and pose), before -> after (not let go: "
              "misplaced and still held after the retreat; – where the records do not say):", "",
              "| method | gripper | grasps | " + " | ".join(n.replace("_", " ") for n in M.PAIRED_OUTCOMES) + " |",
              "|---|---|---|" + "---|" * len(M.PAIRED_OUTCOMES)]
    for m in METHODS:
        for g in GRIPPERS_ORDER:
            if (m, g) in paired:
                cell = paired[m, g]
                counts = [f"{_count(cell['before'][n])} -> {_count(cell['after'][n])}" for n in M.PAIRED_OUTCOMES]
                lines.append(f"| {METHODS[m]} | {g} | {cell['grasps']} | " + " | ".join(counts) + " |")
    path.write_text("\n".join(lines) + "\n")
    return path


def _bar_chart(path: pathlib.Path, summary: dict, config: BenchmarkConfig, methods: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    methods = [m for m in methods if m in summary]
    width = 0.8 / max(1, len(methods))
    panels = (("success_reachable_paper", "feasible and reachable grasps (Fig. 4)"), ("success_overall_paper", "top grasps as proposed (Fig. 5)"))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for k, m in enumerate(methods):
            xs, ys, lo, hi = [], [], [], []
            for j, g in enumerate(config.grippers):
                if g in summary[m] and not math.isnan(summary[m][g][key][0]):
                    rate, a, b = summary[m][g][key]
                    xs.append(j + k * width)
                    ys.append(100 * rate)
                    lo.append(max(0.0, 100 * (rate - a)))
                    hi.append(max(0.0, 100 * (b - rate)))
            ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=METHODS[m])
        ax.set_xticks(np.arange(len(config.grippers)) + 0.4 - width / 2, config.grippers)
        ax.set(title=f"success, {title}", ylabel="% (paper's criterion)", ylim=(0, 100))
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
