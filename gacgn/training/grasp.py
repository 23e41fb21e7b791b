"""Training and validation of the GACGN grasp network on a generated dataset.

Per sample (camera frame): augmentation (a roll about the optical axis, which keeps what the camera
sees consistent with a single view; Gaussian jitter; point dropout), the network's sampling and
grouping, and the labels of the num_contacts prediction points: positive, baseline, width, and
finger depth per approach bin (re-binned from the dataset's world-frame bins to the network's).

Losses: confidence BCE averaged over the top-k hardest points (Contact-GraspNet), its target on a positive
quality_floor + (1 - quality_floor) x the label's quality (TrainConfig.quality_target) or 1, 0 elsewhere; the
hardest points are those furthest from their target in KL (the BCE less the target's own entropy, which a soft
target cannot get below: ranked by plain BCE, mid-quality positives would fill the top-k and the negatives that
matter would get no gradient); on positives,
1 - cos for the baseline, cross-entropy against two-hot width bins (smooth L1 in cm for networks
with one regressed width), multi-label BCE over the approach bins, smooth L1 (in cm) for the depth
of each valid bin.

A run can start from another run's weights (`init_from`): every tensor whose name and shape match
is copied, the rest (e.g. a head whose outputs changed) starts fresh; the optimizer and schedule
start fresh too.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from gacgn.core.files import read_jsonl, write_text_atomic
from gacgn.core.grippers import PRESETS
from gacgn.core.transforms import approach_directions
from gacgn.data.labels import rebin_approaches
from gacgn.data.samples import load_sample, sample_paths
from gacgn.nets.grasp_network import (
    FIT_THRESHOLD,
    GACGN,
    NetworkConfig,
    camera_approaches,
    collate_groupings,
    group_cloud,
    width_targets,
    widths_for_range,
)
from gacgn.planning.planner import PlanOptions
from gacgn.training.distributed import SINGLE, World
from gacgn.training.loop import LoopConfig, run, training_device


@dataclass(frozen=True)
class TrainConfig:
    """Training settings."""

    batch_size: int = 2
    learning_rate: float = 1e-3
    minutes: float = 90.0
    """Wall-clock budget; training stops at max_steps or here, whichever comes first."""
    max_steps: int = 100_000
    topk_negatives: int = 512
    jitter: float = 0.001
    dropout: float = 0.2
    """Up to this fraction of points is dropped (and refilled by duplicates)."""
    roll: bool = True
    label_filter: str = ""
    """"panda": keep only labels the Panda hand can execute (w <= 0.075 m, depth <= 0.046 m per bin)."""
    quality_target: bool = True
    """The confidence learns each positive's label quality (gacgn.data.labels: pad support and alignment) as a soft
    target, so the ranking prefers well-supported, aligned grasps; False: 1 for every positive (the bundled models)."""
    quality_floor: float = 0.5
    """With quality_target: a positive's target is quality_floor + (1 - quality_floor) x its quality, so every label
    grasp (even of quality 0, which holds 65 % of the time in the physics check) ranks above points with no grasp."""
    seed: int = 0
    checkpoint_every: int = 200
    validate_every: int = 600
    val_samples: int = 40
    init_from: str = ""
    """Weights or checkpoint file to start a new run from (matching tensors only); ignored on resume."""
    global_batchnorm: bool = True
    """On several processes: BatchNorm statistics over the global batch, so that the run is one process's (one
    collective per layer each way); False: each process's own share's (plain DDP, faster where the processes share
    cores, see the README)."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def restrict_to_gripper(widths: np.ndarray, depths: np.ndarray, max_width: float, finger_depth: float) -> np.ndarray:
    """depths (n, K) with bins the gripper cannot execute set to NaN (rows too wide: all NaN)."""
    out = np.where(depths <= finger_depth, depths, np.nan)
    out[widths > max_width] = np.nan
    return out


@dataclass
class Batch:
    xyz: torch.Tensor
    grouping: object
    positive: torch.Tensor
    baseline: torch.Tensor
    width: torch.Tensor
    depth: torch.Tensor
    valid_bins: torch.Tensor
    segmentation: torch.Tensor
    quality: torch.Tensor | None = None
    """(B, C) the confidence's target on positives (their label quality); None: 1."""


def prepare_sample(path: pathlib.Path, net: NetworkConfig, train: TrainConfig, rng: np.random.Generator, augment: bool) -> dict:
    """Numpy arrays of one sample ready for the network (see the module docstring)."""
    s = load_sample(path)
    xyz = s.points.astype(np.float64)
    positive, b, w, d = s.dense_grasp_labels()
    q = s.dense_quality() if train.quality_target else positive.astype(np.float32)
    seg = s.segmentation.astype(np.int64)
    K = net.num_approach_bins
    # Label bins are around the world-frame baseline (orthonormal_basis); express them in the camera frame.
    R_wc = s.T_world_camera[:3, :3]
    label_approaches = np.zeros((len(xyz), K, 3))
    if positive.any():
        label_approaches[positive] = approach_directions(b[positive] @ R_wc.T, d.shape[1]) @ R_wc
    R = np.eye(3)
    if augment and train.roll:
        angle = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    xyz = xyz @ R.T
    b = b @ R.T
    label_approaches = label_approaches @ R.T
    if augment:
        xyz = xyz + np.clip(rng.normal(0.0, train.jitter, xyz.shape), -3 * train.jitter, 3 * train.jitter)
    n = net.num_points
    keep = np.arange(len(xyz))
    if augment and train.dropout > 0:
        keep = rng.permutation(len(xyz))[: int(len(xyz) * (1.0 - rng.uniform(0.0, train.dropout)))]
    if len(keep) >= n:
        keep = rng.choice(keep, n, replace=False)
    else:
        keep = np.concatenate([keep, rng.choice(keep, n - len(keep))])
    xyz, positive, b, w, d, q, seg, label_approaches = (a[keep] for a in (xyz, positive, b, w, d, q, seg, label_approaches))
    centres, groups = group_cloud(xyz.astype(np.float32), net, seed=int(rng.integers(2**31)))
    c = centres[0]
    pos, bc, wc = positive[c], b[c], w[c]
    dc = np.full((len(c), K), np.nan, np.float32)
    if pos.any():
        dc[pos] = rebin_approaches(d[c][pos], label_approaches[c][pos], camera_approaches(bc[pos], K))
        if train.label_filter:
            g = PRESETS[train.label_filter]
            dc[pos] = restrict_to_gripper(wc[pos], dc[pos], g.max_width - 0.005, g.finger_depth)
            pos = pos & np.isfinite(dc).any(axis=1)
    return {
        "xyz": xyz.astype(np.float32),
        "grouping": (centres, groups),
        "positive": pos,
        "baseline": bc.astype(np.float32),
        "width": wc.astype(np.float32),
        "depth": np.nan_to_num(dc, nan=0.0).astype(np.float32),
        "valid_bins": np.isfinite(dc),
        "segmentation": seg[c],
        "quality": np.where(pos, q[c], 0.0).astype(np.float32),
    }


def collate(items: list[dict]) -> Batch:
    stack = lambda k: torch.from_numpy(np.stack([it[k] for it in items]))  # noqa: E731
    return Batch(
        xyz=stack("xyz"),
        grouping=collate_groupings([it["grouping"] for it in items]),
        positive=stack("positive"),
        baseline=stack("baseline"),
        width=stack("width"),
        depth=stack("depth"),
        valid_bins=stack("valid_bins"),
        segmentation=stack("segmentation"),
        quality=stack("quality") if all("quality" in it for it in items) else None,
    )


def confidence_targets(positive: torch.Tensor, quality: torch.Tensor | None, floor: float) -> torch.Tensor:
    """(B, C) the confidence's target: 0 off the labels; on a positive 1, or floor + (1 - floor) x quality."""
    if quality is None:
        return positive.float()
    return positive.float() * (floor + (1.0 - floor) * quality.to(positive.device))


def batch_mean(values: torch.Tensor) -> torch.Tensor:
    """The mean of `values` (any shape); 0 (still part of the graph) where it is empty."""
    return values.sum() / max(values.numel(), 1)


def confidence_loss(logit: torch.Tensor, target: torch.Tensor, topk: int, mean: Callable[[torch.Tensor], torch.Tensor] = batch_mean) -> torch.Tensor:
    """Mean over the top-k hardest points plus the mean over all, of the KL divergence between Bernoulli(target) and
    Bernoulli(sigmoid(logit)) (B, C): the BCE less the target's entropy, so that a soft target's irreducible loss
    does not count as hardness. Its gradient is the BCE's."""
    bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    t = target.clamp(1e-6, 1.0 - 1e-6)
    entropy = -(t * t.log() + (1.0 - t) * (1.0 - t).log())
    kl = bce - torch.where((target > 0) & (target < 1), entropy, torch.zeros_like(entropy))
    return mean(kl.topk(min(topk, kl.shape[1]), dim=1).values) + mean(kl)


def losses(out: dict[str, torch.Tensor], batch: Batch, topk: int, edges: tuple[float, ...] = (),
           quality_floor: float = TrainConfig.quality_floor,
           mean: Callable[[torch.Tensor], torch.Tensor] = batch_mean) -> dict[str, torch.Tensor]:
    """The training losses (scalars); edges: the network's width bins (NetworkConfig.width_edges). mean: how a
    term averages its values (batch_mean; on several processes World.mean, the global batch's mean, so every
    process calls it for every term, positives or not)."""
    pos = batch.positive
    conf = confidence_loss(out["confidence_logit"], confidence_targets(pos, batch.quality, quality_floor), topk, mean)
    cos = (out["baseline"][pos] * batch.baseline[pos]).sum(dim=1)
    baseline = mean(1.0 - cos)
    if "width_logit" in out:
        target = width_targets(batch.width[pos], edges)
        width = mean(-(target * F.log_softmax(out["width_logit"][pos], dim=1)).sum(dim=1))
    else:
        width = mean(F.smooth_l1_loss(out["width"][pos] / 0.01, batch.width[pos] / 0.01, reduction="none"))
    approach = mean(F.binary_cross_entropy_with_logits(out["approach_logit"][pos], batch.valid_bins[pos].float(), reduction="none"))
    valid = batch.valid_bins[pos]
    depth = mean(F.smooth_l1_loss(out["depth"][pos][valid] / 0.01, batch.depth[pos][valid] / 0.01, reduction="none"))
    total = conf + baseline + 0.5 * width + approach + 0.5 * depth
    return {"total": total, "confidence": conf, "baseline": baseline, "width": width, "approach": approach, "depth": depth}


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the precision-recall curve (step-wise), labels bool."""
    if labels.sum() == 0:
        return float("nan")
    order = np.argsort(-scores)
    hits = labels[order]
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(hits) + 1)
    return float((precision * hits).sum() / hits.sum())


@torch.no_grad()
def validate(model: GACGN, paths: list[pathlib.Path], net: NetworkConfig, train: TrainConfig, device: torch.device, top_k: int = 50) -> dict:
    """Metrics on held-out samples: contact AP, top-k precision overall and on each visible object
    (share of the top-k contacts of an object that are label positives, i.e. within 1 cm of a label
    contact), the baseline's cosine to the label's, width and depth MAE and approach top-1 accuracy
    end to end (cylinders around the predicted baseline) and given the label's baseline (a point
    often has several valid baselines, each with its own width), and the Panda's width question end
    to end (network.widths_for_range over [0, max_width - the planner's margin]): precision and
    recall of "fits" against the label widths; top-k quality: the mean label quality of the top-k
    contacts (0 where a contact is no label positive; gacgn.data.labels' pad support x alignment),
    whether or not the run learned the quality."""
    model.eval()
    train = dataclasses.replace(train, quality_target=True)
    qualities = []
    panda_high = PRESETS["panda"].max_width - PlanOptions().width_margin
    fit_counts = np.zeros(3)  # predicted and true, predicted, true
    rng = np.random.default_rng(12345)
    aps, precisions, object_precisions = [], [], []
    errors: dict[str, list] = {k: [] for k in ("width", "depth", "top1", "width_given_b", "depth_given_b", "top1_given_b", "baseline_cos")}
    for path in paths:
        item = prepare_sample(path, net, train, rng, augment=False)
        batch = collate([item])
        xyz, grouping = batch.xyz.to(device), batch.grouping.to(device)
        out = model(xyz, grouping)
        score = torch.sigmoid(out["confidence_logit"][0]).cpu().numpy()
        pos = item["positive"]
        aps.append(average_precision(score, pos))
        precisions.append(pos[np.argsort(-score)[:top_k]].mean())
        qualities.append(item["quality"][np.argsort(-score)[:top_k]].mean())
        for obj in np.unique(item["segmentation"]):
            on = np.flatnonzero(item["segmentation"] == obj)
            if obj == 0 or len(on) < top_k or not pos[on].any():
                continue
            object_precisions.append(pos[on[np.argsort(-score[on])[:top_k]]].mean())
        if not pos.any():
            continue
        # End to end (cylinders around the predicted baseline) and given the label's baseline.
        given = model(xyz, grouping, teacher=(batch.baseline.to(device), batch.positive.to(device)))
        valid = item["valid_bins"][pos]
        for suffix, result in (("", out), ("_given_b", given)):
            w = result["width"][0].cpu().numpy()[pos]
            errors["width" + suffix].append(np.abs(w - item["width"][pos]))
            d = result["depth"][0].cpu().numpy()[pos]
            errors["depth" + suffix].append(np.abs(d - item["depth"][pos])[valid])
            best = result["approach_logit"][0].cpu().numpy()[pos].argmax(axis=1)
            errors["top1" + suffix].append(valid[np.arange(len(best)), best])
        errors["baseline_cos"].append((out["baseline"][0].cpu().numpy()[pos] * item["baseline"][pos]).sum(axis=1))
        prob = torch.softmax(out["width_logit"][0], dim=-1).cpu().numpy()[pos] if "width_logit" in out else None
        _, fit = widths_for_range(out["width"][0].cpu().numpy()[pos], prob, net.width_edges, 0.0, panda_high)
        predicted, true = fit >= FIT_THRESHOLD, item["width"][pos] <= panda_high
        fit_counts += [(predicted & true).sum(), predicted.sum(), true.sum()]
    model.train()
    mean = lambda k: float(np.concatenate(errors[k]).mean()) if errors[k] else float("nan")  # noqa: E731
    return {
        "samples": len(paths),
        "contact_ap": float(np.nanmean(aps)) if aps else float("nan"),
        f"top{top_k}_precision": float(np.mean(precisions)) if precisions else float("nan"),
        f"object_top{top_k}_precision": float(np.mean(object_precisions)) if object_precisions else float("nan"),
        f"top{top_k}_quality": float(np.mean(qualities)) if qualities else float("nan"),
        "baseline_cos_median": float(np.median(np.concatenate(errors["baseline_cos"]))) if errors["baseline_cos"] else float("nan"),
        "width_mae_m": mean("width"),
        "depth_mae_m": mean("depth"),
        "approach_top1_accuracy": mean("top1"),
        "width_mae_given_baseline_m": mean("width_given_b"),
        "depth_mae_given_baseline_m": mean("depth_given_b"),
        "approach_top1_given_baseline": mean("top1_given_b"),
        "panda_fit_precision": float(fit_counts[0] / fit_counts[1]) if fit_counts[1] else float("nan"),
        "panda_fit_recall": float(fit_counts[0] / fit_counts[2]) if fit_counts[2] else float("nan"),
    }


def train(data: pathlib.Path, out: pathlib.Path, net: NetworkConfig = NetworkConfig(), config: TrainConfig = TrainConfig(),
          progress: bool = True, world: World = SINGLE) -> dict:
    """Train (or resume from out/checkpoint.pt) and write out/metrics.jsonl, out/loss.png, out/weights.pt, out/validation.json.

    On several processes (`world`) each computes its share of every global batch of config.batch_size samples
    (a multiple of world.size); rank 0 writes and returns the summary, the others return {}."""
    out.mkdir(parents=True, exist_ok=True)
    world.shard(config.batch_size)
    torch.manual_seed(config.seed)
    device = training_device(world)
    train_paths = sample_paths(data, "train")
    val_paths = sample_paths(data, "val")[: config.val_samples]
    if not train_paths:
        raise ValueError(f"{data} has no training samples (samples/train/*.npz)")
    model = GACGN(net).to(device)

    def step_losses(model: GACGN, rng: np.random.Generator, device: torch.device) -> dict[str, torch.Tensor]:
        picks = rng.choice(len(train_paths), config.batch_size)
        streams = rng.spawn(config.batch_size)  # one generator per sample: a process draws only its share
        batch = collate([prepare_sample(train_paths[picks[j]], net, config, streams[j], augment=True) for j in world.shard(config.batch_size)])
        # Pool the cylinders around the label baseline where there is one, the prediction elsewhere.
        teacher = (batch.baseline.to(device), batch.positive.to(device))
        result = model(batch.xyz.to(device), batch.grouping.to(device), teacher=teacher)
        return losses(result, _to(batch, device), config.topk_negatives, net.width_edges, config.quality_floor, world.mean)

    loop = LoopConfig(config.max_steps, config.minutes, config.learning_rate, config.validate_every, config.checkpoint_every,
                      config.seed, clip_norm=10.0, desc="train grasp", global_batchnorm=config.global_batchnorm)
    init = (lambda m: _start_from(pathlib.Path(config.init_from), m, out, world.is_main)) if config.init_from else None
    step, t_start = run(model, out, loop, step_losses, (lambda m, d: validate(m, val_paths, net, config, d)) if val_paths else None,
                        device, start_fresh=init, progress=progress, world=world)
    if not world.is_main:
        return {}
    torch.save({"config": net.as_dict(), "state_dict": model.state_dict()}, out / "weights.pt")
    val = validate(model, sample_paths(data, "val"), net, config, device) if sample_paths(data, "val") else {}
    test = validate(model, sample_paths(data, "test"), net, config, device) if sample_paths(data, "test") else {}
    summary = {"steps": step, "minutes": round((time.perf_counter() - t_start) / 60, 1), "val": val, "test": test,
               "train_config": config.as_dict(), "processes": world.size}
    if (out / "init_from.json").exists():
        summary["init_from_sha256"] = json.loads((out / "init_from.json").read_text())["sha256"]
    write_text_atomic(out / "validation.json", json.dumps(summary, indent=2))
    plot_losses(out / "metrics.jsonl", out / "loss.png")
    return summary


def _start_from(path: pathlib.Path, model: GACGN, out: pathlib.Path, record: bool = True) -> None:
    """initialise_from, recording (where `record`: rank 0) the starting file's sha256 in out/init_from.json (the file
    may be replaced later, e.g. when a fine-tuned model is bundled over the weights it started from)."""
    from gacgn.nets.weights import sha256_of

    initialise_from(path, model)
    if not record:
        return
    write_text_atomic(out / "init_from.json", json.dumps({"path": str(path), "sha256": sha256_of(path)}))


def _to(batch: Batch, device: torch.device) -> Batch:
    return Batch(
        batch.xyz.to(device), batch.grouping, batch.positive.to(device), batch.baseline.to(device), batch.width.to(device),
        batch.depth.to(device), batch.valid_bins.to(device), batch.segmentation.to(device),
        None if batch.quality is None else batch.quality.to(device),
    )


def initialise_from(path: pathlib.Path, model: torch.nn.Module) -> list[str]:
    """Copy into model every tensor of a weights file (gacgn-train's weights.pt or a bundled .pt) or a
    checkpoint whose name and shape match; returns the names left as initialised."""
    if not path.is_file():
        raise FileNotFoundError(f"init_from: no weights file at {path}")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    source = blob.get("state_dict", blob.get("model"))
    if source is None:
        raise ValueError(f"init_from: {path} holds neither 'state_dict' nor 'model'")
    own = model.state_dict()
    matched = {k: v for k, v in source.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(matched, strict=False)
    return sorted(set(own) - set(matched))


GRASP_LOSSES = ("total", "confidence", "baseline", "width", "approach", "depth")
GRASP_VALIDATION = ("contact_ap", "top50_precision", "object_top50_precision", "approach_top1_accuracy")


def plot_losses(
    metrics_path: pathlib.Path, out: pathlib.Path, loss_keys=GRASP_LOSSES, val_keys=GRASP_VALIDATION
) -> None:
    """Loss curves (smoothed) and validation metrics from metrics.jsonl."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_jsonl(metrics_path)
    if not rows:
        return
    steps = np.array([r["step"] for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for key in loss_keys:
        values = np.array([r[key] for r in rows])
        window = max(1, len(values) // 50)
        smooth = np.convolve(values, np.ones(window) / window, mode="valid")
        axes[0].plot(steps[window - 1 :], smooth, label=key)
    axes[0].set(xlabel="step", ylabel="loss", yscale="log", title="training losses")
    axes[0].legend()
    val = [(r["step"], r["val"]) for r in rows if "val" in r]
    if val:
        for key in val_keys:
            axes[1].plot([s for s, _ in val], [v[key] for _, v in val], "o-", label=key)
        axes[1].set(xlabel="step", title="validation", ylim=(0, 1))
        axes[1].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)
