"""Running the benchmark (gacgn_sim_eval.runner and the CLI): the README's --quick command, scheduling, GIFs."""

import dataclasses

import pytest


def _readme_command(prefix: str) -> str:
    """The README's command line that starts with `prefix`, as a user copies it (without its comment)."""
    import pathlib

    readme = (pathlib.Path(__file__).resolve().parents[2] / "README.md").read_text()
    (line,) = [ln for ln in readme.splitlines() if ln.startswith(prefix)]
    return line.split("#")[0].strip()


@pytest.mark.slow
def test_readme_quick_command_runs_resumes_and_reports(eval_server, tmp_path):
    """The README's `gacgn-sim-eval run --quick ...`, exactly as written (every gripper and method, a server of its
    own), in a fresh folder: records, resume, the report and the charts."""
    import json
    import os
    import pathlib
    import shlex
    import subprocess
    import sys

    from gacgn_sim_eval.metrics import wilson
    from gacgn_sim_eval.report import write_report
    from gacgn_sim_eval.runner import GRIPPERS, BenchmarkConfig, read_records, run
    from gacgn_sim_eval.trial import FAILURES

    command = _readme_command("gacgn-sim-eval run --quick")
    env = {**os.environ, "PATH": f"{pathlib.Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    done = subprocess.run(shlex.split(command), capture_output=True, text=True, timeout=1500, cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / shlex.split(command)[shlex.split(command).index("--out") + 1]
    records = read_records(out / "trials.jsonl")
    config = BenchmarkConfig(trials=2, workers=1, proposals=20)
    methods = config.methods
    # A scene that fails (no free-standing target, not settled) is replaced by the next index: two valid trials per cell.
    failed = {r["trial"] for r in records if r["status"] == "scene_failed"}
    last = max(r["trial"] for r in records)
    assert len(set(range(last + 1)) - failed) == 2 and last not in failed
    assert {(r["trial"], r["gripper"], r["method"]) for r in records} == {(i, g, m) for i in range(last + 1) for g in GRIPPERS for m in methods}
    assert all(r["status"] != "error" for r in records), [r.get("reason") for r in records]
    assert len({r["version"] for r in records}) == 1
    versions = json.loads((out / "versions.json").read_text())
    (prov,) = versions.values()
    assert len(prov["commit"]) in (0, 40) and set(prov["models"]) >= {"gacgn_occupancy"}
    (logged,) = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert "--quick" in logged["command"] and logged["version"] == prov["id"] and logged["new_records"] == len(records)
    for r in records:
        if r["status"] == "ok":
            assert len(r["grasps"]) <= config.trial.grasps_per_trial and 0.0 <= r["coverage"] <= 1.0
            assert len(r["T_target"]) == 16 and len(r["T_world_camera"]) == 16 and r["camera"]["fx"] > 0
            assert len(r["object_poses"]) == len(r["objects"]) and r["target"] in r["objects"]
            if r["method"].startswith("gacgn") or r["method"] == "geometric":  # the server's planner: its rejection counts
                assert r["rejected"]["candidates"] >= r["proposed"]
            for g in r["grasps"]:
                assert g["failure"] in ("", *FAILURES) and len(g["T_world_base"]) == 16
                assert g["success"] == (g["failure"] == "") and (not g["success_strict"] or g["success"])
                assert not g["executed"] or (g["reachable"] and len(g["joint_targets"]) == 5)
                assert g["reachable"] or not g["executed"]
                assert isinstance(g["approach_flagged"], bool)
                if g["failure"] == "unreachable":
                    assert g["stage"] and not g["executed"] and g["start_feasible"] and g["goal_feasible"]
    assert any(g["executed"] for r in records if r["status"] == "ok" for g in r["grasps"])
    assert (out / "report.md").exists() and (out / "success.png").stat().st_size > 5000
    again = run(f"127.0.0.1:{eval_server.port}", out, config, progress=False)
    assert len(again) == len(records), "a rerun keeps finished trials and adds none"
    report = write_report(out, read_records(out / "trials.jsonl"), config, "test")
    text = report.read_text()
    assert "- run `gacgn-sim-eval run --quick" in text
    assert "paper Fig. 4" in text and "strict criterion" in text and "Labels + CON" in text and "Geometric" in text
    assert "By object source" in text and "Where feasible grasps are unreachable" in text
    cell = json.loads((out / "metrics.json").read_text())["cells"]["geometric"]["panda_large"]
    assert (cell["trials"], cell["scene_failures"], cell["errors"]) == (2, len(failed), 0)
    assert "Trials with a feasible grasp" in text and "The approach check on the executed grasps" in text
    a = cell["approach_check"]
    assert a["flagged_failed"] + a["flagged_succeeded"] == a["flagged"] <= a["executed"] and a["failed"] <= a["executed"]
    assert cell["trial_feasible"][0] == sum(any(g["start_feasible"] and g["goal_feasible"] for g in r["grasps"])
                                            for r in records if r["status"] == "ok" and r["method"] == "geometric"
                                            and r["gripper"] == "panda_large") / 2
    assert cell["reachable"] <= cell["feasible"] <= cell["proposed"]
    assert sum(b[3] for b in cell["success_by_width"]) == cell["reachable"], "every executed grasp lands in one width bin"
    assert "by grasp width" in text and ">= 8 cm" in text
    assert f"panda_large: scene indices 0-{last}, 2 valid, {len(failed)} failed scenes replaced" in text
    rate, lo, hi = wilson(3, 10)
    assert lo < rate < hi and (round(lo, 3), round(hi, 3)) == (0.108, 0.603)
    assert wilson(0, 7)[1] == 0.0 and wilson(7, 7)[2] == 1.0
    rep = subprocess.run([sys.executable, "-m", "gacgn_sim_eval.cli", "report", "--out", str(out)], capture_output=True, text=True)
    assert rep.returncode == 0, rep.stderr
    # Records of another version are refused in one table, unless --allow-mixed, which the header then states.
    other = dict(next(r for r in records if r["status"] == "ok"), version="0123456789ab")
    with (out / "trials.jsonl").open("a") as f:
        f.write(json.dumps(other) + "\n")
    rep = subprocess.run([sys.executable, "-m", "gacgn_sim_eval.cli", "report", "--out", str(out)], capture_output=True, text=True)
    assert rep.returncode == 2 and "versions" in rep.stderr and "--allow-mixed" in rep.stderr
    rep = subprocess.run([sys.executable, "-m", "gacgn_sim_eval.cli", "report", "--out", str(out), "--allow-mixed"], capture_output=True, text=True)
    assert rep.returncode == 0 and "Mixed versions" in (out / "report.md").read_text()


def test_failed_scenes_are_replaced_by_further_indices():
    """--trials N means N valid trials per gripper: scheduling and the report's selection skip failed scenes."""
    from gacgn_sim_eval.metrics import select_trials
    from gacgn_sim_eval.runner import BenchmarkConfig, _schedule

    config = BenchmarkConfig(trials=3, grippers=("panda", "robotiq_2f_140"), methods=("geometric", "gacgn"))
    methods = list(config.methods)
    assert [(i, g) for i, g, _ in _schedule([], config, methods)] == [(i, g) for i in range(3) for g in config.grippers]

    def rec(i, g, m, status="ok"):
        return {"trial": i, "gripper": g, "method": m, "status": status}

    records = [rec(i, "panda", m, "scene_failed" if i == 1 else "ok") for i in range(3) for m in methods]
    records += [rec(0, "robotiq_2f_140", "geometric")]
    errored = records + [rec(0, "robotiq_2f_140", "gacgn", "error")]
    assert _schedule(errored, config, methods)[0] == (0, "robotiq_2f_140", ["gacgn"]), "an error record is retried"
    tasks = _schedule(records, config, methods)
    assert tasks == [(0, "robotiq_2f_140", ["gacgn"]), (1, "robotiq_2f_140", methods), (2, "robotiq_2f_140", methods), (3, "panda", methods)]
    records += [rec(i, g, m) for i, g, todo in tasks for m in todo] + [rec(4, "panda", m) for m in methods]
    assert _schedule(records, config, methods) == []
    kept = select_trials(records, 3)
    assert {r["trial"] for r in kept if r["gripper"] == "panda"} == {0, 1, 2, 3}  # index 4 is beyond three valid trials
    assert {r["trial"] for r in kept if r["gripper"] == "robotiq_2f_140"} == {0, 1, 2}
    never = BenchmarkConfig(trials=2, grippers=("panda",), methods=("geometric",), max_indices=3)
    failing = [rec(i, "panda", "geometric", "scene_failed") for i in range(3)]
    assert _schedule(failing, never, ["geometric"]) == [], "gives up after max_indices scene indices"


@pytest.mark.slow
def test_watch_trial_records_a_gif(eval_server, tmp_path):
    """`gacgn-sim-eval trial --gif`: one trial in-process, every executed grasp in an animated GIF."""
    from PIL import Image

    from gacgn_sim_eval.runner import BenchmarkConfig, watch_trial

    config = BenchmarkConfig(proposals=6)
    for index in range(6):  # the first scene index that settles with a target and an executed grasp
        record = watch_trial(f"127.0.0.1:{eval_server.port}", tmp_path, config, index, "panda", "labels_con", gif=tmp_path / "t.gif")
        if record["status"] == "ok" and any(g["executed"] for g in record["grasps"]):
            break
    assert record["status"] == "ok" and any(g["executed"] for g in record["grasps"]), record
    with Image.open(record["gif"]) as im:
        assert 10 < im.n_frames <= record["gif_frames"] and im.size == (320, 240)  # identical frames merge


def test_gui_without_a_display_fails_clearly():
    import subprocess
    import sys

    env = {k: v for k, v in __import__("os").environ.items() if k != "DISPLAY"}
    out = subprocess.run([sys.executable, "-m", "gacgn_sim_eval.cli", "trial", "--gui"], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 2 and "--gui needs a display" in out.stderr


DECIDED = ("start_feasible", "goal_feasible", "T_world_base", "opening", "reachable", "flipped", "joint_targets", "executed",
           "width", "depth", "approach_flagged")
"""The fields of a grasp's record fixed before it is executed (ground truth, the chain, the proposal)."""


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_records_of_an_uninterrupted_one(eval_server, tmp_path):
    """SIGKILL a benchmark run (the CLI and its worker processes) once its first record is written, tear its
    last line as a kill mid-write would, and rerun the same command: every cell recorded once, the same
    records as a run never interrupted (apart from measured latencies and what the executions measured)."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from gacgn_sim_eval.runner import read_records

    def command(out):
        return [sys.executable, "-m", "gacgn_sim_eval.cli", "run", "--server", f"127.0.0.1:{eval_server.port}", "--out", str(out),
                "--trials", "4", "--grippers", "panda", "--methods", "geometric", "--workers", "1", "--quiet"]

    def cells(path):
        records = [dict(r) for r in read_records(path)]
        for r in records:
            r.pop("latency_ms", None)
            # What the protocol decides before execution; the executed motion follows OMPL's joint paths, whose
            # sampling is seeded per process and whose simplification is time-limited, so its measurements vary.
            r["grasps"] = [{k: g[k] for k in DECIDED if k in g} for g in r.get("grasps", [])]
        keys = [(r["trial"], r["gripper"], r["method"]) for r in records]
        assert len(keys) == len(set(keys)), "a cell recorded twice"
        return dict(zip(keys, records, strict=True))

    killed, whole = tmp_path / "killed", tmp_path / "whole"
    proc = subprocess.Popen(command(killed), start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    records = killed / "trials.jsonl"
    end = time.monotonic() + 600
    while time.monotonic() < end and proc.poll() is None and not (records.exists() and records.read_text().count("\n") >= 1):
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it was killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = records.read_text().count("\n")
    with records.open("a") as f:
        f.write('{"trial": 99, "gripper": "panda", "meth')  # a record torn by the kill
    done = subprocess.run(command(killed), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert subprocess.run(command(whole), capture_output=True, text=True, timeout=900).returncode == 0
    with pytest.warns(UserWarning, match="torn line"):
        resumed = cells(records)
    uninterrupted = cells(whole / "trials.jsonl")
    assert 1 <= before < len(uninterrupted), "killed mid-way"
    assert resumed == uninterrupted
    assert sum(r["status"] == "ok" for r in resumed.values()) == 4
    logged = [json.loads(line) for line in (killed / "runs.jsonl").read_text().splitlines()]
    assert len(logged) == 1 and logged[0]["new_records"] == len(uninterrupted) - before, "the killed run logged nothing"


def test_finger_speed_opening_margin_and_backends_name_their_own_version():
    """--finger-speed (refused outside (0, 2] m/s) and --opening-margin (outside [0, 0.1] m): a run with either is
    another protocol, so another version id; without them, no key of theirs in the provenance. So is a server whose
    backends run otherwise (their descriptions: runtime, device, prediction points on the target)."""
    import dataclasses
    import subprocess
    import sys
    from types import SimpleNamespace

    from gacgn_sim_eval.runner import BenchmarkConfig, provenance

    for command in ("run", "trial"):
        for bad, said in (("0", "must lie in (0, 2] m/s, got 0.0"), ("fast", "expected m/s in (0, 2] or 'unbounded', got 'fast'")):
            out = subprocess.run([sys.executable, "-m", "gacgn_sim_eval.cli", command, "--finger-speed", bad], capture_output=True, text=True, timeout=60)
            assert out.returncode == 2 and f"--finger-speed: {said}" in out.stderr
    from gacgn_sim_eval.cli import _finger_speed

    assert (_finger_speed("unbounded"), _finger_speed("0.1")) == (None, 0.1)
    info = SimpleNamespace(version="v", models=[])
    base = BenchmarkConfig()
    assert base.trial.finger_speed == 0.05  # the Panda hand's close
    unbounded = dataclasses.replace(base, trial=dataclasses.replace(base.trial, finger_speed=None))
    assert provenance(info, base)["id"] != provenance(info, unbounded)["id"] and provenance(info, base)["trial"]["finger_speed"] == 0.05
    out = subprocess.run([sys.executable, "-m", "gacgn_sim_eval.cli", "run", "--opening-margin", "0.2"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--opening-margin must lie in [0, 0.1] m" in out.stderr
    wide = dataclasses.replace(base, opening_margin=0.02)
    assert provenance(info, wide)["id"] != provenance(info, base)["id"] and "opening_margin" not in provenance(info, base)
    inside = dataclasses.replace(base, target_in_start=True)
    assert provenance(info, inside)["id"] != provenance(info, base)["id"] and "target_in_start" not in provenance(info, base)
    few = SimpleNamespace(version="v", models=[], backends=[SimpleNamespace(name="gacgn", description="... 256 prediction points on the target)")])
    assert provenance(few, base)["id"] != provenance(info, base)["id"] and "256" in provenance(few, base)["backends"]["gacgn"]


@pytest.mark.slow
def test_the_opening_margin_reaches_the_planners(eval_server, tmp_path):
    """BenchmarkConfig.opening_margin goes with each request: the executed grasps open w + 2 x margin (or fully
    where the width is not verified), for the server's planner and for the oracle's in-process one."""
    import dataclasses

    import numpy as np

    from gacgn.core.grippers import PRESETS
    from gacgn_sim_eval.runner import BenchmarkConfig, Worker

    g = PRESETS["panda_large"]
    for margin in (None, 0.02):
        config = dataclasses.replace(BenchmarkConfig(proposals=10), opening_margin=margin)
        worker = Worker(f"127.0.0.1:{eval_server.port}", config, tmp_path / "cache")
        try:
            records = worker.run_cell((3, "panda_large", ["geometric", "labels_con"]))
        finally:
            worker.close()
        assert all(r["status"] == "ok" for r in records), records
        expected = 0.005 if margin is None else margin
        grasps = [x for r in records for x in r["grasps"]]
        assert grasps
        for x in grasps:
            assert np.isclose(x["opening"], min(g.max_width, x["width"] + 2 * expected)) or np.isclose(x["opening"], g.max_width), x


def test_trials_on_ray_are_the_local_pools(eval_server, tmp_path):
    """`gacgn-sim-eval run --ray local`: the same records as the local pool (apart from measured latencies and what the
    executions measured: DECIDED)."""
    pytest.importorskip("ray")
    from gacgn_sim_eval.runner import BenchmarkConfig, read_records, run

    config = BenchmarkConfig(trials=2, grippers=("panda",), methods=("geometric",), workers=2, proposals=10)

    def cells(out):
        return {(r["trial"], r["gripper"], r["method"]): {**{k: v for k, v in r.items() if k != "latency_ms"},
                                                          "grasps": [{k: g[k] for k in DECIDED if k in g} for g in r.get("grasps", [])]}
                for r in read_records(out)}

    server = f"127.0.0.1:{eval_server.port}"
    run(server, tmp_path / "local", config, progress=False)
    run(server, tmp_path / "ray", dataclasses.replace(config, ray_address="local"), progress=False)
    local, on_ray = cells(tmp_path / "local" / "trials.jsonl"), cells(tmp_path / "ray" / "trials.jsonl")
    assert on_ray == local and sum(r["status"] == "ok" for r in local.values()) == 2
