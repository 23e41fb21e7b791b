"""`gacgn-sim-eval labels` (gacgn_sim_eval.label_physics): the shake test on a split's objects with today's labels and
the labels before the pad check, its tables written, a rerun read back from the per-object records."""

from __future__ import annotations

import json

from gacgn.data.physics import PhysicsConfig
from gacgn_sim_eval.label_physics import run_label_physics


def test_the_report_counts_every_executed_label_and_a_rerun_resumes(tmp_path):
    config = PhysicsConfig(samples=3)
    summary = run_label_physics(tmp_path, "test", count=1, config=config, workers=1)
    assert summary["failures"] == {} and len(summary["objects"]) == 1
    assert len(summary["commit"]) in (0, 40) and summary["config"]["samples"] == 3 and summary["seed"] == 0
    for setting in ("pads", "before"):
        overall = summary[setting]["overall"]
        assert 0 < overall["executed"] <= 3 and overall["held"] <= overall["executed"]
        assert sum(b["executed"] for b in summary[setting]["quality_bins"]) == overall["executed"]
    report = (tmp_path / "report.md").read_text()
    assert "| overall |" in report and "Label-quality model" in report
    records = sorted(p.name for p in (tmp_path / "objects").glob("*.json"))
    assert len(records) == 2
    again = run_label_physics(tmp_path, "test", count=1, config=config, workers=1)
    assert again["pads"]["overall"] == summary["pads"]["overall"]
    assert json.loads((tmp_path / "summary.json").read_text())["before"]["overall"] == summary["before"]["overall"]
