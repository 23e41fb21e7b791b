"""Where the networks run: torch eager, or compiled ahead of time by torch's AOTInductor.

Both networks spend their CPU time in many small operators over large tensors, bound by memory traffic and
per-operator overhead rather than arithmetic; a compiler fuses them into few loops. Two parts are compiled:

- The grasp network's encoder (gacgn.nets.grasp_network.GACGN.encode: the set abstractions, the global
  abstraction and the feature propagation on precomputed sampling and grouping indices). Its input shapes are
  fixed by the network's config (num_points, centres, neighbours; batch 1, as the backend calls it), so it is
  exported with static shapes; another shape runs eager.
- The occupancy decoder (gacgn.nets.occupancy_network.ConvOccupancyNetwork.decode), rewritten exactly as
  `ProjectedDecoder`: the per-block projections fc_z of the sampled plane features are linear, and bilinear
  sampling is linear in the plane features, so the projections are applied once per scene to the plane table,
  (3 R R, C) -> (3 R R, h x blocks) (`project_planes`), instead of to every query point; the lookup is a gather
  of the four neighbouring cells per plane and a bilinear blend, which the compiler fuses with the layers after
  it. Exported with the query count dynamic.
- The grasp network's heads (GACGN.stage_two_from_indices: the cylinder and surface poolings and the stage-two MLP,
  their index queries done before), for batch 1 and any number of selected prediction points (dynamic).
- The occupancy encoder (ConvOccupancyNetwork.encode: the point encoder's scatter-max poolings and the planes'
  U-Net), for batch 1 and the checker's fixed number of input points; a cloud of fewer points is padded with
  repeats of its own points, which leave every plane cell's maximum, and so the planes, unchanged.

`compiled_package` exports a module with torch.export and compiles it with AOTInductor into a package cached
under cache_dir(), keyed by the weights' sha256, the torch version and the CPU's vector instructions; a later
start loads it in milliseconds. Packages compiled within `portable_packages()` are built for PORTABLE_TARGET instead
of this CPU (`gacgn-compile`: the container image's build stage compiles them, and any x86-64 CPU with AVX2 loads
them); a folder's package for this CPU is preferred to its portable one. A package runs through its C interface (`ReleasedPackage`), with the interpreter
lock released for the call, so that the planner's threads (the scene encodings beside the network, a call's lanes)
go on while it runs. Compiling needs a C++ compiler (the container image has none: it ships portable packages);
`auto` compiles where it can and otherwise runs eager, saying why. Outputs agree with eager within 1e-5 (tests/nets/test_runtime.py);
`python bench/bench_runtime.py` times eager, compiled and (the decoder) ONNX Runtime side by side.

Shapes: plane table (3 R R, C) float32 of one scene (B = 1); queries (Q, 3) float32 in the occupancy network's
normalised frame; occupancy probabilities (Q,) float32. Encoder: xyz (1, N, 3) float32 in the viewing frame,
metres; Grouping indices int64; contacts (1, M, 3) and features (1, M, F).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import pathlib
import platform
import tempfile
import weakref
import zipfile
from collections.abc import Callable, Iterator
from typing import Protocol, TypeVar

import numpy as np
import torch
from filelock import FileLock
from torch import nn

from gacgn.nets.grasp_network import GACGN, Grouping
from gacgn.nets.occupancy_network import PLANES, ConvOccupancyNetwork

RUNTIMES = ("auto", "eager", "compiled")
"""What `--runtime` takes: auto = compiled where a C++ compiler is found, else eager."""
DEVICES = ("auto", "cpu", "cuda")
"""What `--device` takes: auto = the first CUDA device where torch sees one, else the CPU."""

log = logging.getLogger(__name__)


def resolve_device(device: str) -> str:
    """The torch device ("cpu" or "cuda") that `device` (DEVICES) names here; ValueError for another name, or for
    "cuda" where torch sees no CUDA device (saying what this torch build supports). On a CUDA device the networks
    run eager (the compiled packages are built for the CPU)."""
    if device not in DEVICES:
        raise ValueError(f"device {device!r}: expected one of {', '.join(DEVICES)}")
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"device 'cuda': torch sees no CUDA device (torch {torch.__version__}, {build})")
    return device


def device_name(device: str) -> str:
    """A device as a user reads it: "cpu", or "cuda (<the card's name>)"."""
    return f"cuda ({torch.cuda.get_device_name(0)})" if device.startswith("cuda") else device


class Decoder(Protocol):
    """A scene's plane table -> prepared state once per scene; then the occupancy of query points."""

    name: str

    def prepare(self, planes: torch.Tensor) -> torch.Tensor:
        """planes: the (3 R R, C) table of ConvOccupancyNetwork.encode for one scene."""

    def occupancy(self, prepared: torch.Tensor, queries: np.ndarray) -> np.ndarray:
        """queries (Q, 3) float32 normalised -> (Q,) float32 occupancy probabilities."""


class EagerDecoder:
    """ConvOccupancyNetwork.decode under torch eager, inference mode."""

    name = "eager"

    def __init__(self, model: ConvOccupancyNetwork) -> None:
        self.model = model

    def prepare(self, planes: torch.Tensor) -> torch.Tensor:
        return planes

    def occupancy(self, prepared: torch.Tensor, queries: np.ndarray) -> np.ndarray:
        if len(queries) == 0:
            return np.zeros(0, np.float32)
        with torch.inference_mode():
            q = torch.from_numpy(queries)[None].to(prepared.device)
            return torch.sigmoid(self.model.decode(prepared, q))[0].cpu().numpy()


class ProjectedDecoder(nn.Module):
    """The decoder on a projected plane table (module docstring), in operators a compiler fuses.

    forward(table (3 R R, h x blocks) from project_planes, queries (Q, 3)) -> occupancy probabilities (Q,), equal to
    the sigmoid of ConvOccupancyNetwork.decode on the unprojected table up to float rounding."""

    def __init__(self, model: ConvOccupancyNetwork) -> None:
        super().__init__()
        self.resolution = model.config.resolution
        self.hidden = model.config.hidden
        self.fc_p, self.dec, self.fc_out = model.fc_p, model.dec, model.fc_out
        self.register_buffer("z_bias", torch.cat([fc.bias for fc in model.fc_z]).detach().clone())

    def forward(self, table: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        R, h = self.resolution, self.hidden
        u = (((queries + 1.0) * R - 1.0) * 0.5).clamp(0.0, R - 1.0)  # continuous pixel coordinates, as bilinear_lookup
        i0 = u.floor().clamp(max=R - 2)
        f = u - i0
        i0 = i0.long()
        z = self.z_bias
        for k, (a, b) in enumerate(PLANES):
            base = k * R * R + i0[:, a] * R + i0[:, b]
            fa, fb = f[:, a:a + 1], f[:, b:b + 1]
            c00, c01, c10, c11 = table[base], table[base + 1], table[base + R], table[base + R + 1]
            near = c00 + (c01 - c00) * fb
            far = c10 + (c11 - c10) * fb
            z = z + near + (far - near) * fa
        x = self.fc_p(queries)
        for k, block in enumerate(self.dec):
            x = block(x + z[:, k * h:(k + 1) * h])
        return torch.sigmoid(self.fc_out(torch.relu(x))[:, 0])


def project_planes(model: ConvOccupancyNetwork, planes: torch.Tensor) -> torch.Tensor:
    """(3 R R, C) plane table -> (3 R R, h x blocks): every decoder block's fc_z weight applied to every cell (its
    bias is added once per query by ProjectedDecoder)."""
    weight = torch.cat([fc.weight for fc in model.fc_z])  # (h x blocks, C)
    with torch.inference_mode():
        return (planes @ weight.T).contiguous()


DECODER_RUNNERS = 4
"""Threads the compiled occupancy decoder serves at once: the lanes of a planner call (gacgn.planning.lanes.MAX_LANES)
each check their grasps with it."""
COMPILE_LOCK = ".compile.lock"
"""The file in the cache folder that processes hold while one of them compiles."""


def cache_dir() -> pathlib.Path:
    """Where compiled packages are kept: $GACGN_CACHE_DIR, else ~/.cache/gacgn."""
    return pathlib.Path(os.environ.get("GACGN_CACHE_DIR") or pathlib.Path.home() / ".cache" / "gacgn")


def compiled_package(module: nn.Module, example: tuple, dynamic_shapes: tuple | None, stem: str,
                     folder: pathlib.Path | None = None, runners: int = 1) -> tuple[Callable, pathlib.Path]:
    """(the loaded package, its path) of `module` exported on `example` and compiled by AOTInductor for this CPU
    (within portable_packages(): for PORTABLE_TARGET), compiled only when folder (default cache_dir()) has no package
    of this stem and torch version that this CPU runs (package_path: its own, else a portable one).
    stem: what the package is and the weights it holds (their sha256). Raises whatever the export or the compiler
    raises (no C++ compiler, say); a failed compile leaves nothing in folder. Processes starting together (the
    server's workers) take the folder's COMPILE_LOCK to compile: one compiles, the others wait and load what it wrote.
    runners: how many threads the loaded package serves at once (more wait for a free one); it runs as a
    ReleasedPackage."""
    folder = pathlib.Path(folder) if folder is not None else cache_dir()
    path = package_path(folder, stem, portable=_portable_build)
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with FileLock(str(folder / COMPILE_LOCK)):
            if not path.exists():
                with _compile_target(_portable_build):
                    _compile(module, example, dynamic_shapes, path)
    return ReleasedPackage(path, runners), path


PORTABLE_TARGET = "x86-64-v3"
"""The CPU level portable packages are compiled for (gcc's -march): x86-64 with AVX2, FMA, BMI1/2, F16C, MOVBE and
LZCNT, which Intel's CPUs have had since 2013 (Haswell) and AMD's since 2015; their vectors are AVX2's 256 bits."""
PORTABLE_FLAGS = ("avx2", "fma", "bmi1", "bmi2", "f16c", "movbe", "abm")
"""The /proc/cpuinfo flags of PORTABLE_TARGET's instructions (abm: LZCNT)."""
_portable_build = False


@contextlib.contextmanager
def portable_packages() -> Iterator[None]:
    """Within it, compiled_package builds a missing package for PORTABLE_TARGET (and names it so) instead of for this
    CPU, so that a folder compiled once (an image's build stage, `gacgn-compile`) serves any CPU that runs_portable().
    ValueError on a CPU that is not x86-64. Not for threads that compile at the same time (a process-wide switch)."""
    global _portable_build
    if platform.machine().lower() not in ("x86_64", "amd64"):
        raise ValueError(f"portable packages are built for {PORTABLE_TARGET} CPUs; this one is {platform.machine()}")
    previous, _portable_build = _portable_build, True
    try:
        yield
    finally:
        _portable_build = previous


def runs_portable(cpuinfo: pathlib.Path = pathlib.Path("/proc/cpuinfo")) -> bool:
    """Whether this CPU runs PORTABLE_TARGET's code: x86-64 whose cpuinfo (Linux) lists every PORTABLE_FLAGS flag."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        flags_line = next(line for line in cpuinfo.read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return False
    return set(PORTABLE_FLAGS) <= set(flags_line.split(":", 1)[-1].split())


def package_path(folder: pathlib.Path, stem: str, portable: bool = False) -> pathlib.Path:
    """The package file of `stem` in `folder` for this torch version: compiled for this CPU (its vector capability in
    the name), or with portable for PORTABLE_TARGET. Without portable, a folder holding no package for this CPU but a
    portable one that this CPU runs (runs_portable) gives the portable one."""
    base = f"{stem}_torch{torch.__version__}"
    target = folder / f"{base}_{PORTABLE_TARGET}.pt2"
    if portable:
        return target
    native = folder / f"{base}_{torch.backends.cpu.get_cpu_capability()}.pt2"
    return target if not native.exists() and target.exists() and runs_portable() else native


@contextlib.contextmanager
def _compile_target(portable: bool) -> Iterator[None]:
    """Inductor's C++ settings for a portable package (PORTABLE_TARGET's -march, 256-bit vectors); none otherwise."""
    if not portable:
        yield
        return
    with torch._inductor.config.patch({"cpp.march": PORTABLE_TARGET, "cpp.simdlen": 256}):
        yield


class ReleasedPackage:
    """An AOTInductor package's model called through the C interface of its compiled library by ctypes, which
    releases the interpreter lock for the call.

    Why not torch's own loader (torch._inductor.package.load_package): in torch 2.13 its binding holds the lock while
    the model runs, so every other Python thread of the process waits. Measured (a script outside the repository): a
    pure-Python loop of 0.1 s took 1.2 s beside the compiled occupancy decoder called in a loop on another thread
    through the loader, and 0.1 s beside the same calls through this class, whose outputs are the loader's, bit for
    bit (tests/nets/test_runtime.py compares them). torch's own runtime provides what the call needs: the tensors'
    handles (torch._C._aoti) and the library's AOTInductorModelContainer* functions (torch/csrc/inductor/aoti_runtime/
    interface.h).

    package: the .pt2 file; its library (constants compiled in) is extracted beside it once, as `<package>.so`.
    runners: how many threads the model serves at once (more wait for a free one). Calls take CPU tensors, in the
    exported module's input order, and return its outputs as a list."""

    def __init__(self, package: pathlib.Path, runners: int = 1) -> None:
        self.library_path = _extract_library(pathlib.Path(package))
        self._lib = ctypes.CDLL(str(self.library_path))
        for name, args in (("AOTInductorModelContainerCreateWithDevice", [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_char_p]),
                           ("AOTInductorModelContainerGetNumInputs", [ctypes.c_void_p, ctypes.c_void_p]),
                           ("AOTInductorModelContainerGetNumOutputs", [ctypes.c_void_p, ctypes.c_void_p]),
                           ("AOTInductorModelContainerRun", [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p,
                                                             ctypes.c_size_t, ctypes.c_void_p, ctypes.c_void_p]),
                           ("AOTInductorModelContainerDelete", [ctypes.c_void_p])):
            getattr(self._lib, name).argtypes = args
            getattr(self._lib, name).restype = ctypes.c_int32
        self._container = ctypes.c_void_p()
        self._check(self._lib.AOTInductorModelContainerCreateWithDevice(ctypes.byref(self._container), max(1, runners), b"cpu", None),
                    "create the model")
        counts = [ctypes.c_size_t(), ctypes.c_size_t()]
        self._check(self._lib.AOTInductorModelContainerGetNumInputs(self._container, ctypes.byref(counts[0])), "count its inputs")
        self._check(self._lib.AOTInductorModelContainerGetNumOutputs(self._container, ctypes.byref(counts[1])), "count its outputs")
        self.inputs, self.outputs = counts[0].value, counts[1].value
        weakref.finalize(self, self._lib.AOTInductorModelContainerDelete, self._container)

    def _check(self, code: int, what: str) -> None:
        if code != 0:
            raise RuntimeError(f"the compiled package {self.library_path.name}: could not {what} (AOTInductor error {code})")

    def __call__(self, *tensors: torch.Tensor) -> list[torch.Tensor]:
        if len(tensors) != self.inputs:
            raise ValueError(f"the compiled package {self.library_path.name} takes {self.inputs} tensors, got {len(tensors)}")
        handles = [_capsule_pointer(h, None) for h in torch._C._aoti.unsafe_alloc_void_ptrs_from_tensors(
            [t.detach().contiguous() for t in tensors])]  # new handles, which the run takes over
        inputs = (ctypes.c_void_p * len(handles))(*handles)
        outputs = (ctypes.c_void_p * self.outputs)()
        self._check(self._lib.AOTInductorModelContainerRun(self._container, inputs, len(handles), outputs, self.outputs, None, None), "run")
        return torch._C._aoti.alloc_tensors_by_stealing_from_void_ptrs([_new_capsule(o, None, None) for o in outputs])


_capsule_pointer = ctypes.pythonapi.PyCapsule_GetPointer
_capsule_pointer.restype, _capsule_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
_new_capsule = ctypes.pythonapi.PyCapsule_New
_new_capsule.restype, _new_capsule.argtypes = ctypes.py_object, [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]


def _extract_library(package: pathlib.Path) -> pathlib.Path:
    """`<package>.so`: the package's one compiled model library, extracted once (written aside, then renamed whole)."""
    target = package.with_name(package.name + ".so")
    if target.exists() and target.stat().st_mtime >= package.stat().st_mtime:
        return target
    with zipfile.ZipFile(package) as archive:
        names = [n for n in archive.namelist() if n.endswith(".wrapper.so")]
        if len(names) != 1:
            raise RuntimeError(f"the compiled package {package.name} holds {len(names)} model libraries, expected 1")
        fd, tmp = tempfile.mkstemp(dir=package.parent, prefix=".", suffix=".tmp.so")
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(archive.read(names[0]))
            os.replace(tmp, target)
        finally:
            pathlib.Path(tmp).unlink(missing_ok=True)
    return target


def _compile(module: nn.Module, example: tuple, dynamic_shapes: tuple | None, path: pathlib.Path) -> None:
    """Export and compile `module` into the package `path` (written aside, then renamed whole)."""
    with torch.inference_mode():
        program = torch.export.export(module, example, dynamic_shapes=dynamic_shapes)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=".tmp.pt2")  # a reader never sees half a package
    os.close(fd)
    try:
        torch._inductor.aoti_compile_and_package(program, package_path=tmp)
        os.replace(tmp, path)
    finally:
        pathlib.Path(tmp).unlink(missing_ok=True)


class CompiledDecoder:
    """ProjectedDecoder compiled by AOTInductor (module docstring); queries of fewer than 2 points run the same module
    eagerly (the export's dynamic dimension starts at 2)."""

    name = "compiled"

    def __init__(self, model: ConvOccupancyNetwork, weights_sha256: str, folder: pathlib.Path | None = None) -> None:
        self.model = model
        self.module = ProjectedDecoder(model).eval()
        R, width = model.config.resolution, model.config.hidden * len(model.fc_z)
        example = (torch.zeros(3 * R * R, width), torch.zeros(16, 3))
        queries = torch.export.Dim("queries", min=2)
        self.compiled, self.path = compiled_package(self.module, example, ({}, {0: queries}),
                                                    f"occupancy_decoder_{weights_sha256[:16]}", folder, DECODER_RUNNERS)

    def prepare(self, planes: torch.Tensor) -> torch.Tensor:
        return project_planes(self.model, planes)

    def occupancy(self, prepared: torch.Tensor, queries: np.ndarray) -> np.ndarray:
        if len(queries) == 0:
            return np.zeros(0, np.float32)
        q = torch.from_numpy(np.ascontiguousarray(queries, np.float32))
        with torch.inference_mode():
            out = self.compiled(prepared, q)[0] if len(q) >= 2 else self.module(prepared, q)
        return out.numpy()


SCENE_ENCODER_RUNNERS = 4
"""Threads the compiled occupancy encoder serves at once: the encoding threads of gacgn.planning.planner
(ENCODE_THREADS) each encode their calls' scenes with it."""


class SceneEncoder(Protocol):
    """The occupancy network's encoder: normalised points (1, N, 3) float32 -> the plane table (3 R R, C)."""

    name: str

    def encode(self, points: torch.Tensor) -> torch.Tensor: ...


class EagerSceneEncoder:
    """ConvOccupancyNetwork.encode under torch eager, inference mode."""

    name = "eager"

    def __init__(self, model: ConvOccupancyNetwork) -> None:
        self.model = model

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return self.model.encode(points)


class _MethodModule(nn.Module):
    """One tensor method of a network (`method`, e.g. "encode") as a module's forward (what torch.export takes)."""

    def __init__(self, model: nn.Module, method: str) -> None:
        super().__init__()
        self.model, self.method = model, method

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return getattr(self.model, self.method)(*tensors)


class CompiledSceneEncoder:
    """ConvOccupancyNetwork.encode compiled by AOTInductor for batch 1 and `points` input points (module docstring):
    fewer points are padded with repeats of the cloud's own, more (or another batch, dtype or device) run eager."""

    name = "compiled"

    def __init__(self, model: ConvOccupancyNetwork, points: int, weights_sha256: str, folder: pathlib.Path | None = None) -> None:
        self.model = model
        self.points = int(points)
        self.compiled, self.path = compiled_package(_MethodModule(model, "encode").eval(), (torch.zeros(1, self.points, 3),), None,
                                                    f"occupancy_encoder_{weights_sha256[:16]}_{self.points}", folder,
                                                    SCENE_ENCODER_RUNNERS)

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        B, N, _ = points.shape
        if B != 1 or not 0 < N <= self.points or points.device.type != "cpu" or points.dtype != torch.float32:
            with torch.inference_mode():
                return self.model.encode(points)
        if N < self.points:  # repeats of its own points: the same per-cell maxima
            points = points[:, torch.arange(self.points) % N]
        return self.compiled(points)[0]


class Encoder(Protocol):
    """The grasp network's encoder: xyz (1, N, 3), Grouping -> contacts (1, M, 3), features (1, M, F)."""

    name: str

    def encode(self, xyz: torch.Tensor, grouping: Grouping) -> tuple[torch.Tensor, torch.Tensor]: ...


class EagerEncoder:
    """GACGN.encode under torch eager."""

    name = "eager"

    def __init__(self, model: GACGN) -> None:
        self.model = model

    def encode(self, xyz: torch.Tensor, grouping: Grouping) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.encode(xyz, grouping)


class _EncoderModule(nn.Module):
    """GACGN.encode with the grouping's tensors as separate inputs (what torch.export takes)."""

    def __init__(self, model: GACGN) -> None:
        super().__init__()
        self.model = model
        self.levels = len(model.config.centres)

    def forward(self, xyz: torch.Tensor, *indices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.encode(xyz, Grouping(list(indices[:self.levels]), list(indices[self.levels:])))


class CompiledEncoder:
    """GACGN.encode compiled by AOTInductor for batch 1 and the shapes of the network's config (module docstring);
    any other shape runs eager."""

    name = "compiled"

    def __init__(self, model: GACGN, weights_sha256: str, folder: pathlib.Path | None = None) -> None:
        self.model = model
        cfg = model.config
        example = (torch.zeros(1, cfg.num_points, 3), *(torch.zeros(1, m, dtype=torch.int64) for m in cfg.centres),
                   *(torch.zeros(1, m, k, dtype=torch.int64) for m, k in zip(cfg.centres, cfg.neighbours, strict=True)))
        self.shapes = [(tuple(t.shape), t.dtype) for t in example]
        self.compiled, self.path = compiled_package(_EncoderModule(model).eval(), example, None,
                                                    f"grasp_encoder_{weights_sha256[:16]}", folder)

    def encode(self, xyz: torch.Tensor, grouping: Grouping) -> tuple[torch.Tensor, torch.Tensor]:
        inputs = (xyz, *grouping.centres, *grouping.groups)
        if [(tuple(t.shape), t.dtype) for t in inputs] != self.shapes or xyz.device.type != "cpu":
            return self.model.encode(xyz, grouping)
        contacts, features = self.compiled(*inputs)
        return contacts, features


class CompiledHeads:
    """GACGN.stage_two_from_indices (the grasp heads' torch part) compiled by AOTInductor for batch 1, the config's input
    and contact counts, and any number (at least 2) of selected contacts; called as that method (GACGN.grasp_heads'
    stage_two), other shapes run it eager. Only for networks with surface pooling (the bundled ones)."""

    name = "compiled"

    def __init__(self, model: GACGN, weights_sha256: str, folder: pathlib.Path | None = None) -> None:
        if model.surface is None:
            raise ValueError("CompiledHeads: the network has no surface pooling")
        self.model = model
        cfg = model.config
        m, f = cfg.centres[0], model.cylinder.layers[0].in_features - 3  # contacts; their features (the cylinder's input)
        s, k, ks, sel = len(cfg.cylinder_positions), cfg.cylinder_neighbours, cfg.surface_neighbours, 16
        example = (torch.zeros(1, cfg.num_points, 3), torch.zeros(1, m, 3), torch.zeros(1, m, f), torch.zeros(1, sel, 3),
                   torch.zeros(1, sel, f), torch.nn.functional.normalize(torch.ones(1, sel, 3), dim=2),
                   torch.zeros(1, sel, s * k, dtype=torch.int64), torch.zeros(1, sel, s * ks, dtype=torch.int64),
                   torch.zeros(1, sel, s * ks, dtype=torch.bool))
        self.fixed = [tuple(t.shape) for t in example[:3]]  # xyz, contacts, feat: the config's sizes
        selected = torch.export.Dim("selected", min=2, max=m)
        dynamic = ({}, {}, {}, {1: selected}, {1: selected}, {1: selected}, {1: selected}, {1: selected}, {1: selected})
        # _MethodModule's forward takes *tensors: torch.export reads their shapes as one argument's
        self.compiled, self.path = compiled_package(_MethodModule(model, "stage_two_from_indices").eval(), example, (dynamic,),
                                                    f"grasp_heads_{weights_sha256[:16]}", folder)

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        if (len(inputs) != 9 or [tuple(t.shape) for t in inputs[:3]] != self.fixed or inputs[3].shape[1] < 2
                or any(t.device.type != "cpu" for t in inputs)):
            return self.model.stage_two_from_indices(*inputs)
        return self.compiled(*inputs)[0]


T = TypeVar("T")


def _compiled_or_eager(runtime: str, compiled: Callable[[], T], eager: Callable[[], T], what: str, weights_sha256: str) -> T:
    """compiled() under "compiled" (a failure a RuntimeError naming `what`) and "auto" (a failure logged, then eager());
    eager() under "eager"; ValueError for another runtime, or for a compiled one without the weights' sha256 (which keys
    the cached package)."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if runtime != "eager" and not weights_sha256:
        raise ValueError(f"a compiled {what} needs the weights' sha256 to key its cached package")
    if runtime == "eager":
        return eager()
    try:
        return compiled()
    except Exception as e:  # noqa: BLE001 - any compiler or export failure: say it, and run eager under auto
        if runtime == "compiled":
            raise RuntimeError(f"runtime 'compiled': could not compile the {what} ({type(e).__name__}: {e})") from e
        log.warning("the %s runs eager: compiling it failed (%s: %s)", what, type(e).__name__, str(e).splitlines()[0] if str(e) else "")
        return eager()


def make_decoder(model: ConvOccupancyNetwork, runtime: str = "auto", weights_sha256: str = "",
                 folder: pathlib.Path | None = None) -> Decoder:
    """The occupancy decoder of `model` under `runtime` (RUNTIMES). weights_sha256 keys the compiled package (the
    weights are compiled into it); folder: where packages are cached (default cache_dir())."""
    return _compiled_or_eager(runtime, lambda: CompiledDecoder(model, weights_sha256, folder), lambda: EagerDecoder(model),
                              "occupancy decoder", weights_sha256)


def make_scene_encoder(model: ConvOccupancyNetwork, points: int, runtime: str = "auto", weights_sha256: str = "",
                       folder: pathlib.Path | None = None) -> SceneEncoder:
    """The occupancy network's encoder under `runtime` (RUNTIMES), compiled for `points` input points (0: clouds of
    any size, which run eager), as make_decoder."""
    if points <= 0 and runtime in RUNTIMES:
        return EagerSceneEncoder(model)
    return _compiled_or_eager(runtime, lambda: CompiledSceneEncoder(model, points, weights_sha256, folder),
                              lambda: EagerSceneEncoder(model), "occupancy encoder", weights_sha256)


def make_heads(model: GACGN, runtime: str = "auto", weights_sha256: str = "", folder: pathlib.Path | None = None) -> CompiledHeads | None:
    """The grasp heads' torch part under `runtime` (RUNTIMES), as make_decoder: a CompiledHeads, or None where it runs
    eager (GACGN.grasp_heads' own stage_two_from_indices; also for a network without surface pooling)."""
    if model.surface is None and runtime in RUNTIMES:
        return None
    return _compiled_or_eager(runtime, lambda: CompiledHeads(model, weights_sha256, folder), lambda: None, "grasp heads",
                              weights_sha256)


def make_encoder(model: GACGN, runtime: str = "auto", weights_sha256: str = "", folder: pathlib.Path | None = None) -> Encoder:
    """The grasp network's encoder under `runtime` (RUNTIMES), as make_decoder."""
    return _compiled_or_eager(runtime, lambda: CompiledEncoder(model, weights_sha256, folder), lambda: EagerEncoder(model),
                              "grasp encoder", weights_sha256)
