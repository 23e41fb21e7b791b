"""The pick-and-place benchmark: trials over methods x grippers, per-trial JSONL, metrics, report and charts.

Trial i uses the same scene (objects of the test split, settled), camera and T_target for every
method and gripper, so the cells compare like with like. Each cell takes the method's top
`grasps_per_trial` grasps, checks them with ground truth, and executes every feasible one from
the same initial state (gacgn_sim_eval.trial). Records are appended to trials.jsonl as they finish;
a rerun skips the (trial, gripper, method) records already there.

`trials` counts valid trials: a scene index whose scene fails (objects still moving after settling,
no free-standing target, the target hidden or no free goal) is recorded as `scene_failed` and
replaced by the next index, until each gripper has `trials` indices with a usable scene. The
indices a cell uses therefore depend only on the seed, not on the order trials finish in.

Metrics per cell, each with a Wilson 95 % interval:
  success_collision_free  successes / executed (ground-truth feasible) grasps      (paper Fig. 4)
  success_overall         successes / proposed top grasps                         (paper Fig. 5)
  trial_success           trials in which some proposed grasp succeeded
  start_feasible, goal_feasible   proposed grasps ground truth finds collision-free at start / goal
  coverage                share of the target's label contacts within 1 cm of a proposed contact
  latency_ms              the planner's median latency
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import pathlib
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
from gacgn_client import GraspPlannerClient
from gacgn_sim_eval import methods as M
from gacgn_sim_eval.robot import pq_to_pose
from gacgn_sim_eval.trial import FAILURES, TrialConfig, TrialWorld
from scipy.spatial import cKDTree

from gacgn.grippers import PRESETS
from gacgn.objects import build_with_mass, library
from gacgn.scenes import Simulator, UnstableScene

METHODS = {
    "labels_con": "Labels + CON",
    "gacgn": "GACGN",
    "gacgn_beyond_panda": "GACGN (>Panda)",
    "panda_only_con": "Panda-only + CON (CGN + CON stand-in)",
    "geometric": "Geometric (GPD-style)",
}
"""Rows of the tables."""
GRIPPERS = ("panda", "panda_large", "robotiq_2f_140")
"""Columns of the tables."""
BACKENDS = {"gacgn": "gacgn", "gacgn_beyond_panda": "gacgn", "panda_only_con": "gacgn_panda", "geometric": "geometric"}
"""The server backend behind each planner method (labels_con uses the labels, not a backend)."""


@dataclass(frozen=True)
class BenchmarkConfig:
    trials: int = 60
    """Valid trials per cell (the paper had 30): scene indices whose scene failed are replaced."""
    max_indices: int = 0
    """Most scene indices tried per gripper while replacing failed scenes (0: 3 x trials)."""
    grippers: tuple[str, ...] = GRIPPERS
    methods: tuple[str, ...] = tuple(METHODS)
    seed: int = 0
    workers: int = 0
    """Processes (0: all cores)."""
    proposals: int = 50
    """Grasps requested per call (coverage is measured on all of them; the top ones are executed)."""
    trial: TrialConfig = field(default_factory=TrialConfig)


def available_methods(info) -> dict[str, str]:
    """Method -> "" when the server can run it, else why not."""
    backends = {b.name for b in info.backends}
    checkers = {c.name for c in info.collision_checkers}
    default_checker = next((c.name for c in info.collision_checkers if c.is_default), "")
    con = "" if "occupancy" in checkers else "the server has no occupancy checker (CON); it uses pointcloud"
    return {
        "labels_con": "",
        "gacgn": "" if "gacgn" in backends else "no gacgn backend (bundled weights missing)",
        "gacgn_beyond_panda": "" if "gacgn" in backends else "no gacgn backend (bundled weights missing)",
        "panda_only_con": "" if "gacgn_panda" in backends else "no gacgn_panda backend (Panda-only weights missing)",
        "geometric": "",
        "_checker": default_checker,
        "_con_note": con,
    }


def test_objects() -> list:
    """Held-out objects: the test split of the library (procedural and named first, then random_urdfs)."""
    return [s for s in library() if s.split == "test"]


_state: dict = {}


def _init(server: str, config: BenchmarkConfig, cache: str) -> None:
    _state.update(server=server, config=config, cache=pathlib.Path(cache), client=None, sim=None)


def run_cell(task: tuple[int, str, list[str]]) -> list[dict]:
    """Trial `index` for `gripper` with each of `method_names`; returns one record per method.

    A failed call is recorded (status "error" with the message) rather than stopping the benchmark."""
    index, gripper_name, method_names = task
    try:
        return _run_cell(index, gripper_name, method_names)
    except Exception as e:  # noqa: BLE001 - recorded; the run goes on with the other trials
        return [{"trial": index, "gripper": gripper_name, "method": m, "status": "error", "reason": f"{type(e).__name__}: {e}"} for m in method_names]


def _connect(gui: bool = False) -> None:
    if _state["client"] is None:
        _state["client"] = GraspPlannerClient(_state["server"], timeout=600)
        _state["sim"] = Simulator(_state["cache"] / "objects", _state["config"].trial.scene, gui=gui)


def _run_cell(index: int, gripper_name: str, method_names: list[str]) -> list[dict]:
    config: BenchmarkConfig = _state["config"]
    _connect()
    client, sim = _state["client"], _state["sim"]
    gripper = PRESETS[gripper_name]
    specs = test_objects()
    rng = np.random.default_rng([config.seed, index])
    n = int(rng.integers(config.trial.scene.min_objects, config.trial.scene.max_objects + 1))
    models = [build_with_mass(specs[i]) for i in rng.choice(len(specs), n, replace=False)]
    base = {"trial": index, "gripper": gripper_name, "objects": [m.spec.object_id for m in models]}
    try:
        world = TrialWorld(sim, models, gripper, rng, config.trial)
    except UnstableScene as e:
        return [{**base, "method": m, "status": "scene_failed", "reason": str(e)} for m in method_names]
    alone = world.resting_alone()
    if not alone:
        return [{**base, "method": m, "status": "scene_failed", "reason": "no free-standing object"} for m in method_names]
    target = alone[int(rng.integers(len(alone)))]
    obs = world.observe(target, rng)
    if obs is None:
        return [{**base, "method": m, "status": "scene_failed", "reason": "target hidden or no free goal"} for m in method_names]
    body = world.objects[target]
    T_obj = pq_to_pose(*p.getBasePositionAndOrientation(body, physicsClientId=sim.client))
    labels = M.object_labels(models[target], _state["cache"] / "labels")
    label_contacts = labels.directed()[0] @ T_obj[:3, :3].T + T_obj[:3, 3]
    records = []
    planned: dict[str, M.Proposal] = {}  # one request per backend: gacgn and gacgn_beyond_panda share theirs
    for method in method_names:
        record = {**base, "method": method, "target": models[target].spec.object_id, "status": "ok"}
        mrng = np.random.default_rng([config.seed, index, len(method)])
        if method == "labels_con":
            proposal = M.labels_proposal(client, obs, labels, T_obj, gripper, config.proposals, mrng)
        else:
            backend = BACKENDS[method]
            if backend not in planned:
                planned[backend] = M.planner_proposal(client, obs, gripper, backend, config.proposals, seed=index)
            proposal = planned[backend]
            if method == "gacgn_beyond_panda":
                proposal = M.beyond_panda(proposal)
        record["proposed"] = len(proposal)
        record["latency_ms"] = proposal.latency_ms
        if len(proposal):
            dist, _ = cKDTree(proposal.contacts).query(label_contacts, k=1)
            record["coverage"] = float(np.mean(dist < 0.01))
        else:
            record["coverage"] = 0.0
        top = proposal.head(config.trial.grasps_per_trial)
        outcomes = [world.execute(target, top.T_world_base[i], float(top.openings[i]), obs.T_target).as_dict() for i in range(len(top))]
        for o, w, d in zip(outcomes, top.widths, top.depths, strict=True):
            o["width"], o["depth"] = float(w), float(d)
        record["grasps"] = outcomes
        record["failure"] = "no_grasp" if not outcomes else ""
        records.append(record)
    return records


def watch_trial(server: str, out: pathlib.Path, config: BenchmarkConfig, index: int, gripper: str, method: str,
                gif: pathlib.Path | None = None, gui: bool = False, speed: float = 1.0) -> dict:
    """Run trial `index` for one gripper and method in this process, in the PyBullet GUI and/or recorded
    as a GIF of every executed grasp (gacgn_sim_eval.recording); returns its record."""
    from gacgn_sim_eval.recording import GifRecorder, RealTime, add_hook

    _init(server, config, str(out / "cache"))
    _connect(gui=gui)
    client_id = _state["sim"].client
    recorder = GifRecorder(client_id) if gif is not None else None
    if recorder is not None:
        add_hook(client_id, recorder)
    if gui:
        add_hook(client_id, RealTime(speed))
    try:
        (record,) = run_cell((index, gripper, [method]))
        if recorder is not None and recorder.frames:
            record["gif"] = str(recorder.save(gif))
            record["gif_frames"] = len(recorder.frames)
        elif recorder is not None:
            record["gif"] = ""  # nothing moved: no grasp was feasible, or the trial failed before it
        return record
    finally:
        _state["client"].close()
        _state["sim"].close()
        _state.clear()


def read_records(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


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


def _schedule(records: list[dict], config: BenchmarkConfig, methods: list[str]) -> list[tuple[int, str, list[str]]]:
    """Tasks still to run: per gripper, every method on indices 0, 1, ... until `trials` of them have
    a usable scene (indices whose scene is not known yet count as usable until they are run)."""
    done = {(r["trial"], r["gripper"], r["method"]) for r in records}
    usable = scene_status(records)
    limit = config.max_indices or 3 * config.trials
    tasks = []
    for g in config.grippers:
        valid = 0
        for i in range(limit):
            if valid == config.trials:
                break
            if not usable.get((g, i), True):
                continue
            valid += 1
            todo = [m for m in methods if (i, g, m) not in done]
            if todo:
                tasks.append((i, g, todo))
    return sorted(tasks)


def run(server: str, out: pathlib.Path, config: BenchmarkConfig, progress: bool = True) -> list[dict]:
    """Run (or resume) the benchmark against `server` until every cell has `config.trials` valid
    trials (or `max_indices` scene indices were tried); returns every record."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    path = out / "trials.jsonl"
    records = read_records(path)
    with GraspPlannerClient(server, timeout=60) as client:
        client.wait_until_ready(120)
        availability = available_methods(client.server_info())
    methods = [m for m in config.methods if not availability.get(m)]
    workers = config.workers or os.cpu_count() or 1
    # spawn, not fork: a forked child inherits the parent's gRPC threads and can hang in them.
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_init, initargs=(server, config, str(out / "cache"))) as pool, path.open("a") as f:
        # Rounds: a failed scene found in one round is replaced by a further index in the next.
        while tasks := _schedule(records, config, methods):
            for new in tqdm(pool.imap_unordered(run_cell, tasks), total=len(tasks), desc="trials", disable=not progress):
                for r in new:
                    f.write(json.dumps(r) + "\n")
                f.flush()
                records += new
    (out / "availability.json").write_text(json.dumps(availability, indent=2))
    return read_records(path)


# --------------------------------------------------------------------------- metrics and report


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float, float]:
    """(rate, low, high) of a binomial proportion with the Wilson score interval."""
    if n == 0:
        return float("nan"), float("nan"), float("nan")
    phat = successes / n
    denom = 1 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    return phat, max(0.0, centre - half), min(1.0, centre + half)


WIDTH_BINS = (0.0, 0.02, 0.04, 0.06, 0.08, math.inf)
"""Edges (m) of the grasp-width bins of the report's success-by-width table."""


def cell_metrics(records: list[dict]) -> dict:
    ok = [r for r in records if r.get("status") == "ok"]
    scene_failures = sum(r.get("status") == "scene_failed" for r in records)
    grasps = [g for r in ok for g in r["grasps"]]
    executed = [g for g in grasps if g["executed"]]
    successes = sum(g["success"] for g in grasps)
    failures = {f: sum(1 for r in ok if r.get("failure") == f) + sum(1 for g in grasps if g["failure"] == f) for f in FAILURES}
    latencies = [r["latency_ms"] for r in ok if r.get("latency_ms") is not None and not math.isnan(r["latency_ms"])]
    return {
        "trials": len(ok),
        "scene_failures": scene_failures,
        "errors": len(records) - len(ok) - scene_failures,
        "proposed": len(grasps),
        "executed": len(executed),
        "success_collision_free": wilson(successes, len(executed)),
        "success_overall": wilson(successes, len(grasps)),
        "trial_success": wilson(sum(any(g["success"] for g in r["grasps"]) for r in ok), len(ok)),
        "start_feasible": wilson(sum(g["start_feasible"] for g in grasps), len(grasps)),
        "goal_feasible": wilson(sum(g["goal_feasible"] for g in grasps), len(grasps)),
        "coverage": float(np.mean([r["coverage"] for r in ok])) if ok else float("nan"),
        "latency_ms": float(np.median(latencies)) if latencies else float("nan"),
        "failures": failures,
        "success_by_width": [
            (*wilson(sum(g["success"] for g in b), len(b)), len(b))
            for b in ([g for g in executed if lo <= g["width"] < hi] for lo, hi in zip(WIDTH_BINS[:-1], WIDTH_BINS[1:], strict=True))
        ],
    }


def summarise(records: list[dict]) -> dict:
    cells: dict = {}
    for r in records:
        cells.setdefault(r["method"], {}).setdefault(r["gripper"], []).append(r)
    return {m: {g: cell_metrics(rs) for g, rs in by_g.items()} for m, by_g in cells.items()}


def _fmt(metric: tuple[float, float, float], n: int) -> str:
    rate, lo, hi = metric
    if math.isnan(rate):
        return "– (0)"
    return f"{100 * rate:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] ({n})"


def write_report(out: pathlib.Path, records: list[dict], config: BenchmarkConfig, command: str) -> pathlib.Path:
    """report.md with the paper's tables, metrics.json, and bar charts as PNG."""
    records = select_trials(records, config.trials)
    summary = summarise(records)
    availability = json.loads((out / "availability.json").read_text()) if (out / "availability.json").exists() else {}
    (out / "metrics.json").write_text(json.dumps(summary, indent=2))
    grippers = [g for g in config.grippers]
    lines = [
        "# Pick-and-place benchmark",
        "",
        f"Command: `{command}`. {config.trials} valid trials per cell requested (a scene index whose scene failed "
        f"to settle, had no free-standing target, or hid it is replaced by the next index); seed {config.seed}; top "
        f"{config.trial.grasps_per_trial} grasps executed per trial; success = object within "
        f"{100 * config.trial.position_tolerance:.0f} cm and {config.trial.angle_tolerance_deg:.0f} deg of its target pose. "
        "Cells: rate [Wilson 95 % interval] (n).",
        f"Collision checker of the server: `{availability.get('_checker', '?')}`. {availability.get('_con_note', '')}",
        "",
    ]
    usable = scene_status(records)
    for g in grippers:
        indices = sorted(i for (gg, i) in usable if gg == g)
        if indices:
            failed = sum(not usable[(g, i)] for i in indices)
            lines.append(f"- {g}: scene indices 0-{indices[-1]}, {len(indices) - failed} valid, {failed} failed scenes replaced")
    lines.append("")
    tables = [
        ("Execution success of collision-free grasps (paper Fig. 4)", "success_collision_free", "executed"),
        ("Overall execution success (paper Fig. 5)", "success_overall", "proposed"),
        ("Trials with a successful grasp", "trial_success", "trials"),
        ("Start feasibility (ground truth)", "start_feasible", "proposed"),
        ("Goal feasibility (ground truth)", "goal_feasible", "proposed"),
    ]
    header = "| method | " + " | ".join(grippers) + " |"
    rule = "|---|" + "---|" * len(grippers)
    for title, key, count in tables:
        lines += [f"## {title}", "", header, rule]
        for m in config.methods:
            why = availability.get(m, "")
            if why:
                lines.append(f"| {METHODS[m]} | " + " | ".join(f"not available: {why}" for _ in grippers) + " |")
                continue
            cells = [
                _fmt(summary[m][g][key], summary[m][g][count]) if g in summary.get(m, {}) else "– (no trials)" for g in grippers
            ]
            lines.append(f"| {METHODS[m]} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Coverage and latency", "", "| method | " + " | ".join(f"{g} coverage / latency" for g in grippers) + " |", rule]
    for m in config.methods:
        if availability.get(m) or m not in summary:
            continue
        cells = [
            f"{100 * summary[m][g]['coverage']:.0f}% / {summary[m][g]['latency_ms']:.0f} ms" if g in summary[m] else "–" for g in grippers
        ]
        lines.append(f"| {METHODS[m]} | " + " | ".join(cells) + " |")
    lines += ["", "## Failure causes (counts over proposed grasps; no_grasp over trials)", "", "| method | gripper | " + " | ".join(FAILURES) + " |", "|---|---|" + "---|" * len(FAILURES)]
    for m, by_g in summary.items():
        for g, cell in by_g.items():
            lines.append(f"| {METHODS.get(m, m)} | {g} | " + " | ".join(str(cell["failures"][f]) for f in FAILURES) + " |")
    bins = [f"{100 * lo:.0f}-{100 * hi:.0f} cm" if math.isfinite(hi) else f">= {100 * lo:.0f} cm" for lo, hi in zip(WIDTH_BINS[:-1], WIDTH_BINS[1:], strict=True)]
    lines += ["", "## Execution success of collision-free grasps by grasp width", "", "| method | gripper | " + " | ".join(bins) + " |", "|---|---|" + "---|" * len(bins)]
    for m, by_g in summary.items():
        for g, cell in by_g.items():
            lines.append(f"| {METHODS.get(m, m)} | {g} | " + " | ".join(_fmt(b[:3], b[3]) for b in cell["success_by_width"]) + " |")
    lines += ["", "![success rates](success.png)", ""]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    _bar_chart(out / "success.png", summary, config)
    return report


def _bar_chart(path: pathlib.Path, summary: dict, config: BenchmarkConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    methods = [m for m in config.methods if m in summary]
    width = 0.8 / max(1, len(methods))
    for ax, (key, title) in zip(axes, (("success_collision_free", "collision-free grasps (Fig. 4)"), ("success_overall", "overall (Fig. 5)")), strict=True):
        for k, m in enumerate(methods):
            xs, ys, lo, hi = [], [], [], []
            for j, g in enumerate(config.grippers):
                if g in summary[m] and not math.isnan(summary[m][g][key][0]):
                    rate, a, b = summary[m][g][key]
                    xs.append(j + k * width)
                    ys.append(100 * rate)
                    lo.append(100 * (rate - a))
                    hi.append(100 * (b - rate))
            ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=METHODS[m])
        ax.set_xticks(np.arange(len(config.grippers)) + 0.4 - width / 2, config.grippers)
        ax.set(title=f"execution success, {title}", ylabel="%", ylim=(0, 100))
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)

