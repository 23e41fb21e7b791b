"""Objects from the user's own meshes: folders of .obj / .stl / .ply files, as the library's objects are built.

Each mesh is loaded with trimesh, scaled by `scale` (metres per mesh unit), centred on its bounding
box and repaired (merged vertices, consistent normals, filled holes); the result is its watertight
label mesh (labels, rendering, occupancy). Its collision shape is a set of convex pieces from CoACD
(approximate convex decomposition), cached by the sha256 of the scaled mesh, so a mesh is decomposed
once however many runs or workers use it. A mesh that cannot be used (unreadable, empty, not
watertight after repair, outside the size range) is skipped with its reason.

Object ids are `mesh_<file stem>` (with 8 hex digits of the mesh hash when two files share a stem);
every such object is held out (split "test"): no model was trained on it.
"""

from __future__ import annotations

import hashlib
import pathlib
from dataclasses import dataclass

import numpy as np
import trimesh

from gacgn.core.files import atomic_path
from gacgn.data.objects import ObjectModel, ObjectSpec, object_mass

MESH_SUFFIXES = (".obj", ".stl", ".ply")


@dataclass(frozen=True)
class DecompositionConfig:
    """CoACD's settings (its defaults, but for a bounded number of pieces and search, for household-sized meshes)."""

    threshold: float = 0.08
    """Concavity allowed per piece (CoACD's unit: a fraction of the mesh's size)."""
    max_convex_hull: int = 12
    preprocess_resolution: int = 40
    resolution: int = 1000
    mcts_iterations: int = 60
    mcts_max_depth: int = 2
    min_extent: float = 0.01
    """Metres: smaller meshes are skipped (no gripper could hold them)."""
    max_extent: float = 0.5
    """Metres: larger meshes are skipped (they would not fit the table's scenes)."""


def _prepared(path: pathlib.Path, scale: float, cfg: DecompositionConfig) -> trimesh.Trimesh:
    """The mesh of `path` in metres, centred and repaired; raises ValueError with the reason it cannot be used."""
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # noqa: BLE001 - any reader error means the file cannot be used
        raise ValueError(f"cannot be read: {type(e).__name__}: {e}") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError("holds no triangles")
    if not np.isfinite(loaded.vertices).all():
        raise ValueError("has NaN or inf vertices")
    mesh = trimesh.Trimesh(loaded.vertices * scale, loaded.faces, process=True)
    mesh.apply_translation(-0.5 * (mesh.bounds[0] + mesh.bounds[1]))
    size = float(mesh.extents.max())
    if not cfg.min_extent <= size <= cfg.max_extent:
        raise ValueError(f"largest extent {size:.4g} m is outside [{cfg.min_extent}, {cfg.max_extent}] m (check --object-scale)")
    if not mesh.is_watertight:
        mesh.merge_vertices()
        trimesh.repair.fix_normals(mesh)
        trimesh.repair.fill_holes(mesh)
    if not mesh.is_watertight:
        raise ValueError("not watertight after repair (holes that trimesh cannot fill)")
    if mesh.volume <= 0:
        trimesh.repair.fix_inversion(mesh)
    if mesh.volume <= 1e-9:
        raise ValueError(f"encloses no volume ({mesh.volume:.3g} m^3)")
    return mesh


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """sha256 (hex) of a mesh's vertices (float64) and faces (int64)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def convex_pieces(mesh: trimesh.Trimesh, cache: pathlib.Path, cfg: DecompositionConfig = DecompositionConfig()) -> list[trimesh.Trimesh]:
    """CoACD's convex pieces of `mesh` (metres, its frame), cached in `cache` by the mesh hash."""
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{mesh_hash(mesh)}.npz"
    if path.exists():
        with np.load(path) as data:
            return [trimesh.Trimesh(data[f"v{k}"], data[f"f{k}"]) for k in range(int(data["count"]))]
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)),
        threshold=cfg.threshold, max_convex_hull=cfg.max_convex_hull, preprocess_resolution=cfg.preprocess_resolution,
        resolution=cfg.resolution, mcts_iterations=cfg.mcts_iterations, mcts_max_depth=cfg.mcts_max_depth,
    )
    pieces = [trimesh.Trimesh(np.asarray(v), np.asarray(f)).convex_hull for v, f in parts]
    pieces = [p for p in pieces if p.volume > 1e-10] or [mesh.convex_hull]
    arrays = {"count": np.array(len(pieces))}
    for k, piece in enumerate(pieces):
        arrays[f"v{k}"], arrays[f"f{k}"] = piece.vertices, piece.faces
    with atomic_path(path, ".npz") as tmp:
        np.savez(tmp, **arrays)
    return pieces


def folder_objects(folders: list[pathlib.Path], scale: float, cache: pathlib.Path,
                   cfg: DecompositionConfig = DecompositionConfig()) -> tuple[list[ObjectSpec], dict[str, str]]:
    """The usable meshes of `folders` (sorted by path) as ObjectSpecs, and {path: reason} for the skipped ones.

    Decomposes each usable mesh once (convex_pieces) and stores its prepared mesh in `cache`, so that
    build_object is cheap in every worker."""
    if scale <= 0 or not np.isfinite(scale):
        raise ValueError(f"object scale must be a positive number of metres per unit, got {scale}")
    files = sorted(f for d in folders for f in pathlib.Path(d).rglob("*") if f.is_file() and f.suffix.lower() in MESH_SUFFIXES)
    specs: list[ObjectSpec] = []
    skipped: dict[str, str] = {}
    stems: dict[str, int] = {}
    for f in files:
        stems[f.stem] = stems.get(f.stem, 0) + 1
    for f in files:
        try:
            mesh = _prepared(f, scale, cfg)
        except ValueError as e:
            skipped[str(f)] = str(e)
            continue
        digest = mesh_hash(mesh)
        stored = cache / "meshes" / f"{digest}.npz"
        stored.parent.mkdir(parents=True, exist_ok=True)
        if not stored.exists():
            with atomic_path(stored, ".npz") as tmp:
                np.savez(tmp, vertices=mesh.vertices, faces=mesh.faces)
        convex_pieces(mesh, cache / "pieces", cfg)
        object_id = f"mesh_{f.stem}" if stems[f.stem] == 1 else f"mesh_{f.stem}_{digest[:8]}"
        specs.append(ObjectSpec(object_id, "mesh", "mesh", {"path": str(f), "scale": scale, "hash": digest},
                                object_mass("mesh", float(mesh.volume)), "test"))
    return specs, skipped


def build_object(spec: ObjectSpec, cache: pathlib.Path, cfg: DecompositionConfig = DecompositionConfig()) -> ObjectModel:
    """The ObjectModel of a folder_objects spec: the prepared label mesh and its cached convex pieces."""
    stored = cache / "meshes" / f"{spec.params['hash']}.npz"
    if stored.exists():
        with np.load(stored) as data:
            mesh = trimesh.Trimesh(data["vertices"], data["faces"], process=False)
    else:
        mesh = _prepared(pathlib.Path(spec.params["path"]), float(spec.params["scale"]), cfg)
    return ObjectModel(spec, tuple(convex_pieces(mesh, cache / "pieces", cfg)), mesh)
