"""The one home of the bundled models: where their weights and model cards live, their checksums, and loading them.

Weights files are written by `gacgn-train` (a dict with "config" and "state_dict", read with
torch.load(weights_only=True)); each has a model card `<name>.md` beside it in gacgn/weights/.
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


def bundled_weights(name: str, folder: pathlib.Path | None = None) -> pathlib.Path | None:
    """Path of weights `name`.pt in folder (default: the package's), or None when absent."""
    path = (folder or WEIGHTS_DIR) / f"{name}.pt"
    return path if path.exists() else None
