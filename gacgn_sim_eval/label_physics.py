"""Label physics report: the share of executed labels that hold, per object, category and pad-quality bin.

The shake test itself (a floating thin-finger hand closes on a label, lifts and shakes) is gacgn.data.physics,
which gacgn-data also runs on every object of a dataset; this module runs it on a split's objects with today's
labels and with the labels made before the pad check, and writes the tables (`gacgn-sim-eval labels`).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from concurrent.futures import ProcessPoolExecutor

from gacgn.core.files import write_text_atomic
from gacgn.data.labels import LabelConfig, generate_labels
from gacgn.data.objects import build_with_mass, library
from gacgn.data.physics import LabelPhysics, PhysicsConfig, check_labels, summarise
from gacgn_sim_eval.runner import git_state

BEFORE_PADS = {"pad_radius": 0.0, "friction_coefficient": 0.5}
"""The label settings before the pad check (the bundled models' data), for the before / after comparison."""


def _one_object(job: tuple) -> tuple[str, str, dict]:
    """Worker: (object id, label setting name, LabelPhysics as lists) for one object and one label setting."""
    spec, setting, overrides, out, config, seed = job
    path = pathlib.Path(out) / "objects" / f"{spec.object_id}_{setting}.json"
    if path.exists():
        return spec.object_id, setting, json.loads(path.read_text())
    model = build_with_mass(spec)
    labels = generate_labels(model.mesh, dataclasses.replace(LabelConfig(num_pairs=2000), **overrides), seed=seed)
    result = check_labels(model, labels, pathlib.Path(out) / "cache", config, seed=seed)
    record = result.as_record()
    write_text_atomic(path, json.dumps(record))
    return spec.object_id, setting, record


def run_label_physics(out, split: str = "test", count: int = 30, config: PhysicsConfig = PhysicsConfig(), workers: int = 1,
                      seed: int = 0) -> dict:
    """The shake test on `count` objects of a split (every category in turn), with today's labels and with the labels
    before the pad check; per-object results are kept in out/objects/ (a rerun resumes). Writes out/summary.json and
    out/report.md and returns the summary."""
    out = pathlib.Path(out)
    (out / "objects").mkdir(parents=True, exist_ok=True)
    (out / "cache").mkdir(parents=True, exist_ok=True)
    by_category: dict[str, list] = {}
    for spec in library(0):
        if spec.split == split:
            by_category.setdefault(spec.category, []).append(spec)
    picked, queues = [], [list(v) for v in by_category.values()]
    while len(picked) < count and any(queues):
        for q in queues:
            if q and len(picked) < count:
                picked.append(q.pop(0))
    jobs = [(spec, name, overrides, str(out), config, seed) for spec in picked for name, overrides in (("pads", {}), ("before", BEFORE_PADS))]
    results: dict[str, dict[str, LabelPhysics]] = {"pads": {}, "before": {}}
    failures = {}
    with ProcessPoolExecutor(max(1, workers)) as pool:
        futures = {pool.submit(_one_object, job): job for job in jobs}
        for future, job in futures.items():
            try:
                object_id, setting, record = future.result()
            except Exception as e:  # noqa: BLE001 - a broken mesh is reported, the others go on
                failures[f"{job[0].object_id}_{job[1]}"] = f"{type(e).__name__}: {e}"
                continue
            results[setting][object_id] = LabelPhysics.from_record(record)
    categories = {spec.object_id: spec.category for spec in picked}
    summary = {setting: summarise(r, categories, config) for setting, r in results.items()}
    summary["failures"] = failures
    summary["split"], summary["objects"] = split, [s.object_id for s in picked]
    summary["commit"], summary["dirty"] = git_state()
    summary["config"], summary["seed"] = dataclasses.asdict(config), seed
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2))
    write_text_atomic(out / "report.md", _report(summary))
    return summary


def _report(summary: dict) -> str:
    def cell(s: dict) -> str:
        return f"{100 * s['share']:.0f}% ({s['held']}/{s['executed']})" if s["executed"] else "- (0)"

    lines = ["# Label physics: the share of executed labels that hold", "",
             f"Objects: {len(summary['objects'])} of the {summary['split']} split; pads: today's labels (gacgn.data.labels), "
             "before: the labels before the pad check (mu 0.5, no pads).", "",
             "| | pads | before |", "|---|---|---|", f"| overall | {cell(summary['pads']['overall'])} | {cell(summary['before']['overall'])} |"]
    for c in sorted(summary["pads"]["categories"]):
        before = summary["before"]["categories"].get(c, {"executed": 0})
        lines.append(f"| {c} | {cell(summary['pads']['categories'][c])} | {cell(before)} |")
    lines += ["", "Label-quality model (today's labels): the share that holds per quality bin", "", "| quality | holds |", "|---|---|"]
    lines += [f"| {b['quality'][0]:.1f}-{b['quality'][1]:.1f} | {cell(b)} |" for b in summary["pads"]["quality_bins"]]
    if summary["failures"]:
        lines += ["", "Skipped: " + "; ".join(f"{k}: {v}" for k, v in summary["failures"].items())]
    return "\n".join(lines) + "\n"
