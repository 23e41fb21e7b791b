"""bench/coverage_ceiling.py on the benchmark's first scenes: a search for a feasible label grasp per trial, resumed, and
set beside a benchmark run's coverage of the same trials; the table test it uses is exact against the boxes' corners."""

import json
import sys

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.nets.weights import WEIGHTS_DIR

sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
import coverage_ceiling  # noqa: E402


def test_the_hand_is_below_the_table_when_any_corner_of_its_boxes_is(rng=np.random.default_rng(0)):
    from scipy.spatial.transform import Rotation

    gripper = PRESETS["robotiq_2f_140"]
    T = np.repeat(np.eye(4)[None], 200, axis=0)
    T[:, :3, :3] = Rotation.random(200, random_state=1).as_matrix()
    T[:, :3, 3] = rng.uniform(-0.2, 0.2, (200, 3))
    openings = rng.uniform(gripper.min_width, gripper.max_width, 200)
    expected = [min((np.array([x, y, w]) @ Tk[:3, :3].T + Tk[:3, 3])[2] for lo, hi in gripper.boxes(float(o))
                    for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for w in (lo[2], hi[2])) < 0.01 for Tk, o in zip(T, openings, strict=True)]
    got = coverage_ceiling.hand_below(T, openings, gripper, 0.01)
    assert got.tolist() == expected and 0 < got.sum() < len(got)


def test_the_ceiling_on_two_trials_resumes_and_matches_a_runs_trials(tmp_path):
    records = tmp_path / "trials.jsonl"  # a benchmark run's records of the same two trials (scene indices 1 and 3)
    args = ["--trials", "1", "--samples", "60", "--keep", "4", "--grippers", "panda", "--out", str(tmp_path / "out")]
    assert coverage_ceiling.main(args) == 0
    first = json.loads((tmp_path / "out" / "trials_panda.jsonl").read_text().splitlines()[-1])
    assert first["status"] == "ok" and first["sampled"] <= 60 and first["label_grasps"] >= first["above_table"]
    assert (first["found"] is not None) == first["feasible"] and first["checks"] >= 1
    assert 0 <= first["checker_kept"] <= first["feasible_found"] <= 4 and first["keep"] == 4
    rows = [{"gripper": "panda", "status": "ok", "method": "m", "trial": first["trial"], "target": first["target"],
             "grasps": [{"start_feasible": True, "goal_feasible": True}]}]
    records.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    assert coverage_ceiling.main([*args[:1], "2", *args[2:], "--records", str(records)]) == 0  # one more: the first kept
    now = [json.loads(line) for line in (tmp_path / "out" / "trials_panda.jsonl").read_text().splitlines()]
    assert first in now and len({r["trial"] for r in now}) == len(now)  # kept, not redone
    result = json.loads((tmp_path / "out" / "ceiling.json").read_text())["grippers"]["panda"]
    assert result["trials"] == 2 and 0.0 <= result["ceiling"][1] <= result["ceiling"][0] <= result["ceiling"][2] <= 1.0
    assert result["checker_passes_a_found_grasp"] <= result["with_a_feasible_grasp"]
    method = result["methods"]["m"]
    assert method["trials"] == 1 and method["covered_of_the_feasible"] + len(method["covered_without_a_feasible_label"]) == 1
    rows[0]["target"] = "not_the_target"
    records.write_text(json.dumps(rows[0]) + "\n")
    try:
        coverage_ceiling.main([*args[:1], "2", *args[2:], "--records", str(records)])
    except ValueError as e:
        assert "not the same scenes" in str(e)
    else:
        raise AssertionError("records of other scenes were taken")


def test_a_hand_left_out_as_inside_the_table_collides_by_ground_truth(tmp_path):
    """What the ceiling leaves unchecked (a box corner INTO_TABLE or more below the table top) ground truth rejects."""
    from gacgn.core.grippers import base_poses
    from gacgn.data.objects import library
    from gacgn.planning.planner import grasp_frames
    from gacgn_sim_eval.methods import gripper_label_grasps
    from gacgn_sim_eval.runner import BenchmarkConfig, Worker

    worker = Worker("", BenchmarkConfig(), tmp_path / "cache", specs=[s for s in library() if s.split == "test"])
    try:
        trial, gripper, body, labels = coverage_ceiling.trial_target(worker, 1, "panda")
        obs = trial.observation
        c, openings = gripper_label_grasps(labels, obs.T_world_object, gripper)
        T = base_poses(grasp_frames(c), gripper, c.depths, coverage_ceiling.INSERTIONS[0])
        inside = np.flatnonzero(coverage_ceiling.hand_below(T, openings, gripper, -coverage_ceiling.INTO_TABLE))
        assert len(inside) >= 30
        for i in np.random.default_rng(0).choice(inside, 30, replace=False):
            assert not trial.world.checker.check(T[i], float(openings[i]), trial.world.obstacles, body, obs.T_target).start
    finally:
        worker.close()
