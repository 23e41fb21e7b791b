"""Where the occupancy decoder runs: torch eager, or compiled ahead of time by torch's AOTInductor.

The decoder (gacgn.nets.occupancy_network.ConvOccupancyNetwork.decode) applies a few small layers to every
query point, so on a CPU it is bound by memory traffic and per-operator overhead, not arithmetic, and the
collision checks spend most of a planning call there. `ProjectedDecoder` rewrites it exactly for a compiler:

- The per-block projections fc_z of the sampled plane features are linear, and bilinear sampling is linear in
  the plane features, so the projections are applied once per scene to the plane table, (3 R R, C) ->
  (3 R R, h x blocks) (`project_planes`), instead of to every query point.
- The lookup is a gather of the four neighbouring cells per plane and a bilinear blend, which the compiler fuses
  with the layers that follow into one loop over the queries (no (Q, C) intermediates in memory).

`compiled` exports it with torch.export (the query count dynamic) and compiles it with AOTInductor into a package
cached under cache_dir(), keyed by the weights' sha256, the torch version and the CPU's vector instructions; a
later start loads the package in milliseconds. Compiling needs a C++ compiler (the container image has none);
`auto` compiles where it can and otherwise runs eager, saying why. Outputs agree with eager within 1e-5
(tests/nets/test_occupancy_runtime.py); `python bench/bench_runtime.py` times eager, compiled and ONNX Runtime
side by side.

Shapes: plane table (3 R R, C) float32 of one scene (B = 1); queries (Q, 3) float32 in the network's normalised
frame; occupancy probabilities (Q,) float32.
"""

from __future__ import annotations

import logging
import os
import pathlib
import tempfile
from typing import Protocol

import numpy as np
import torch
from torch import nn

from gacgn.nets.occupancy_network import PLANES, ConvOccupancyNetwork

RUNTIMES = ("auto", "eager", "compiled")
"""What `--occupancy-runtime` takes: auto = compiled where a C++ compiler is found, else eager."""

log = logging.getLogger(__name__)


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
            return torch.sigmoid(self.model.decode(prepared, torch.from_numpy(queries)[None]))[0].numpy()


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


def cache_dir() -> pathlib.Path:
    """Where compiled decoders are kept: $GACGN_CACHE_DIR, else ~/.cache/gacgn."""
    return pathlib.Path(os.environ.get("GACGN_CACHE_DIR") or pathlib.Path.home() / ".cache" / "gacgn")


class CompiledDecoder:
    """ProjectedDecoder compiled by AOTInductor for this CPU (module docstring); queries of fewer than 2 points run
    the same module eagerly (the export's dynamic dimension starts at 2)."""

    name = "compiled"

    def __init__(self, model: ConvOccupancyNetwork, weights_sha256: str, folder: pathlib.Path | None = None) -> None:
        self.model = model
        self.module = ProjectedDecoder(model).eval()
        capability = torch.backends.cpu.get_cpu_capability()
        folder = pathlib.Path(folder) if folder is not None else cache_dir()
        self.path = folder / f"occupancy_decoder_{weights_sha256[:16]}_torch{torch.__version__}_{capability}.pt2"
        if not self.path.exists():
            self._compile(folder)
        self.compiled = torch._inductor.aoti_load_package(str(self.path))

    def _compile(self, folder: pathlib.Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        R, width = self.model.config.resolution, self.model.config.hidden * len(self.model.fc_z)
        example = (torch.zeros(3 * R * R, width), torch.zeros(16, 3))
        queries = torch.export.Dim("queries", min=2)
        with torch.inference_mode():
            program = torch.export.export(self.module, example, dynamic_shapes=({}, {0: queries}))
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".", suffix=".tmp.pt2")  # compiled aside, renamed whole: starts may race
        os.close(fd)
        try:
            torch._inductor.aoti_compile_and_package(program, package_path=tmp)
            os.replace(tmp, self.path)
        finally:
            pathlib.Path(tmp).unlink(missing_ok=True)

    def prepare(self, planes: torch.Tensor) -> torch.Tensor:
        return project_planes(self.model, planes)

    def occupancy(self, prepared: torch.Tensor, queries: np.ndarray) -> np.ndarray:
        if len(queries) == 0:
            return np.zeros(0, np.float32)
        q = torch.from_numpy(np.ascontiguousarray(queries, np.float32))
        with torch.inference_mode():
            out = self.compiled(prepared, q) if len(q) >= 2 else self.module(prepared, q)
        return out.numpy()


def make_decoder(model: ConvOccupancyNetwork, runtime: str = "auto", weights_sha256: str = "",
                 folder: pathlib.Path | None = None) -> Decoder:
    """The decoder of `model` under `runtime` (RUNTIMES). "compiled" raises RuntimeError when it cannot compile
    (no C++ compiler, say); "auto" then falls back to eager and logs why. weights_sha256 keys the compiled
    package (the weights are compiled into it); folder: where packages are cached (default cache_dir())."""
    if runtime not in RUNTIMES:
        raise ValueError(f"occupancy runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if runtime == "eager":
        return EagerDecoder(model)
    if not weights_sha256:
        raise ValueError("a compiled occupancy decoder needs the weights' sha256 to key its cached package")
    try:
        return CompiledDecoder(model, weights_sha256, folder)
    except Exception as e:  # noqa: BLE001 - any compiler or export failure: say it, and run eager under auto
        if runtime == "compiled":
            raise RuntimeError(f"occupancy runtime 'compiled': could not compile the decoder ({type(e).__name__}: {e})") from e
        log.warning("occupancy decoder runs eager: compiling it failed (%s: %s)", type(e).__name__, str(e).splitlines()[0] if str(e) else "")
        return EagerDecoder(model)
