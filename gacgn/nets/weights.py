"""The one home of the bundled models: where their weights and model cards live, their checksums, and loading them.

Weights files are written by `gacgn-train` (a dict with "config" and "state_dict", read with
torch.load(weights_only=True)); each has a model card `<name>.md` beside it in gacgn/weights/, and its sha256 is
pinned in gacgn/weights/SHA256SUMS (the `sha256sum` format, which `gacgn-train --bundle` updates). verified_weights
checks a file against the SHA256SUMS of its folder before anything loads it: a bundled model must be pinned and
match; a user's --weights folder is checked where it has a SHA256SUMS entry for the file.
"""

from __future__ import annotations

import hashlib
import pathlib
from dataclasses import dataclass

import torch

from gacgn.nets.grasp_network import GACGN, NetworkConfig
from gacgn.nets.occupancy_network import ConvOccupancyNetwork, OccupancyConfig
from gacgn.nets.pointnet2 import SharedMLP

WEIGHTS_DIR = pathlib.Path(__file__).resolve().parent.parent / "weights"
"""Where the bundled weights and their model cards live."""


@dataclass(frozen=True)
class ModelInfo:
    """A loaded model: name, version and the sha256 of its weights file."""

    name: str
    version: str
    sha256: str


def sha256_of(path: pathlib.Path) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def load_network(path: pathlib.Path, device: str = "cpu", fuse: bool = False) -> GACGN:
    """A GACGN network in eval mode from a weights file written by gacgn-train (torch.load with
    weights_only=True). fuse: fold the BatchNorms into their Linears for inference (SharedMLP.fuse_batchnorm)."""
    blob = torch.load(path, map_location=device, weights_only=True)
    model = GACGN(NetworkConfig.from_dict(blob["config"]))
    model.load_state_dict(blob["state_dict"])
    model = model.eval().to(device)
    if fuse:
        for module in model.modules():
            if isinstance(module, SharedMLP):
                module.fuse_batchnorm()
    return model


def load_occupancy_network(path: pathlib.Path, device: str = "cpu") -> tuple[ConvOccupancyNetwork, float]:
    """The network and its collision threshold from a weights file (torch.load with weights_only=True): the one
    calibrated on ground-truth pose collisions (bench/eval_collision.py --calibrate) when stored, else the
    occupancy threshold that maximised validation IoU in training."""
    blob = torch.load(path, map_location=device, weights_only=True)
    model = ConvOccupancyNetwork(OccupancyConfig(**blob["config"]))
    model.load_state_dict(blob["state_dict"])
    return model.eval().to(device), float(blob.get("collision_threshold", blob.get("threshold", 0.5)))


CHECKSUMS = "SHA256SUMS"
"""The checksum file beside the weights: lines of `<sha256 hex>  <file name>`."""


class ModelIntegrityError(RuntimeError):
    """A weights file that does not match its pinned sha256, or a bundled one with no pin."""


def read_checksums(folder: pathlib.Path) -> dict[str, str]:
    """File name -> sha256 hex from folder/SHA256SUMS ({} when there is none)."""
    path = pathlib.Path(folder) / CHECKSUMS
    if not path.exists():
        return {}
    sums = {}
    for line in path.read_text().splitlines():
        if line.strip():
            digest, name = line.split(maxsplit=1)
            sums[name.strip().lstrip("*")] = digest.lower()
    return sums


def pin_checksum(path: pathlib.Path) -> str:
    """Record path's sha256 in its folder's SHA256SUMS (written atomically); returns the digest."""
    from gacgn.core.files import write_text_atomic

    path = pathlib.Path(path)
    sums = read_checksums(path.parent)
    sums[path.name] = sha256_of(path)
    write_text_atomic(path.parent / CHECKSUMS, "".join(f"{d}  {n}\n" for n, d in sorted(sums.items())))
    return sums[path.name]


def verified_weights(path: pathlib.Path) -> pathlib.Path:
    """path, after checking its sha256 against its folder's SHA256SUMS; raises ModelIntegrityError naming the file
    when it differs, or when a bundled file (in WEIGHTS_DIR) has no pin."""
    path = pathlib.Path(path)
    expected = read_checksums(path.parent).get(path.name)
    if expected is None:
        if path.parent.resolve() == WEIGHTS_DIR.resolve():
            raise ModelIntegrityError(f"{path}: a bundled model with no sha256 in {WEIGHTS_DIR / CHECKSUMS}")
        return path
    actual = sha256_of(path)
    if actual != expected:
        raise ModelIntegrityError(f"{path}: sha256 {actual} does not match the pinned {expected} ({path.parent / CHECKSUMS}); "
                                  "the file was changed or damaged")
    return path


def bundled_weights(name: str, folder: pathlib.Path | None = None) -> pathlib.Path | None:
    """Path of weights `name`.pt in folder (default: the package's), verified (verified_weights), or None when absent."""
    path = (folder or WEIGHTS_DIR) / f"{name}.pt"
    return verified_weights(path) if path.exists() else None
