"""The benchmark's metrics (gacgn_sim_eval.metrics): current records, torn lines, success criteria."""

import pytest


def test_current_records_and_torn_lines(tmp_path):
    """A rerun's record replaces an error record of the same cell; a torn last line is skipped, not fatal."""
    from gacgn_sim_eval.metrics import current
    from gacgn_sim_eval.runner import read_records

    err = {"trial": 0, "gripper": "panda", "method": "geometric", "status": "error", "reason": "boom"}
    ok = {**err, "status": "ok", "reason": ""}
    assert current([err, ok]) == [ok] and current([ok, err]) == [ok] and current([err]) == [err]
    path = tmp_path / "trials.jsonl"
    import json

    path.write_text(json.dumps(ok) + "\n" + json.dumps(err)[:20])
    assert read_records(path) == [ok]
    path.write_text(json.dumps(ok)[:20] + "\n" + json.dumps(ok) + "\n")
    with pytest.raises(json.JSONDecodeError):
        read_records(path)  # damage before the last line is not an interrupted write: it is reported


def test_success_criteria_from_recorded_errors():
    from gacgn_sim_eval.metrics import reachable, success

    g = {"executed": True, "failure": "misplaced", "position_error": 0.03, "angle_error_deg": 20.0,
         "start_feasible": True, "goal_feasible": True, "reachable": True}
    assert success(g, "paper") and not success(g, "strict")
    assert not success({**g, "failure": "dropped"}, "paper")
    assert success({**g, "failure": "", "position_error": 0.01, "angle_error_deg": 5.0}, "strict")
    old = {k: v for k, v in g.items() if k != "reachable"}  # a record of the older executor
    assert reachable(old) and not reachable({**old, "failure": "unreachable"})
