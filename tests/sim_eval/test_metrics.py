"""The benchmark's metrics (gacgn_sim_eval.metrics): current records, torn lines, success criteria."""

import pytest


def test_current_records_and_torn_lines(tmp_path):
    """A rerun's record replaces an error record of the same cell; a torn line is skipped with a warning, not fatal."""
    from gacgn_sim_eval.metrics import current
    from gacgn_sim_eval.runner import read_records

    err = {"trial": 0, "gripper": "panda", "method": "geometric", "status": "error", "reason": "boom"}
    ok = {**err, "status": "ok", "reason": ""}
    assert current([err, ok]) == [ok] and current([ok, err]) == [ok] and current([err]) == [err]
    path = tmp_path / "trials.jsonl"
    import json

    path.write_text(json.dumps(ok) + "\n" + json.dumps(err)[:20])
    with pytest.warns(UserWarning, match="torn line"):  # killed mid-write: the last line
        assert read_records(path) == [ok]
    path.write_text(json.dumps(ok)[:20] + "\n" + json.dumps(ok) + "\n")
    with pytest.warns(UserWarning, match="torn line"):  # a resumed run ended the torn line and appended after it
        assert read_records(path) == [ok]


def test_success_criteria_from_recorded_errors():
    from gacgn_sim_eval.metrics import reachable, success

    g = {"executed": True, "failure": "misplaced", "position_error": 0.03, "angle_error_deg": 20.0,
         "start_feasible": True, "goal_feasible": True, "reachable": True}
    assert success(g, "paper") and not success(g, "strict")
    assert not success({**g, "failure": "dropped"}, "paper")
    assert success({**g, "failure": "", "position_error": 0.01, "angle_error_deg": 5.0}, "strict")
    old = {k: v for k, v in g.items() if k != "reachable"}  # a record of the older executor
    assert reachable(old) and not reachable({**old, "failure": "unreachable"})


def test_trials_with_a_feasible_grasp_and_where_candidates_went():
    """trial_feasible counts trials with at least one ground-truth feasible grasp; no_grasp_rejected sums the planner's
    rejection counts over the trials that returned no grasp (records without counts add nothing)."""
    from gacgn_sim_eval.metrics import cell_metrics

    good = {"executed": True, "failure": "", "position_error": 0.0, "angle_error_deg": 0.0, "start_feasible": True,
            "goal_feasible": True, "reachable": True, "width": 0.03, "stage": ""}
    hit = {**good, "failure": "start_collision", "executed": False, "start_feasible": False, "reachable": False}
    base = {"status": "ok", "coverage": 0.0, "latency_ms": 1.0, "failure": ""}
    records = [
        {**base, "grasps": [hit, good]},
        {**base, "grasps": [hit]},
        {**base, "grasps": [], "failure": "no_grasp", "rejected": {"candidates": 40, "width": 30, "start_collision": 10}},
        {**base, "grasps": [], "failure": "no_grasp", "rejected": {"candidates": 5, "width": 5}},
        {**base, "grasps": [], "failure": "no_grasp"},
    ]
    cell = cell_metrics(records)
    assert cell["trial_feasible"][0] == 1 / 5
    assert cell["no_grasp_rejected"] == {"candidates": 45, "width": 35, "start_collision": 10}


def test_misplaced_grasps_split_by_where_they_went_off():
    """misplaced_where: a misplaced grasp set down 5 cm or more from its goal, or turned 30 deg or more, went off
    before the release (and is counted by where it moved in the hand: the carry, the place); one set down within both
    moved after it (release, retreat), and one the hand still touched after the retreat was not let go. Records
    without the placed angle are split by position alone, those without the placed position counted apart."""
    from gacgn_sim_eval.metrics import cell_metrics

    off = {"executed": True, "failure": "misplaced", "position_error": 0.08, "angle_error_deg": 3.0, "start_feasible": True,
           "goal_feasible": True, "reachable": True, "width": 0.03, "stage": "", "placed_position_error": 0.07,
           "placed_angle_error_deg": 2.0, "carry_shift": 0.002, "carry_turn_deg": 1.0, "place_shift": 0.03, "place_turn_deg": 4.0}
    turned = {**off, "placed_position_error": 0.01, "placed_angle_error_deg": 45.0, "carry_turn_deg": 40.0, "place_shift": 0.0}
    after = {**off, "placed_position_error": 0.012, "place_shift": 0.0}
    stuck = {**after, "held_after_retreat": True}
    no_angle = {k: v for k, v in after.items() if k != "placed_angle_error_deg"}
    old = {k: v for k, v in off.items() if k not in ("placed_position_error", "placed_angle_error_deg")}
    good = {**off, "failure": "", "position_error": 0.01, "placed_position_error": 0.004}
    records = [{"status": "ok", "coverage": 0.0, "latency_ms": 1.0, "failure": "",
                "grasps": [off, turned, after, stuck, no_angle, old, good]}]
    assert cell_metrics(records)["misplaced_where"] == {
        "misplaced": 6, "set_down_off": 2, "moved_in_carry": 1, "moved_at_place": 1, "moved_after": 3, "not_let_go": 1,
        "angle_not_recorded": 1, "not_recorded": 1, "moves_recorded": 2, "release_recorded": 1}
    turned_at_rest = {**off, "position_error": 0.01, "angle_error_deg": 45.0}
    both = {**off, "angle_error_deg": 31.0}
    records[0]["grasps"] += [turned_at_rest, both]
    assert cell_metrics(records)["misplaced_by_error"] == {"angle": 1, "position": 6, "both": 1}


def test_paired_outcomes_count_the_grasps_both_runs_executed(tmp_path):
    """paired_outcomes pairs a grasp with the one of the same trial, gripper, method and rank at the same pose, and
    counts each side's outcome; a grasp another model proposed (another pose) or only one run executed is left out;
    `not let go` is unknown (None, "–" in the table) where a misplaced record has no held_after_retreat."""
    from gacgn_sim_eval.metrics import paired_outcomes
    from gacgn_sim_eval.report import write_comparison

    pose = [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0.3, 0, 0, 0, 1]
    moved = [*pose[:11], 0.31, *pose[12:]]

    def grasp(failure: str, at: list, **more) -> dict:
        errors = (0.01, 1.0) if failure in ("", "misplaced_within") else (0.2, 40.0)
        return {"executed": True, "failure": "misplaced" if failure.startswith("misplaced") else failure, "T_world_base": at,
                "position_error": errors[0], "angle_error_deg": errors[1], "start_feasible": True, "goal_feasible": True,
                "reachable": True, "width": 0.03, "depth": 0.02, **more}

    def record(method: str, grasps: list[dict]) -> dict:
        return {"trial": 0, "gripper": "panda", "method": method, "status": "ok", "objects": ["a"], "grasps": grasps,
                "proposed": len(grasps), "coverage": 0.0, "failure": ""}

    before = [record("gacgn", [grasp("misplaced", pose), grasp("", pose), grasp("dropped", pose)]),
              record("geometric", [grasp("", pose)])]
    after = [record("gacgn", [grasp("", pose), grasp("misplaced", pose, held_after_retreat=True),
                              {**grasp("", pose), "executed": False, "failure": "unreachable"}]),
             record("geometric", [grasp("", moved)])]
    paired = paired_outcomes(before, after)
    assert set(paired) == {("gacgn", "panda")}  # the geometric grasp moved: another grasp, not paired
    cell = paired["gacgn", "panda"]
    assert cell["grasps"] == 2  # the third was executed before only
    assert cell["before"] == {"succeeded": 1, "slipped": 0, "dropped": 0, "misplaced": 1, "not_let_go": None, "other": 0}
    assert cell["after"] == {"succeeded": 1, "slipped": 0, "dropped": 0, "misplaced": 1, "not_let_go": 1, "other": 0}
    table = write_comparison(before, after, 60, tmp_path / "ab.md", "cmd").read_text()
    assert "| GACGN | panda | 2 | 1 -> 1 | 0 -> 0 | 0 -> 0 | 1 -> 1 | – -> 1 | 0 -> 0 |" in table
