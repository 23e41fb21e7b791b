"""The one training loop of both networks: Adam, a cosine learning rate over a step and time budget,
periodic validation, metrics.jsonl, atomic checkpoints and resume.

A task gives the loop two functions: `step_losses(model, rng, device)` draws a batch and returns its
loss parts (a dict with "total", the one minimised), and `validate(model, device)` returns metrics
for the periodic validation records. Everything a run writes lives in its `out` folder:
checkpoint.pt (model, optimizer, step, elapsed seconds) and metrics.jsonl (one record per step).
"""

from __future__ import annotations

import json
import math
import pathlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from gacgn.core.files import append_jsonl, atomic_path, read_jsonl, write_text_atomic
from gacgn.training.distributed import SINGLE, World


@dataclass(frozen=True)
class LoopConfig:
    """Budget and cadence of a run. Whichever of max_steps and minutes runs out first ends it."""

    max_steps: int
    minutes: float
    learning_rate: float
    validate_every: int
    checkpoint_every: int
    seed: int
    clip_norm: float | None = None
    """Largest gradient norm (None: no clipping)."""
    desc: str = "train"
    """The progress bar's label."""
    global_batchnorm: bool = True
    """On several processes: BatchNorm statistics of the global batch (World.wrap)."""


def training_device(world: World = SINGLE) -> torch.device:
    """A process's device: its local GPU where CUDA is present, else the CPU."""
    return torch.device("cuda", world.local_rank) if torch.cuda.is_available() else torch.device("cpu")


def resume(path: pathlib.Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, device: torch.device) -> tuple[int, float]:
    """Load model and optimizer state from a checkpoint when there is one; returns (step, elapsed seconds)."""
    if not path.exists():
        return 0, 0.0
    ckpt = torch.load(path, map_location=device, weights_only=True)
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    return int(ckpt["step"]), float(ckpt["elapsed"])


def set_cosine_lr(optimizer: torch.optim.Optimizer, base: float, progress: float) -> float:
    """Cosine decay over the budget (progress in [0, 1]: the larger of the time and step fractions used),
    floored at 2 % of base; returns the rate."""
    lr = max(base * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))), 0.02 * base)
    for group in optimizer.param_groups:
        group["lr"] = lr
    return lr


def save_checkpoint(path: pathlib.Path, model, optimizer, step: int, elapsed: float) -> None:
    with atomic_path(path) as tmp:
        torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step, "elapsed": elapsed}, tmp)


def run(
    model: torch.nn.Module,
    out: pathlib.Path,
    config: LoopConfig,
    step_losses: Callable[[torch.nn.Module, np.random.Generator, torch.device], dict[str, torch.Tensor]],
    validate: Callable[[torch.nn.Module, torch.device], dict] | None,
    device: torch.device,
    start_fresh: Callable[[torch.nn.Module], object] | None = None,
    progress: bool = True,
    world: World = SINGLE,
) -> tuple[int, float]:
    """Train `model` (on `device`) in `out`, resuming from out/checkpoint.pt; `start_fresh(model)` runs when there
    is no checkpoint (e.g. to copy weights in). Returns (steps done, t_start): time.perf_counter() - t_start is
    the run's training time, resumed runs included.

    On several processes (`world`, gacgn.training.distributed) every process runs the loop with the same
    per-step generator; step_losses gets the module to call (DistributedDataParallel around `model`) and
    computes its process's share of the step's global batch; rank 0 alone logs, validates (on `model` itself)
    and writes; its clock is every process's, so all stop at the same step."""
    from tqdm import tqdm

    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    ckpt_path = out / "checkpoint.pt"
    step, elapsed = resume(ckpt_path, model, optimizer, device)
    if step == 0 and start_fresh is not None:
        start_fresh(model)
    stepped = world.wrap(model, device, config.global_batchnorm)
    budget = config.minutes * 60.0
    metrics_path = out / "metrics.jsonl"
    if world.is_main:
        _truncate_metrics(metrics_path, step)
    bar = tqdm(total=config.max_steps, initial=step, desc=config.desc, disable=not (progress and world.is_main))
    t_start = time.perf_counter() - elapsed
    while step < config.max_steps:
        seconds = world.agree(time.perf_counter() - t_start)
        if seconds >= budget:
            break
        lr = set_cosine_lr(optimizer, config.learning_rate, max(seconds / budget, step / config.max_steps))
        # Per step: a resumed run draws the batches, augmentations and dropout masks an uninterrupted one does.
        rng = np.random.default_rng([config.seed, step])
        torch.manual_seed(int(rng.integers(2**62)))
        parts = step_losses(stepped, rng, device)
        optimizer.zero_grad()
        parts["total"].backward()
        if config.clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.clip_norm)
        optimizer.step()
        step += 1
        logged = world.average(parts)
        bar.update(1)
        bar.set_postfix(loss=f"{logged['total']:.3f}")
        if not world.is_main:
            continue
        record = {"step": step, "seconds": round(time.perf_counter() - t_start, 1), "lr": lr, **logged}
        if step % config.validate_every == 0 and validate is not None:
            record["val"] = validate(model, device)
        append_jsonl(metrics_path, [record])
        if step % config.checkpoint_every == 0:
            save_checkpoint(ckpt_path, model, optimizer, step, time.perf_counter() - t_start)
    bar.close()
    if world.is_main:
        save_checkpoint(ckpt_path, model, optimizer, step, time.perf_counter() - t_start)
    return step, t_start


def _truncate_metrics(path: pathlib.Path, step: int) -> None:
    """Keep the metrics records up to the checkpoint's `step` (a killed run wrote some beyond it, which the resumed
    run writes again) and drop torn lines, so that a resumed run's metrics.jsonl is an uninterrupted run's."""
    if not path.exists():
        return
    kept = [r for r in read_jsonl(path) if r.get("step", 0) <= step]
    write_text_atomic(path, "".join(json.dumps(r) + "\n" for r in kept))
