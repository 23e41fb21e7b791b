"""bench/audit_checker.py on the benchmark's first scenes: ground truth against the occupancy checker on label grasps."""

import json
import sys

from gacgn.nets.weights import WEIGHTS_DIR


def test_audit_on_two_trials_resumes_and_is_monotone_in_the_threshold(tmp_path):
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import audit_checker

    args = ["--trials", "1", "--samples", "40", "--grippers", "panda", "--out", str(tmp_path)]
    assert audit_checker.main(args) == 0
    assert audit_checker.main([*args[:1], "2", *args[2:]]) == 0  # one more trial: the first is kept, not redone
    records = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    ok = [r for r in records if r["status"] == "ok"]
    assert len(ok) == 2 and len({r["trial"] for r in records}) == len(records)
    assert all(len(r["commit"]) in (0, 40) and r["label_grasps"] >= r["below_table"] for r in ok)
    result = json.loads((tmp_path / "audit.json").read_text())
    rows = result["grippers"]["panda"]
    assert result["split"] == "test" and 0.0 < result["deployed_threshold"] < 0.9
    for margin in audit_checker.MARGINS:
        name = audit_checker._opening(margin)
        low, high = rows[f"{name}, threshold {result['deployed_threshold']:g}"], rows[f"{name}, threshold 0.9"]
        assert 0.0 <= low["feasible"] <= 1.0 and low["trials"] == 2
        if low["kept_of_feasible"] is not None:
            assert low["kept_of_feasible"] <= high["kept_of_feasible"], "a higher threshold keeps at least as many"
        assert low["trials_with_a_kept_feasible_grasp"] <= low["trials_with_a_feasible_grasp"]
    assert "## panda (2 trials" in (tmp_path / "report.md").read_text()
