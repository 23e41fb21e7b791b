"""The object library: meshes that ship offline, as convex pieces plus one watertight label mesh.

Sources:
  - `random`: pybullet_data's 1,000 random_urdfs (procedural objects made of convex pieces);
  - `named`: pybullet_data's household objects (mug, duck, teddy, lego, jenga, ...), from their
    convex decompositions where they ship one;
  - `proc`: household shapes generated here (boxes incl. thin and cereal-box proportions, cans,
    bottles, bowls, mugs with handles, tori, L- and T-shapes; and household details: jars with
    overhanging lids, thin-walled tumblers and trays, saucepans with a long side handle, pitchers,
    flat packs lying flat, utensils of a handle and a head), built from convex pieces.

Every object is a list of convex pieces in its own frame (metres, origin at the centre of its
bounding box, z up as it stands), which is its collision shape in PyBullet (one convex hull per
piece), and the manifold union of the pieces, its watertight label mesh for ray casting,
rendering and occupancy. Scales are drawn so graspable widths span about 1-20 cm.

The split into train / val / test is by object id (a hash), so it never changes and test
objects never appear in training data.
"""

from __future__ import annotations

import hashlib
import pathlib
import re
from dataclasses import asdict, dataclass, field

import numpy as np
import pybullet_data
import trimesh

from gacgn.core.files import write_text_atomic

PYBULLET_DATA = pathlib.Path(pybullet_data.getDataPath())
SPLITS = ("train", "val", "test")
SPLIT_FRACTIONS = (0.8, 0.1, 0.1)


class BrokenMesh(ValueError):
    """A mesh that cannot be repaired; the message names the object."""


@dataclass(frozen=True)
class ObjectSpec:
    """How to build one object. Lengths in metres, mass in kg."""

    object_id: str
    category: str
    source: str
    """"random", "named" or "proc"."""
    params: dict = field(default_factory=dict)
    """Shape parameters (proc) or the mesh path and scale (random, named)."""
    mass: float = 0.1
    split: str = "train"

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ObjectModel:
    """A built object: pieces (convex, object frame, m) and their watertight union `mesh`."""

    spec: ObjectSpec
    pieces: tuple[trimesh.Trimesh, ...]
    mesh: trimesh.Trimesh

    @property
    def extents(self) -> np.ndarray:
        """(3,) bounding-box size, m."""
        return self.mesh.extents


def split_of(object_id: str) -> str:
    """The fixed split of an object id."""
    u = int(hashlib.sha1(object_id.encode()).hexdigest()[:8], 16) / 2**32
    edges = np.cumsum(SPLIT_FRACTIONS)
    return SPLITS[int(np.searchsorted(edges, u, side="right"))]


# --------------------------------------------------------------------------- convex pieces


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))


def _ring_segments(
    r_in_bottom: float, r_out_bottom: float, r_in_top: float, r_out_top: float, z0: float, z1: float, n: int = 12
) -> list[trimesh.Trimesh]:
    """A (possibly flaring) tube wall from z0 to z1 as n convex sectors, slightly overlapping."""
    pieces = []
    for k in range(n):
        a0, a1 = 2 * np.pi * (k - 0.05) / n, 2 * np.pi * (k + 1.05) / n
        pts = []
        for a in (a0, a1):
            c, s = np.cos(a), np.sin(a)
            for r, z in ((r_in_bottom, z0), (r_out_bottom, z0), (r_in_top, z1), (r_out_top, z1)):
                pts.append((r * c, r * s, z))
        pieces.append(_hull(pts))
    return pieces


def _disk(radius: float, z0: float, z1: float, sections: int = 32) -> trimesh.Trimesh:
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = np.c_[radius * np.cos(a), radius * np.sin(a)]
    return _hull(np.r_[np.c_[ring, np.full(sections, z0)], np.c_[ring, np.full(sections, z1)]])


def _box(extents, centre=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(centre)
    return mesh


def _arc_tube(R: float, r: float, a0: float, a1: float, n: int, plane: str = "xz", centre=(0.0, 0.0, 0.0)) -> list[trimesh.Trimesh]:
    """A tube of radius r along a circular arc of radius R from angle a0 to a1, as n convex segments."""
    pieces = []
    ring = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    edges = np.linspace(a0, a1, n + 1)
    for k in range(n):
        pts = []
        for a in (edges[k] - 0.02, edges[k + 1] + 0.02):
            centre_line = np.array([R * np.cos(a), R * np.sin(a)])
            radial = np.array([np.cos(a), np.sin(a)])
            for t in ring:
                u = centre_line + r * np.cos(t) * radial
                v = r * np.sin(t)
                pts.append((u[0], v, u[1]) if plane == "xz" else (u[0], u[1], v))
        pieces.append(_hull(np.asarray(pts) + np.asarray(centre)))
    return pieces


def _open_box(x: float, y: float, h: float, t: float) -> list[trimesh.Trimesh]:
    """A tray: a floor and four walls of thickness t, outer size x by y, height h, overlapping at the corners."""
    return [
        _box((x, y, t), (0.0, 0.0, t / 2)),
        _box((x, t, h), (0.0, (y - t) / 2, h / 2)),
        _box((x, t, h), (0.0, -(y - t) / 2, h / 2)),
        _box((t, y, h), ((x - t) / 2, 0.0, h / 2)),
        _box((t, y, h), (-(x - t) / 2, 0.0, h / 2)),
    ]


def proc_pieces(category: str, p: dict) -> list[trimesh.Trimesh]:
    """Convex pieces of a procedural shape (z = 0 at its base)."""
    if category in ("box", "thin_box", "cereal_box", "flat_pack"):
        return [_box((p["x"], p["y"], p["z"]), (0.0, 0.0, p["z"] / 2))]
    if category == "can":
        return [_disk(p["radius"], 0.0, p["height"])]
    if category == "bottle":
        body = p["height"] * 0.7
        shoulder = _hull(
            np.r_[_disk(p["radius"], body - 1e-3, body).vertices, _disk(p["neck_radius"], body + 0.03, body + 0.031).vertices]
        )
        return [_disk(p["radius"], 0.0, body), shoulder, _disk(p["neck_radius"], body + 0.025, p["height"])]
    if category == "bowl":
        r, h, t = p["radius"], p["height"], p["wall"]
        rb = r * 0.55
        return [_disk(rb, 0.0, t)] + _ring_segments(rb - t, rb, r - t, r, 0.0, h)
    if category == "mug":
        r, h, t = p["radius"], p["height"], p["wall"]
        handle = _arc_tube(p["handle_radius"], 0.007, -np.pi / 2, np.pi / 2, 6, "xz", (r - 0.004, 0.0, h / 2))
        return [_disk(r, 0.0, t)] + _ring_segments(r - t, r, r - t, r, 0.0, h) + handle
    if category == "pitcher":
        r, h, t = p["radius"], p["height"], p["wall"]
        handle = _arc_tube(p["handle_radius"], 0.008, -np.pi / 2, np.pi / 2, 8, "xz", (r - 0.004, 0.0, h * 0.55))
        return [_disk(r, 0.0, t)] + _ring_segments(r - t, r, r - t, r, 0.0, h, n=16) + handle
    if category == "jar":
        r, h, lid = p["radius"], p["height"], p["lid_height"]
        return [_disk(r, 0.0, h - lid + 0.001), _disk(r + p["lid_overhang"], h - lid, h)]
    if category == "tumbler":
        rb, rt, h, t = p["radius"], p["radius"] * p["flare"], p["height"], p["wall"]
        return [_disk(rb, 0.0, t)] + _ring_segments(rb - t, rb, rt - t, rt, 0.0, h, n=16)
    if category == "saucepan":
        r, h, t = p["radius"], p["height"], p["wall"]
        length, hw, ht = p["handle_length"], p["handle_width"], p["handle_thickness"]
        handle = _box((length + t, hw, ht), (r - t / 2 + length / 2, 0.0, h - ht / 2 - 0.004))
        return [_disk(r, 0.0, t)] + _ring_segments(r - t, r, r - t, r, 0.0, h, n=16) + [handle]
    if category == "tray":
        return _open_box(p["x"], p["y"], p["height"], p["wall"])
    if category == "utensil":
        length, hw, ht = p["handle_length"], p["handle_width"], p["handle_thickness"]
        hx, hy, hz = p["head_length"], p["head_width"], p["head_thickness"]
        return [_box((length, hw, ht), (length / 2, 0.0, ht / 2)), _box((hx + 0.004, hy, hz), (length + hx / 2 - 0.002, 0.0, hz / 2))]
    if category == "torus":
        return _arc_tube(p["R"], p["r"], 0.0, 2 * np.pi, 14, "xy", (0.0, 0.0, p["r"]))
    if category == "l_shape":
        a, b, t, hgt = p["a"], p["b"], p["t"], p["height"]
        return [_box((a, t, hgt), (a / 2, t / 2, hgt / 2)), _box((t, b, hgt), (t / 2, b / 2, hgt / 2))]
    if category == "t_shape":
        a, b, t, hgt = p["a"], p["b"], p["t"], p["height"]
        return [_box((a, t, hgt), (0.0, b - t / 2, hgt / 2)), _box((t, b, hgt), (0.0, b / 2, hgt / 2))]
    raise ValueError(f"unknown procedural category {category!r}")


def read_obj_pieces(path: pathlib.Path) -> list[np.ndarray]:
    """Vertices (M_i, 3) of each `o` group of an OBJ file (a single group when it has none)."""
    vertices: list[list[float]] = []
    groups: list[set[int]] = [set()]
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("v "):
            vertices.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("o ") and groups[-1]:
            groups.append(set())
        elif line.startswith("f "):
            for token in line.split()[1:]:
                i = int(token.split("/")[0])
                groups[-1].add(i - 1 if i > 0 else len(vertices) + i)
    v = np.asarray(vertices, dtype=np.float64)
    return [v[sorted(g)] for g in groups if g]


def _mesh_pieces(path: pathlib.Path, scale: tuple[float, float, float], object_id: str) -> list[trimesh.Trimesh]:
    pieces = []
    for k, verts in enumerate(read_obj_pieces(path)):
        if not np.isfinite(verts).all():
            raise BrokenMesh(f"{object_id}: piece {k} of {path.name} has NaN or inf vertices")
        if len(verts) < 4:
            continue
        pieces.append(_hull(verts * np.asarray(scale)))
    if not pieces:
        raise BrokenMesh(f"{object_id}: {path.name} has no usable piece")
    return pieces


def build(spec: ObjectSpec) -> ObjectModel:
    """Build an object's pieces and label mesh; raises BrokenMesh naming the object when it cannot."""
    if spec.source == "proc":
        pieces = proc_pieces(spec.category, spec.params)
    else:
        path = PYBULLET_DATA / spec.params["mesh"]
        raw = _mesh_pieces(path, tuple(spec.params.get("mesh_scale", (1.0, 1.0, 1.0))), spec.object_id)
        lo = np.min([p.bounds[0] for p in raw], axis=0)
        hi = np.max([p.bounds[1] for p in raw], axis=0)
        size = float((hi - lo).max())
        if not np.isfinite(size) or size <= 0:
            raise BrokenMesh(f"{spec.object_id}: degenerate extents {hi - lo}")
        factor = spec.params["size"] / size
        pieces = [trimesh.Trimesh(p.vertices * factor, p.faces, process=False) for p in raw]
    # Centre on the bounding box so that poses refer to a sensible origin.
    lo = np.min([p.bounds[0] for p in pieces], axis=0)
    hi = np.max([p.bounds[1] for p in pieces], axis=0)
    centre = 0.5 * (lo + hi)
    pieces = [trimesh.Trimesh(p.vertices - centre, p.faces) for p in pieces]
    pieces = [p for p in pieces if p.volume > 1e-10]
    if not pieces:
        raise BrokenMesh(f"{spec.object_id}: all pieces are degenerate")
    mesh = pieces[0].copy() if len(pieces) == 1 else trimesh.boolean.union(pieces, engine="manifold")
    if not mesh.is_watertight or mesh.volume <= 0:
        mesh.merge_vertices()
        trimesh.repair.fix_normals(mesh)
        trimesh.repair.fill_holes(mesh)
        if not mesh.is_watertight or mesh.volume <= 0:
            raise BrokenMesh(f"{spec.object_id}: label mesh is not watertight after repair")
    return ObjectModel(spec=spec, pieces=tuple(pieces), mesh=mesh)


# --------------------------------------------------------------------------- the library

_RANDOM_URDF_MESH = re.compile(r'<collision>.*?filename="([^"]+)"\s+scale="([^"]+)"', re.S)

# (mesh, target largest extent in m) of pybullet_data's named household objects.
NAMED = {
    "mug": ("objects/mug_col.obj", 0.12),
    "duck": ("duck_vhacd.obj", 0.09),
    "teddy": ("teddy2_VHACD_CHs.obj", 0.16),
    "lego": ("lego/lego_vhacd.obj", 0.06),
    "jenga": ("jenga/jenga.obj", 0.15),
    "domino": ("domino/domino.obj", 0.05),
    "cube_small": ("cube.obj", 0.05),
    "sphere_small": ("sphere_smooth.obj", 0.06),
    "soccerball": ("soccerball.obj", 0.12),
    "bunny": ("bunny.obj", 0.12),
}
_NAMED_SCALE = {"jenga": (0.15, 0.05, 0.03)}

# Procedural categories: (count, parameter sampler). Sizes in metres.
PROC_COUNTS = {
    "box": 60,
    "thin_box": 20,
    "cereal_box": 20,
    "can": 30,
    "bottle": 20,
    "bowl": 20,
    "mug": 25,
    "torus": 15,
    "l_shape": 15,
    "t_shape": 15,
}
# Household details (lids, thin walls, long handles, flat packs), drawn from their own random stream so
# that the objects above keep their shapes and ids.
HOUSEHOLD_COUNTS = {
    "jar": 15,
    "tumbler": 15,
    "saucepan": 12,
    "pitcher": 12,
    "tray": 12,
    "flat_pack": 15,
    "utensil": 15,
}


def _proc_params(category: str, rng: np.random.Generator) -> dict:
    u = rng.uniform
    if category == "box":
        x, y, z = np.exp(u(np.log(0.02), np.log(0.25), 3))
        return {"x": float(x), "y": float(y), "z": float(min(z, 0.2))}
    if category == "thin_box":
        return {"x": float(u(0.06, 0.25)), "y": float(u(0.008, 0.02)), "z": float(u(0.05, 0.2))}
    if category == "cereal_box":
        return {"x": float(u(0.14, 0.25)), "y": float(u(0.05, 0.09)), "z": float(u(0.18, 0.3))}
    if category == "can":
        return {"radius": float(u(0.02, 0.06)), "height": float(u(0.05, 0.2))}
    if category == "bottle":
        return {"radius": float(u(0.025, 0.05)), "neck_radius": float(u(0.011, 0.017)), "height": float(u(0.15, 0.28))}
    if category == "bowl":
        return {"radius": float(u(0.06, 0.12)), "height": float(u(0.04, 0.08)), "wall": 0.006}
    if category == "mug":
        return {"radius": float(u(0.035, 0.055)), "height": float(u(0.08, 0.12)), "wall": 0.005, "handle_radius": float(u(0.025, 0.035))}
    if category == "torus":
        return {"R": float(u(0.035, 0.09)), "r": float(u(0.008, 0.022))}
    if category in ("l_shape", "t_shape"):
        return {"a": float(u(0.08, 0.2)), "b": float(u(0.06, 0.18)), "t": float(u(0.02, 0.05)), "height": float(u(0.02, 0.08))}
    if category == "jar":
        return {"radius": float(u(0.025, 0.055)), "height": float(u(0.06, 0.16)), "lid_height": float(u(0.012, 0.025)),
                "lid_overhang": float(u(0.002, 0.006))}
    if category == "tumbler":
        return {"radius": float(u(0.026, 0.036)), "flare": float(u(1.05, 1.3)), "height": float(u(0.08, 0.14)), "wall": 0.003}
    if category == "saucepan":
        return {"radius": float(u(0.06, 0.095)), "height": float(u(0.05, 0.1)), "wall": 0.004, "handle_length": float(u(0.08, 0.15)),
                "handle_width": float(u(0.018, 0.028)), "handle_thickness": float(u(0.01, 0.016))}
    if category == "pitcher":
        return {"radius": float(u(0.04, 0.06)), "height": float(u(0.14, 0.22)), "wall": 0.004, "handle_radius": float(u(0.035, 0.045))}
    if category == "tray":
        return {"x": float(u(0.1, 0.22)), "y": float(u(0.08, 0.18)), "height": float(u(0.02, 0.045)), "wall": float(u(0.003, 0.005))}
    if category == "flat_pack":
        return {"x": float(u(0.08, 0.22)), "y": float(u(0.05, 0.15)), "z": float(u(0.012, 0.04))}
    if category == "utensil":
        return {"handle_length": float(u(0.09, 0.18)), "handle_width": float(u(0.012, 0.022)), "handle_thickness": float(u(0.008, 0.014)),
                "head_length": float(u(0.03, 0.07)), "head_width": float(u(0.03, 0.06)), "head_thickness": float(u(0.012, 0.03))}
    raise ValueError(category)


_DENSITY = {"box": 300.0, "thin_box": 500.0, "cereal_box": 150.0, "can": 700.0, "bottle": 400.0, "jar": 700.0,
            "flat_pack": 400.0, "utensil": 700.0, "saucepan": 2500.0, "tray": 1200.0, "tumbler": 1500.0, "pitcher": 1500.0}


def object_mass(category: str, volume: float) -> float:
    """Mass (kg) of an object of `category` enclosing `volume` m^3: a typical density, clipped to 0.03-1 kg."""
    return float(np.clip(_DENSITY.get(category, 600.0) * volume, 0.03, 1.0))


def library(seed: int = 0) -> list[ObjectSpec]:
    """Every object spec, in a fixed order. Masses of proc objects come from their volume; others 0.1 kg
    scaled by size. Building a spec can still fail (BrokenMesh): callers skip and count those."""
    rng = np.random.default_rng(seed)
    specs: list[ObjectSpec] = []
    for category, count in PROC_COUNTS.items():
        for i in range(count):
            object_id = f"proc_{category}_{i:03d}"
            params = _proc_params(category, rng)
            specs.append(ObjectSpec(object_id, category, "proc", params, 0.0, split_of(object_id)))
    household = np.random.default_rng([seed, 1])
    for category, count in HOUSEHOLD_COUNTS.items():
        for i in range(count):
            object_id = f"proc_{category}_{i:03d}"
            specs.append(ObjectSpec(object_id, category, "proc", _proc_params(category, household), 0.0, split_of(object_id)))
    for name, (mesh, size) in NAMED.items():
        object_id = f"named_{name}"
        params = {"mesh": mesh, "mesh_scale": list(_NAMED_SCALE.get(name, (1.0, 1.0, 1.0))), "size": size}
        specs.append(ObjectSpec(object_id, name, "named", params, float(np.clip(2.0 * size**2 * 10, 0.05, 0.5)), split_of(object_id)))
    sizes = rng.uniform(0.04, 0.22, 1000)
    for i in range(1000):
        object_id = f"random_{i:03d}"
        mesh = f"random_urdfs/{i:03d}/{i:03d}.obj"
        params = {"mesh": mesh, "mesh_scale": [1.0, 1.0, 1.0], "size": float(sizes[i])}
        specs.append(ObjectSpec(object_id, "random", "random", params, 0.0, split_of(object_id)))
    return specs


def build_with_mass(spec: ObjectSpec) -> ObjectModel:
    """build(), with the mass filled in from the label mesh's volume where the spec has none."""
    model = build(spec)
    if spec.mass > 0:
        return model
    spec = ObjectSpec(spec.object_id, spec.category, spec.source, spec.params, object_mass(spec.category, model.mesh.volume), spec.split)
    return ObjectModel(spec, model.pieces, model.mesh)


def write_collision_obj(model: ObjectModel, path: pathlib.Path) -> None:
    """Write the pieces as one OBJ with an `o` group per piece: PyBullet makes each a convex hull."""
    lines, offset = [], 1
    for k, piece in enumerate(model.pieces):
        lines.append(f"o piece_{k}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in piece.vertices]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in piece.faces]
        offset += len(piece.vertices)
    write_text_atomic(path, "\n".join(lines) + "\n")  # workers may build the same object at once
