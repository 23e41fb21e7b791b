"""Dataset generation, storage and loading.

Layout of a dataset folder:
  manifest.json              version, configuration, seeds, software versions, counts, timings
  objects.json               the objects of the pool: id, category, source, split, mass, status (ok, rejected with
                             the reason, or unused: no scene drew it, so it was never labelled)
  objects/<id>.json          that object's record, written once it is labelled or rejected
  objects/<id>.npz           the object's grasp labels (gacgn.data.labels.GraspLabels), with their hold
                             probabilities from the shake test when DatasetConfig.physics.samples > 0
  objects/<id>_physics.json  the shake test's outcomes of that object (gacgn.data.physics.LabelPhysics)
  objects/<id>.obj           its collision pieces for PyBullet (cache)
  samples/<split>/sNNNNN_vVV.npz   one rendered view with its labels (see Sample)
  scenes/sNNNNN.json         a finished scene: its status and views (lets a rerun resume)
  failures.jsonl             every skipped object, scene or view with its reason
  failures_meshes.json       with --objects: each unusable mesh file and why
  mesh_cache/                with --objects: the prepared meshes and their CoACD pieces

Objects are labelled lazily: a scene labels the objects it draws when it first needs them, so a small run labels
only the objects its scenes use (`--scenes 1` labels a handful, not the library). Every file is written to a
temporary name and renamed, so an interrupted run leaves only whole files, and a rerun with the same arguments
continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import pathlib
import platform
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from filelock import FileLock

from gacgn.core.files import atomic_path, is_temporary, remove_stale_temporaries, write_text_atomic
from gacgn.data.labels import GraspLabels, LabelConfig, generate_labels
from gacgn.data.objects import SPLITS, BrokenMesh, ObjectModel, ObjectSpec, build_with_mass, library, split_of
from gacgn.data.physics import LabelPhysics, PhysicsConfig, check_labels, summarise, with_physics
from gacgn.data.samples import Sample, save_sample
from gacgn.data.scene_labels import SceneLabelConfig, assign_point_labels, occupancy_queries, scene_grasp_labels
from gacgn.data.scenes import CameraConfig, SceneConfig, Simulator, UnstableScene, render, sample_camera
from gacgn.data.user_meshes import build_object, folder_objects

VERSION = "gacgn-data-1"
PHYSICS_SAMPLES = 100
"""Labels executed per object by default: ~0.15 s each on one core, so ~15 s an object and about an hour for the
496 objects on 2 cores (ACRONYM executed every grasp; the rest of ours get their object's hold share in their
pad-quality bin)."""
SCENE_SPLIT_FRACTIONS = (0.8, 0.1, 0.1)


@dataclass(frozen=True)
class DatasetConfig:
    """What `gacgn-data generate` makes."""

    scenes: int = 200
    views: int = 10
    seed: int = 0
    num_points: int = 20_000
    """Points kept per view (uniformly subsampled from the rendered ones)."""
    workspace_half_size: float = 0.3
    """Points farther than this from the table centre (in x or y, world frame) are cropped before
    subsampling, so the point budget goes to the clutter rather than the empty table."""
    random_objects: int = 150
    """pybullet_data random_urdfs joining the procedural and named objects."""
    object_limit: int = 0
    """Use only this many objects of the pool (0: all), drawn evenly from each split; for quick runs."""
    scene_attempts: int = 4
    """Draws of objects for a scene before it is skipped as unstable."""
    objects: tuple[str, ...] = ()
    """Folders of the user's .obj / .stl / .ply meshes (gacgn.data.user_meshes) joining the pool; each mesh
    goes to the split of its object id, as the library's objects do."""
    object_scale: float = 1.0
    """Metres per mesh unit of the `objects` meshes."""
    library_objects: bool = True
    """Draw from the library (procedural, named, random_urdfs) too; False: the `objects` meshes alone."""
    labels: LabelConfig = field(default_factory=LabelConfig)
    physics: PhysicsConfig = field(default_factory=lambda: PhysicsConfig(samples=PHYSICS_SAMPLES))
    """The shake test per object (gacgn.data.physics): its failed pairs dropped, every label's hold probability
    the quality the network learns; samples 0 leaves the labels unchecked (their pad quality is learned)."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    scene_labels: SceneLabelConfig = field(default_factory=SceneLabelConfig)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def scene_split(index: int, total: int) -> str:
    """Scenes 0..80 % are train, then val, then test."""
    edges = np.cumsum(SCENE_SPLIT_FRACTIONS) * total
    return SPLITS[int(np.searchsorted(edges, index, side="right"))]


def mesh_cache(root: pathlib.Path) -> pathlib.Path:
    """Where a dataset keeps the prepared user meshes and their convex pieces."""
    return root / "mesh_cache"


def object_pool(config: DatasetConfig, root: pathlib.Path | None = None) -> list[ObjectSpec]:
    """The objects this dataset draws from: every procedural and named object plus some random_urdfs,
    and the usable meshes of `config.objects` (prepared into `mesh_cache(root)`; the skipped ones are
    logged to root/failures_meshes.json). Raises ValueError when the pool would be empty."""
    rng = np.random.default_rng(config.seed)
    pool: list[ObjectSpec] = []
    if config.library_objects:
        specs = library(seed=0)
        fixed = [s for s in specs if s.source != "random"]
        randoms = [s for s in specs if s.source == "random"]
        pick = rng.choice(len(randoms), min(config.random_objects, len(randoms)), replace=False)
        pool = fixed + [randoms[i] for i in sorted(pick)]
    if config.objects:
        if root is None:
            raise ValueError("object_pool: a dataset folder is needed to prepare the objects meshes")
        found, skipped = folder_objects([pathlib.Path(d) for d in config.objects], config.object_scale, mesh_cache(root))
        _atomic_json(root / "failures_meshes.json", skipped)
        pool += [dataclasses.replace(s, split=split_of(s.object_id)) for s in found]
    if not pool:
        raise ValueError(f"objects: no usable mesh in {list(config.objects)} (see failures_meshes.json) and the library is off")
    if config.object_limit:
        per_split = {s: [o for o in pool if o.split == s] for s in SPLITS}
        share = max(1, config.object_limit // len(SPLITS))
        pool = [o for s in SPLITS for o in (per_split[s][i] for i in sorted(rng.permutation(len(per_split[s]))[:share]))]
    return pool


# --------------------------------------------------------------------------- storage


def _atomic_savez(path: pathlib.Path, **arrays) -> None:
    with atomic_path(path, ".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def _atomic_json(path: pathlib.Path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=2))


# --------------------------------------------------------------------------- workers

_worker: dict = {}


def _init_worker(root: str, config: DatasetConfig) -> None:
    _worker.clear()
    _worker.update(root=pathlib.Path(root), config=config, models={}, sim=None)


def _model(spec: ObjectSpec) -> ObjectModel:
    models = _worker["models"]
    if spec.object_id not in models:
        if len(models) > 300:
            models.clear()
        if spec.source == "mesh":
            models[spec.object_id] = build_object(spec, mesh_cache(_worker["root"]))
        else:
            models[spec.object_id] = build_with_mass(spec)
    return models[spec.object_id]


def object_task(spec: ObjectSpec) -> dict:
    """The object's status record, its grasp labels made first where they are not on disk: built, labelled,
    shake-tested and written (objects/<id>.npz, <id>_physics.json), or rejected with the reason. The record is
    kept as objects/<id>.json, so each object is labelled (or rejected) once; scene workers that want the same
    object at the same time take its lock, and one labels it while the others wait."""
    root = _worker["root"]
    record_path = root / "objects" / f"{spec.object_id}.json"
    if record_path.exists():
        return json.loads(record_path.read_text())
    with FileLock(str(root / "objects" / f".{spec.object_id}.lock")):
        if record_path.exists():
            return json.loads(record_path.read_text())
        record = _label_object(spec)
        _atomic_json(record_path, record)
    return record


def _label_object(spec: ObjectSpec) -> dict:
    """Build one object and write its grasp labels (where not yet written); returns its status record."""
    root, config = _worker["root"], _worker["config"]
    path = root / "objects" / f"{spec.object_id}.npz"
    record = {"object_id": spec.object_id, "category": spec.category, "source": spec.source, "split": spec.split}
    try:
        model = _model(spec)
    except BrokenMesh as e:
        return {**record, "status": "rejected", "reason": str(e)}
    record["mass"] = model.spec.mass
    record["extents"] = [round(float(x), 4) for x in model.extents]
    physics_path = root / "objects" / f"{spec.object_id}_physics.json"
    if not path.exists():
        seed = int.from_bytes(spec.object_id.encode()[-6:].rjust(6, b"\0"), "little") ^ config.seed
        labels = generate_labels(model.mesh, config.labels, seed=seed)
        if len(labels) == 0:
            return {**record, "status": "rejected", "reason": f"{spec.object_id}: no antipodal pair found"}
        if config.physics.samples > 0:
            result = check_labels(model, labels, root / "objects", config.physics, seed=seed)
            labels = with_physics(labels, result, config.physics)
            _atomic_json(physics_path, result.as_record())
            if len(labels) == 0:
                return {**record, "status": "rejected", "reason": f"{spec.object_id}: every executed label failed the shake test"}
        with atomic_path(path, ".npz") as tmp:
            labels.save(tmp)  # last: the npz marks the labels done
    with np.load(path) as z:
        record["pairs"] = int(len(z["p1"]))
    if physics_path.exists():
        result = LabelPhysics.from_record(json.loads(physics_path.read_text()))
        executed = ~result.blocked
        record["physics"] = {"executed": int(executed.sum()), "held": int(result.held[executed].sum()), "blocked": int(result.blocked.sum())}
    return {**record, "status": "ok"}


def object_status(root: pathlib.Path, spec: ObjectSpec) -> dict:
    """The object's record as object_task left it, or status "unused" where no scene drew it."""
    path = root / "objects" / f"{spec.object_id}.json"
    if path.exists():
        return json.loads(path.read_text())
    return {"object_id": spec.object_id, "category": spec.category, "source": spec.source, "split": spec.split, "status": "unused"}


def physics_summary(root: pathlib.Path, objects: list[dict], config: PhysicsConfig) -> dict | None:
    """The shake test over the dataset's usable objects: hold shares overall, per category, per split and per
    pad-quality bin (gacgn.data.physics.summarise, without the per-object rows); None when it did not run."""
    results, categories, splits = {}, {}, {}
    for o in objects:
        path = root / "objects" / f"{o['object_id']}_physics.json"
        if o["status"] == "ok" and path.exists():
            results[o["object_id"]] = LabelPhysics.from_record(json.loads(path.read_text()))
            categories[o["object_id"]], splits[o["object_id"]] = o["category"], o["split"]
    if not results:
        return None
    summary = summarise(results, categories, config)
    summary.pop("objects")
    summary["splits"] = {s: summarise({k: r for k, r in results.items() if splits[k] == s}, categories, config)["overall"]
                         for s in SPLITS if s in splits.values()}
    return summary


def draw_objects(rng: np.random.Generator, pool: list[ObjectSpec], config: DatasetConfig) -> list[ObjectSpec]:
    """The objects of one draw for a scene: between the scene config's min_objects and max_objects of `pool`, without
    repeats (as many as there are, where fewer)."""
    n = int(rng.integers(config.scene.min_objects, config.scene.max_objects + 1))
    return [pool[i] for i in rng.choice(len(pool), min(n, len(pool)), replace=False)]


def first_draws(config: DatasetConfig, tasks: list[tuple[int, list[ObjectSpec]]]) -> list[ObjectSpec]:
    """The objects the scenes' first draws take (scene_task draws the same from the same seed), each once: labelled
    side by side before the scenes start, so that a few scenes do not wait on one worker labelling their objects
    one after the other."""
    wanted: dict[str, ObjectSpec] = {}
    for index, pool in tasks:
        if pool:
            for spec in draw_objects(np.random.default_rng([config.seed, index]), pool, config):
                wanted.setdefault(spec.object_id, spec)
    return list(wanted.values())


def scene_task(args: tuple[int, list[ObjectSpec]]) -> dict:
    """Settle, render and label one scene with all its views; returns its record (also written to scenes/).
    args: the scene's index and the objects of its split it may draw (labelled here where they are not yet)."""
    index, pool = args
    root, config = _worker["root"], _worker["config"]
    record_path = root / "scenes" / f"s{index:05d}.json"
    if record_path.exists():
        return json.loads(record_path.read_text())
    split = scene_split(index, config.scenes)
    if _worker["sim"] is None:
        _worker["sim"] = Simulator(root / "objects", config.scene)
    rng = np.random.default_rng([config.seed, index])
    record: dict = {"scene": index, "split": split, "views": [], "failures": []}
    t0 = time.perf_counter()
    settled = None
    pool = list(pool)
    attempt = 0
    while attempt < config.scene_attempts and pool:
        chosen = draw_objects(rng, pool, config)
        # Labels are made when a scene first needs them; an object that cannot be labelled leaves the pool and
        # the draw is made again (it costs no attempt: only an unstable pile does).
        unusable = {r["object_id"] for r in map(object_task, chosen) if r["status"] != "ok"}
        if unusable:
            pool = [s for s in pool if s.object_id not in unusable]
            continue
        models = [_model(s) for s in chosen]
        try:
            settled = _worker["sim"].settle(models, rng)
            break
        except UnstableScene as e:
            record["failures"].append(f"scene {index} attempt {attempt}: unstable: {e}")
            attempt += 1
    if settled is None:
        record["status"] = "unstable" if pool else "empty"
        if not pool:
            record["failures"].append(f"scene {index}: empty scene: no usable {split} object")
        _atomic_json(record_path, record)
        return record
    object_labels = [GraspLabels.load(root / "objects" / f"{m.spec.object_id}.npz") for m in settled.models]
    labels = scene_grasp_labels(settled, object_labels, config.scene_labels, rng)
    meshes = settled.posed_meshes()
    out_dir = root / "samples" / split
    for view in range(config.views):
        path = out_dir / f"s{index:05d}_v{view:02d}.npz"
        sample, reason = _render_view(settled, meshes, labels, config, rng)
        if sample is None:
            record["failures"].append(f"scene {index} view {view}: {reason}")
            continue
        save_sample(path, sample)
        record["views"].append(
            {"view": view, "points": int(len(sample.points)), "labelled_points": int(len(sample.grasp_index))}
        )
    record["objects"] = [m.spec.object_id for m in settled.models]
    record["label_contacts"] = int(len(labels.contacts))
    record["status"] = "ok" if record["views"] else "no_views"
    record["seconds"] = round(time.perf_counter() - t0, 2)
    _atomic_json(record_path, record)
    return record


def _render_view(settled, meshes, labels, config: DatasetConfig, rng) -> tuple[Sample | None, str]:
    sl = config.scene_labels
    for _ in range(3):
        T_world_camera = sample_camera(config.camera, rng)
        view = render(meshes, T_world_camera, config.camera, rng)
        counts = np.bincount(view.labels, minlength=len(meshes) + 1)[1:]
        visible = counts >= sl.min_visible_points
        if visible.any():
            break
    else:
        return None, "the camera sees no object (3 tries)"
    world = view.points_camera.astype(np.float64) @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
    keep = np.flatnonzero(np.all(np.abs(world[:, :2]) <= config.workspace_half_size, axis=1))
    if len(keep) > config.num_points:
        keep = np.sort(rng.choice(keep, config.num_points, replace=False))
    points = view.points_camera[keep]
    seg = view.labels[keep]
    points_world = points.astype(np.float64) @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
    T_camera_world = np.linalg.inv(T_world_camera)
    grasp = assign_point_labels(points_world, seg, labels, T_camera_world, sl.point_radius)
    occ_world, occ = occupancy_queries(settled, visible, sl, rng)
    occ_camera = occ_world @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
    sample = Sample(
        points=points,
        segmentation=seg,
        T_world_camera=T_world_camera,
        intrinsics=config.camera.intrinsics(),
        object_ids=np.array([m.spec.object_id for m in settled.models]),
        object_poses=settled.poses,
        visible=visible,
        grasp_index=grasp.point_index,
        grasp_baselines=grasp.baselines,
        grasp_widths=grasp.widths,
        grasp_depths=grasp.depths,
        occupancy_points=occ_camera.astype(np.float32),
        occupancy=occ,
        grasp_quality=grasp.quality.astype(np.float32),
    )
    return sample, ""


# --------------------------------------------------------------------------- the pipeline


def generate(root: str | pathlib.Path, config: DatasetConfig, workers: int | None = None, progress: bool = True,
             ray_address: str = "") -> dict:
    """Generate (or resume) a dataset in `root`; returns the manifest it writes. workers: processes (default: the
    cores), or Ray actors with ray_address ("local", "auto" or a cluster's address: gacgn.core.ray_workers; the
    same dataset either way)."""
    from tqdm import tqdm

    root = pathlib.Path(root)
    for sub in ("objects", "scenes", *(f"samples/{s}" for s in SPLITS)):
        (root / sub).mkdir(parents=True, exist_ok=True)
    manifest_path = root / "manifest.json"
    if manifest_path.exists():
        previous = json.loads(manifest_path.read_text())
        if previous.get("config") != json.loads(json.dumps(config.as_dict())):
            raise ValueError(f"{root} holds a dataset made with another configuration; use a new folder")
    remove_stale_temporaries(root)  # half-written files of a killed run: never read, never counted
    _atomic_json(manifest_path, {"version": VERSION, "config": config.as_dict(), "status": "in progress"})
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    pool_specs = object_pool(config, root)
    if ray_address:
        from gacgn.core.ray_workers import RayWorkers

        runner = RayWorkers(ray_address, workers, _init_worker, (str(root.resolve()), config))
    else:
        runner = mp.get_context("fork").Pool(workers, initializer=_init_worker, initargs=(str(root), config))
    with runner as pool:
        # Only the objects the scenes draw are labelled: those of their first draws side by side first, any
        # redrawn ones by the scene that needs them (object_task).
        by_split = {s: [spec for spec in pool_specs if spec.split == s] for s in SPLITS}
        tasks = [(i, by_split[scene_split(i, config.scenes)]) for i in range(config.scenes)]
        needed = first_draws(config, tasks)
        list(tqdm(pool.imap_unordered(object_task, needed), total=len(needed), desc="object labels", disable=not progress))
        t_objects = time.perf_counter() - t0  # the first draws' objects; redrawn ones are labelled within the scenes
        scenes = list(tqdm(pool.imap_unordered(scene_task, tasks), total=len(tasks), desc="scenes", disable=not progress))
    objects = [object_status(root, spec) for spec in pool_specs]
    _atomic_json(root / "objects.json", objects)
    scenes.sort(key=lambda r: r["scene"])
    failures = [f for r in scenes for f in r.get("failures", [])] + [o["reason"] for o in objects if o["status"] == "rejected"]
    (root / "failures.jsonl").write_text("".join(json.dumps({"reason": f}) + "\n" for f in failures))
    samples = {s: sum(len(r["views"]) for r in scenes if r["split"] == s) for s in SPLITS}
    manifest = {
        "version": VERSION,
        "status": "complete",
        "config": config.as_dict(),
        "software": _versions(),
        "objects": {
            "total": len(objects),
            "ok": sum(o["status"] == "ok" for o in objects),
            "rejected": sum(o["status"] == "rejected" for o in objects),
            "unused": sum(o["status"] == "unused" for o in objects),
            "per_split": dict(Counter(o["split"] for o in objects if o["status"] == "ok")),
            "categories": dict(Counter(o["category"] for o in objects if o["status"] == "ok")),
        },
        "scenes": dict(Counter(r["status"] for r in scenes)),
        "samples": samples,
        "unstable_attempts": sum(": unstable: " in f for r in scenes for f in r.get("failures", [])),
        "skipped_views": sum(" view " in f for r in scenes for f in r.get("failures", [])),
        "labelled_points": sum(v["labelled_points"] for r in scenes for v in r["views"]),
        "physics": physics_summary(root, objects, config.physics),
        "seconds": {"objects": round(t_objects, 1), "total": round(time.perf_counter() - t0, 1)},
        "bytes": sum(p.stat().st_size for p in root.rglob("*.npz") if not is_temporary(p)),
    }
    _atomic_json(manifest_path, manifest)
    return manifest


def _versions() -> dict:
    import pybullet
    import scipy
    import trimesh

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "trimesh": trimesh.__version__,
        "pybullet": str(pybullet.getAPIVersion()),
    }
