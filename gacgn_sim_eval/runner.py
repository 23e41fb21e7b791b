"""Running the pick-and-place benchmark: trials over methods x grippers in worker processes, records in JSONL.

Trial i uses the same scene (objects of the test split, or of --objects folders, settled), camera and
T_target for every method and gripper, so the cells compare like with like; they depend only on the
seed and i. Each cell takes the method's top `grasps_per_trial` grasps, checks them with ground truth,
checks each feasible one's kinematic chain, and executes every reachable one from the same initial
state (gacgn_sim_eval.trial). Records are appended to trials.jsonl as they finish (flushed and
fsynced); a rerun skips the (trial, gripper, method) records already there, retries error records,
and ignores a torn last line.

`trials` counts valid trials: a scene index whose scene fails (objects still moving after settling,
no free-standing target, the target hidden or no free goal) is recorded as `scene_failed` and
replaced by the next index, until each gripper has `trials` indices with a usable scene.

Every record carries `version`, the id of the run's provenance (git commit and whether the tree was
dirty, the package version, each server model's sha256, the trial protocol), written to versions.json.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import pathlib
import subprocess
from dataclasses import dataclass, field
from importlib import metadata

import numpy as np
import pybullet as p
from gacgn_client import GraspPlannerClient
from scipy.spatial import cKDTree

from gacgn.core.files import append_jsonl, end_torn_line, read_jsonl, write_text_atomic
from gacgn.core.grippers import PRESETS, GripperSpec
from gacgn.core.transforms import pose_from_pq
from gacgn.data.objects import ObjectSpec, build_with_mass, library
from gacgn.data.scenes import Simulator, UnstableScene
from gacgn.planning.planner import approach_poses
from gacgn_sim_eval.methods import METHODS, Method, Proposal, object_labels, registry
from gacgn_sim_eval.metrics import scene_status
from gacgn_sim_eval.trial import Observation, TrialConfig, TrialWorld

GRIPPERS = ("panda", "panda_large", "robotiq_2f_140")
"""Columns of the tables."""


@dataclass(frozen=True)
class BenchmarkConfig:
    trials: int = 60
    """Valid trials per cell (the paper had 30): scene indices whose scene failed are replaced."""
    max_indices: int = 0
    """Most scene indices tried per gripper while replacing failed scenes (0: 3 x trials)."""
    grippers: tuple[str, ...] = GRIPPERS
    methods: tuple[str, ...] = tuple(METHODS)
    """Every registered method (gacgn_sim_eval.methods.METHODS), in the tables' row order."""
    seed: int = 0
    workers: int = 0
    """Processes, or Ray actors with ray_address (0: all cores)."""
    ray_address: str = ""
    """Run the trials as Ray actors (gacgn.core.ray_workers): "local", "auto" or a cluster's address; the server must
    be reachable from every node and the output folder shared. Empty: a local process pool."""
    proposals: int = 50
    """Grasps requested per call (coverage is measured on all of them; the top ones are executed)."""
    objects: tuple[str, ...] = ()
    """Folders of meshes to draw the objects from (gacgn.data.user_meshes); empty: the library's test split."""
    object_scale: float = 1.0
    """Metres per mesh unit of the --objects meshes."""
    opening_margin: float | None = None
    """Metres per finger beyond each grasp's width that the planners open (ProposeOptions.opening_margin); None:
    the planner's default."""
    target_in_start: bool | None = None
    """Whether the planners' start check includes the target in its learned occupancy (ProposeOptions.target_in_start;
    `--start-without-target` gives False); None: the planner's default (True)."""
    trial: TrialConfig = field(default_factory=TrialConfig)


def test_objects() -> list[ObjectSpec]:
    """Held-out objects: the test split of the library (procedural and named first, then random_urdfs)."""
    return [s for s in library() if s.split == "test"]


def git_state(root: pathlib.Path | None = None) -> tuple[str, bool]:
    """(commit, whether tracked files differ from it) of the checkout this package runs from; ("", False) outside git."""
    root = root or pathlib.Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "", False
    return commit, bool(dirty.strip())


def provenance(info, config: BenchmarkConfig) -> dict:
    """What a run's records depend on, and its id (the sha256 of the rest, 12 hex digits)."""
    commit, dirty = git_state()
    try:
        package = metadata.version("gacgn")
    except metadata.PackageNotFoundError:
        package = ""
    prov = {
        "commit": commit,
        "dirty": dirty,
        "package_version": package,
        "server_version": info.version,
        "models": {m.name: m.sha256 for m in info.models},
        # how the server runs its backends (runtime, device, prediction points on the target)
        "backends": {b.name: b.description for b in getattr(info, "backends", ())},
        "trial": dataclasses.asdict(config.trial),
        "seed": config.seed,
        "proposals": config.proposals,
        "objects": list(config.objects),
        "object_scale": config.object_scale,
        **({} if config.opening_margin is None else {"opening_margin": config.opening_margin}),  # older ids unchanged
        **({} if config.target_in_start is None else {"target_in_start": config.target_in_start}),
    }
    prov["id"] = hashlib.sha256(json.dumps(prov, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return prov


APPROACH_STEPS = 4
"""Poses per approach in approach_flags (the planner's default approach_steps)."""


def approach_flags(client: GraspPlannerClient, obs: Observation, gripper: GripperSpec, top: Proposal, distance: float) -> np.ndarray:
    """(K,) bool: the server's checker finds the grasp's approach blocked, the gripper backed off along -approach by up
    to `distance` m (APPROACH_STEPS poses, fingers at the grasp's opening) at the start, or along the place at the goal
    (the scene without the target); what the planner's approach check (options.approach_distance) would reject."""
    K = len(top)
    if K == 0:
        return np.zeros(0, dtype=bool)
    openings = np.repeat(np.clip(top.openings, gripper.min_width, gripper.max_width), APPROACH_STEPS)
    blocked = np.zeros(K, dtype=bool)
    for T_world_base, ignore in ((top.T_world_base, None), (obs.T_target @ top.T_world_base, obs.mask)):
        path = approach_poses(T_world_base, distance, APPROACH_STEPS).reshape(-1, 4, 4)
        check = client.check_collision(obs.points_world, path, gripper.as_dict(), ignore_mask=ignore, camera_pose=obs.T_world_camera,
                                       points_in_world=True, openings=openings)
        blocked |= check.in_collision.reshape(K, APPROACH_STEPS).any(axis=1)
    return blocked


@dataclass
class TrialSetup:
    """One trial's scene as every method sees it: the settled world (with its ground-truth checker), the
    observation (cloud, mask, camera, T_target, and for oracles the target's true model and pose), the target's
    index in world.objects, and the object models."""

    world: TrialWorld
    observation: Observation
    target: int
    models: list


class Worker:
    """One process's benchmark state: its client, simulator and methods, made on the first trial."""

    def __init__(self, server: str, config: BenchmarkConfig, cache: pathlib.Path, version: str = "",
                 specs: list[ObjectSpec] | None = None) -> None:
        """specs: the objects to draw from, when the caller has them (run() prepares --objects once); else
        found on the first trial."""
        self.server, self.config, self.cache, self.version = server, config, cache, version
        self.client: GraspPlannerClient | None = None
        self.sim: Simulator | None = None
        self.methods: dict[str, Method] = registry(cache)
        self._specs = specs

    def connect(self, gui: bool = False) -> None:
        """The client of the server and the simulator, made once."""
        if self.client is None:
            self.client = GraspPlannerClient(self.server, timeout=600)
        self.connect_sim(gui)

    def connect_sim(self, gui: bool = False) -> None:
        """The simulator alone (what `setup` needs), made once."""
        if self.sim is None:
            self.sim = Simulator(self.cache / "objects", self.config.trial.scene, gui=gui)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.sim is not None:
            self.sim.close()
        self.client = self.sim = None

    def specs(self) -> list[ObjectSpec]:
        if self._specs is None:
            if self.config.objects:
                from gacgn.data.user_meshes import folder_objects

                self._specs = folder_objects([pathlib.Path(d) for d in self.config.objects], self.config.object_scale, self.cache)[0]
            else:
                self._specs = test_objects()
        return self._specs

    def build(self, spec: ObjectSpec):
        if spec.source == "mesh":
            from gacgn.data.user_meshes import build_object

            return build_object(spec, self.cache)
        return build_with_mass(spec)

    def run_cell(self, task: tuple[int, str, list[str]]) -> list[dict]:
        """Trial `index` for `gripper` with each of `method_names`; one record per method. A failure is
        recorded (status "error" with the message) rather than stopping the benchmark; a rerun retries it."""
        index, gripper_name, method_names = task
        try:
            return self._run_cell(index, gripper_name, method_names)
        except Exception as e:  # noqa: BLE001 - recorded; the run goes on with the other trials
            return [{"trial": index, "gripper": gripper_name, "method": m, "status": "error", "version": self.version,
                     "reason": f"{type(e).__name__}: {e}"} for m in method_names]

    def setup(self, index: int, gripper_name: str) -> tuple[TrialSetup | None, dict]:
        """Trial `index`'s scene for `gripper_name`, as every method sees it: (the setup, the record fields every
        method's record shares), or (None, those fields with the scene's `status` "scene_failed" and `reason`)
        when the scene is not usable (objects still moving, no free-standing target, the target hidden or no
        free goal). Depends only on the seed and the index."""
        config = self.config
        self.connect_sim()
        sim = self.sim
        specs = self.specs()
        rng = np.random.default_rng([config.seed, index])
        n = int(rng.integers(config.trial.scene.min_objects, config.trial.scene.max_objects + 1))
        models = [self.build(specs[i]) for i in rng.choice(len(specs), min(n, len(specs)), replace=False)]
        base = {"trial": index, "gripper": gripper_name, "objects": [m.spec.object_id for m in models], "version": self.version}
        try:
            world = TrialWorld(sim, models, PRESETS[gripper_name], rng, config.trial)
        except UnstableScene as e:
            return None, {**base, "status": "scene_failed", "reason": str(e)}
        base["object_poses"] = [T.reshape(-1).tolist() for T in world.settled.poses]
        alone = world.resting_alone()
        if not alone:
            return None, {**base, "status": "scene_failed", "reason": "no free-standing object"}
        target = alone[int(rng.integers(len(alone)))]
        obs = world.observe(target, rng)
        if obs is None:
            return None, {**base, "status": "scene_failed", "reason": "target hidden or no free goal"}
        body = world.objects[target]
        T_obj = pose_from_pq(*p.getBasePositionAndOrientation(body, physicsClientId=sim.client))
        obs.max_grasps, obs.seed, obs.target_model, obs.T_world_object = config.proposals, index, models[target], T_obj
        obs.opening_margin, obs.target_in_start = config.opening_margin, config.target_in_start
        return TrialSetup(world, obs, target, models), base

    def _run_cell(self, index: int, gripper_name: str, method_names: list[str]) -> list[dict]:
        config = self.config
        self.connect()
        client, gripper = self.client, PRESETS[gripper_name]
        trial, base = self.setup(index, gripper_name)
        if trial is None:
            shared = {k: v for k, v in base.items() if k not in ("status", "reason")}
            return [{**shared, "method": m, "status": base["status"], "reason": base["reason"]} for m in method_names]
        world, obs, target, models = trial.world, trial.observation, trial.target, trial.models
        T_obj = obs.T_world_object
        labels = object_labels(models[target], self.cache / "labels")
        label_contacts = labels.directed()[0] @ T_obj[:3, :3].T + T_obj[:3, 3]
        base.update(
            target=models[target].spec.object_id, target_index=int(target), T_world_object=T_obj.reshape(-1).tolist(),
            T_world_camera=obs.T_world_camera.reshape(-1).tolist(), camera=obs.camera.as_dict(),
            T_target=obs.T_target.reshape(-1).tolist(), observed_points=int(len(obs.points_world)), target_points=int(obs.mask.sum()),
        )
        records = []
        for name in method_names:
            record = {**base, "method": name, "status": "ok"}
            proposal = self.methods[name].propose(client, obs, gripper, np.random.default_rng([config.seed, index, len(name)]))
            record["proposed"] = len(proposal)
            record["latency_ms"] = proposal.latency_ms
            record["rejected"] = proposal.rejected
            if len(proposal):
                dist, _ = cKDTree(proposal.contacts).query(label_contacts, k=1)
                record["coverage"] = float(np.mean(dist < 0.01))
            else:
                record["coverage"] = 0.0
            top = proposal.head(config.trial.grasps_per_trial)
            flagged = approach_flags(client, obs, gripper, top, config.trial.pre_grasp)
            outcomes = []
            for i in range(len(top)):
                o = world.execute(target, top.T_world_base[i], float(top.openings[i]), obs.T_target,
                                  rng=np.random.default_rng([config.seed, index, i])).as_dict()
                o["width"], o["depth"] = float(top.widths[i]), float(top.depths[i])
                o["approach_flagged"] = bool(flagged[i])
                outcomes.append(o)
            record["grasps"] = outcomes
            record["failure"] = "no_grasp" if not outcomes else ""
            records.append(record)
        return records


_worker: Worker | None = None


def _init(server: str, config: BenchmarkConfig, cache: str, version: str, specs: list[ObjectSpec] | None) -> None:
    global _worker
    import torch

    torch.set_num_threads(1)  # the workers share the cores with each other and the server
    _worker = Worker(server, config, pathlib.Path(cache), version, specs)


def _run_task(task: tuple[int, str, list[str]]) -> list[dict]:
    return _worker.run_cell(task)


def read_records(path: pathlib.Path) -> list[dict]:
    """The records of a trials.jsonl; a torn line (an interrupted write) is skipped with a warning."""
    return read_jsonl(path)


def _schedule(records: list[dict], config: BenchmarkConfig, methods: list[str]) -> list[tuple[int, str, list[str]]]:
    """Tasks still to run: per gripper, every method on indices 0, 1, ... until `trials` of them have
    a usable scene (indices whose scene is not known yet count as usable until they are run)."""
    done = {(r["trial"], r["gripper"], r["method"]) for r in records if r["status"] != "error"}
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


def _write_versions(out: pathlib.Path, prov: dict) -> None:
    path = out / "versions.json"
    versions = json.loads(path.read_text()) if path.exists() else {}
    versions[prov["id"]] = prov
    write_text_atomic(path, json.dumps(versions, indent=2))


def run(server: str, out: pathlib.Path, config: BenchmarkConfig, progress: bool = True, command: str = "") -> list[dict]:
    """Run (or resume) the benchmark against `server` until every cell has `config.trials` valid
    trials (or `max_indices` scene indices were tried); returns every record. Each call appends
    its command, version id, start time and duration to runs.jsonl."""
    import time

    from tqdm import tqdm

    started, t0 = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), time.perf_counter()

    out.mkdir(parents=True, exist_ok=True)
    path = out / "trials.jsonl"
    records = read_records(path)
    written: list[dict] = []
    with GraspPlannerClient(server, timeout=60) as client:
        client.wait_until_ready(120)
        info = client.server_info()
    methods_by_name = registry(out / "cache")
    unknown = [m for m in config.methods if m not in methods_by_name]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {list(methods_by_name)}")
    availability = {m: methods_by_name[m].unavailable(info) for m in config.methods}
    availability["_checker"] = next((c.name for c in info.collision_checkers if c.is_default), "")
    prov = provenance(info, config)
    _write_versions(out, prov)
    specs = None
    if config.objects:  # prepare (decompose, cache) the meshes once; the workers get the specs
        from gacgn.data.user_meshes import folder_objects

        specs, skipped = folder_objects([pathlib.Path(d) for d in config.objects], config.object_scale, out / "cache")
        write_text_atomic(out / "skipped_objects.json", json.dumps(skipped, indent=2))
    methods = [m for m in config.methods if not availability.get(m)]
    workers = config.workers or os.cpu_count() or 1
    end_torn_line(path)
    initargs = (server, config, str(out.resolve() / "cache"), prov["id"], specs)
    if config.ray_address:
        from gacgn.core.ray_workers import RayWorkers

        runner = RayWorkers(config.ray_address, workers, _init, initargs)
    else:  # spawn, not fork: a forked child inherits the parent's gRPC threads and can hang in them.
        runner = mp.get_context("spawn").Pool(workers, initializer=_init, initargs=initargs)
    with runner as pool:
        # Rounds: a failed scene found in one round is replaced by a further index in the next.
        records = [r for r in records if r["status"] != "error"]
        while tasks := _schedule(records, config, methods):
            finished = 0
            for new in tqdm(pool.imap_unordered(_run_task, tasks), total=len(tasks), desc="trials", disable=not progress):
                append_jsonl(path, new)
                written += new
                kept = [r for r in new if r["status"] != "error"]
                records += kept
                finished += len(kept)
            if not finished:  # every task of the round failed: a rerun retries them
                break
    (out / "availability.json").write_text(json.dumps(availability, indent=2))
    entry = {"command": command, "version": prov["id"], "started": started, "seconds": round(time.perf_counter() - t0, 1),
             "workers": workers, "new_records": len(written)}
    with (out / "runs.jsonl").open("a") as f:
        f.write(json.dumps(entry) + "\n")
    return read_records(path)


def watch_trial(server: str, out: pathlib.Path, config: BenchmarkConfig, index: int, gripper: str, method: str,
                gif: pathlib.Path | None = None, gui: bool = False, speed: float = 1.0) -> dict:
    """Run trial `index` for one gripper and method in this process, in the PyBullet GUI and/or recorded
    as a GIF of every executed grasp (gacgn_sim_eval.recording); returns its record."""
    from gacgn_sim_eval.recording import GifRecorder, RealTime, add_hook

    worker = Worker(server, config, out / "cache")
    worker.connect(gui=gui)
    client_id = worker.sim.client
    recorder = GifRecorder(client_id) if gif is not None else None
    if recorder is not None:
        add_hook(client_id, recorder)
    if gui:
        add_hook(client_id, RealTime(speed))
    try:
        (record,) = worker.run_cell((index, gripper, [method]))
        if recorder is not None and recorder.frames:
            record["gif"] = str(recorder.save(gif))
            record["gif_frames"] = len(recorder.frames)
        elif recorder is not None:
            record["gif"] = ""  # nothing moved: no grasp was feasible, or the trial failed before it
        return record
    finally:
        worker.close()
