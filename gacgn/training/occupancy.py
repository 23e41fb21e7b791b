"""Training and validation of the occupancy network on a generated dataset's occupancy labels.

Per sample: the scene cloud in the viewing frame (gacgn.core.pointcloud.viewing_frame from the camera,
with a random roll about the viewing axis as augmentation, since any roll is used at run time),
Gaussian jitter, and `queries_per_sample` of the labelled query points. Loss: BCE on occupancy.
Validation: IoU and accuracy at the threshold, overall and on occluded query points alone (those
the camera did not see as free space: behind surfaces or inside objects); the threshold kept with
the weights maximises validation IoU.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from gacgn.core.files import write_text_atomic
from gacgn.core.pointcloud import FreeSpaceIndex, viewing_frame
from gacgn.data.samples import load_sample, sample_paths
from gacgn.nets.occupancy_network import ConvOccupancyNetwork, OccupancyConfig
from gacgn.training.distributed import SINGLE, World
from gacgn.training.grasp import plot_losses
from gacgn.training.loop import LoopConfig, run, training_device

THRESHOLDS = np.round(np.arange(0.1, 0.95, 0.05), 2)


@dataclass(frozen=True)
class OccupancyTrainConfig:
    batch_size: int = 4
    learning_rate: float = 1e-3
    minutes: float = 60.0
    max_steps: int = 100_000
    input_points: int = 10_000
    queries_per_sample: int = 2048
    jitter: float = 0.001
    seed: int = 0
    checkpoint_every: int = 200
    validate_every: int = 500
    val_samples: int = 30

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def prepare(path: pathlib.Path, config: OccupancyTrainConfig, model_config: OccupancyConfig, rng: np.random.Generator, augment: bool, all_queries: bool = False) -> dict:
    """Normalised points (P, 3), queries (Q, 3), occupancy (Q,), occluded (Q,) of one sample."""
    s = load_sample(path)
    R = viewing_frame(s.points.astype(np.float64), np.zeros(3))
    if augment:
        a = rng.uniform(-np.pi, np.pi)
        R = R @ np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    pts = s.points.astype(np.float64) @ R
    centre = pts.mean(axis=0)
    keep = rng.choice(len(pts), config.input_points, replace=len(pts) < config.input_points)
    pts = pts[keep]
    if augment:
        pts = pts + rng.normal(0.0, config.jitter, pts.shape)
    q_idx = np.arange(len(s.occupancy)) if all_queries else rng.choice(len(s.occupancy), config.queries_per_sample, replace=False)
    queries = s.occupancy_points[q_idx].astype(np.float64) @ R
    occluded = ~FreeSpaceIndex(s.points, np.zeros(3)).is_free(s.occupancy_points[q_idx]) if all_queries else np.zeros(len(q_idx), bool)
    half = 0.5 * model_config.extent
    return {
        "points": ((pts - centre) / half).astype(np.float32),
        "queries": ((queries - centre) / half).astype(np.float32),
        "occupancy": s.occupancy[q_idx].astype(np.float32),
        "occluded": occluded,
    }


@torch.no_grad()
def validate(model: ConvOccupancyNetwork, paths: list[pathlib.Path], config: OccupancyTrainConfig, device: torch.device, threshold: float | None = None) -> dict:
    """IoU / accuracy overall and on occluded queries; with threshold None, also the IoU-best threshold."""
    model.eval()
    rng = np.random.default_rng(7)
    probs, labels, occluded = [], [], []
    for path in paths:
        item = prepare(path, config, model.config, rng, augment=False, all_queries=True)
        logits = model(torch.from_numpy(item["points"])[None].to(device), torch.from_numpy(item["queries"])[None].to(device))
        probs.append(torch.sigmoid(logits[0]).cpu().numpy())
        labels.append(item["occupancy"] > 0.5)
        occluded.append(item["occluded"])
    model.train()
    p, y, o = np.concatenate(probs), np.concatenate(labels), np.concatenate(occluded)

    def iou(t: float, m: np.ndarray) -> float:
        pred = p[m] >= t
        union = (pred | y[m]).sum()
        return float((pred & y[m]).sum() / union) if union else float("nan")

    everything = np.ones(len(p), bool)
    if threshold is None:
        threshold = float(max(THRESHOLDS, key=lambda t: iou(t, everything)))
    return {
        "samples": len(paths),
        "threshold": threshold,
        "iou": iou(threshold, everything),
        "accuracy": float(((p >= threshold) == y).mean()),
        "iou_occluded": iou(threshold, o),
        "accuracy_occluded": float(((p[o] >= threshold) == y[o]).mean()) if o.any() else float("nan"),
        "occupied_fraction": float(y.mean()),
    }


def train(data: pathlib.Path, out: pathlib.Path, model_config: OccupancyConfig = OccupancyConfig(), config: OccupancyTrainConfig = OccupancyTrainConfig(),
          progress: bool = True, world: World = SINGLE) -> dict:
    """Train (or resume) and write metrics.jsonl, loss.png, weights.pt (with the threshold), validation.json.

    On several processes (`world`) each computes its share of every global batch (config.batch_size, a multiple
    of world.size); rank 0 writes and returns the summary, the others return {}."""
    out.mkdir(parents=True, exist_ok=True)
    world.shard(config.batch_size)
    torch.manual_seed(config.seed)
    device = training_device(world)
    train_paths, val_paths = sample_paths(data, "train"), sample_paths(data, "val")
    if not train_paths:
        raise ValueError(f"{data} has no training samples (samples/train/*.npz)")
    model = ConvOccupancyNetwork(model_config).to(device)

    def step_losses(model: ConvOccupancyNetwork, rng: np.random.Generator, device: torch.device) -> dict[str, torch.Tensor]:
        picks = rng.choice(len(train_paths), config.batch_size)
        streams = rng.spawn(config.batch_size)  # one generator per sample: a process draws only its share
        items = [prepare(train_paths[picks[j]], config, model_config, streams[j], augment=True) for j in world.shard(config.batch_size)]
        pts = torch.from_numpy(np.stack([it["points"] for it in items])).to(device)
        q = torch.from_numpy(np.stack([it["queries"] for it in items])).to(device)
        y = torch.from_numpy(np.stack([it["occupancy"] for it in items])).to(device)
        return {"total": world.mean(F.binary_cross_entropy_with_logits(model(pts, q), y, reduction="none"))}

    loop = LoopConfig(config.max_steps, config.minutes, config.learning_rate, config.validate_every, config.checkpoint_every,
                      config.seed, desc="train occupancy")
    periodic = (lambda m, d: validate(m, val_paths[: config.val_samples], config, d)) if val_paths else None
    step, t_start = run(model, out, loop, step_losses, periodic, device, progress=progress, world=world)
    if not world.is_main:
        return {}
    val = validate(model, val_paths, config, device) if val_paths else {"threshold": 0.5}
    test_paths = sample_paths(data, "test")
    test = validate(model, test_paths, config, device, threshold=val["threshold"]) if test_paths else {}
    torch.save({"config": model_config.as_dict(), "state_dict": model.state_dict(), "threshold": val["threshold"]}, out / "weights.pt")
    summary = {"steps": step, "minutes": round((time.perf_counter() - t_start) / 60, 1), "val": val, "test": test,
               "train_config": config.as_dict(), "processes": world.size}
    write_text_atomic(out / "validation.json", json.dumps(summary, indent=2))
    plot_losses(out / "metrics.jsonl", out / "loss.png", ("total",), ("iou", "iou_occluded", "accuracy"))
    return summary
