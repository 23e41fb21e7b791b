"""Data-parallel training over several processes (torch.distributed: gloo on CPUs, NCCL on GPUs).

A run on N processes is the run on one process with the same global batch, up to floating-point summation
order: every process draws the same global batch (the loop's per-step generator, one child generator per
sample) and computes its share of it (`World.shard`); DistributedDataParallel averages the gradients; and the
three things a batch couples across its samples are made global:

- BatchNorm statistics (unless the run asks for local ones): `GlobalBatchNorm1d` normalises with the mean and
  variance of the whole global batch (torch's SyncBatchNorm refuses CPU tensors, so this one is written from one
  differentiable all-reduce of each process's count, sum and centred sum of squares, whose backward is the
  all-reduce of the gradients);
- dropout masks: `ShardedDropout` draws the global batch's mask, as one process would, and keeps its rows;
- means over a batch of varying size (the positives' losses): `World.mean` divides by the global count.

Every collective of these runs on a process group of its own, so that their order never interleaves with
DDP's gradient buckets. Only rank 0 writes (metrics, checkpoints, weights) and validates; the others wait at
their next collective. The time budget is rank 0's clock (`World.agree`), so that every process sees the
same learning rate and stops at the same step.

Launch: `gacgn-train grasp ... --nproc N` spawns N local processes (`launch`); under `torchrun` the
processes come from its environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT).
"""

from __future__ import annotations

import datetime
import os
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

TIMEOUT = datetime.timedelta(minutes=60)
"""Longest a process waits at a collective: rank 0's periodic validation runs while the others wait."""


@dataclass(frozen=True)
class World:
    """The processes of a run: this one's rank among `size`, its local rank on its machine, and the process
    group of the statistics collectives (None on one process)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    group: Any = None

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes and validates."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def shard(self, count: int, field: str = "batch_size") -> range:
        """The indices of a global batch of `count` samples this process computes (equal shares; raises
        ValueError naming `field` where count is not a multiple of the world size)."""
        if count % self.size:
            raise ValueError(f"{field} {count} is not a multiple of the {self.size} training processes")
        share = count // self.size
        return range(self.rank * share, (self.rank + 1) * share)

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The mean of `values` (any shape) over the global batch, as this process's share of a loss that DDP's
        gradient average turns into it: sum(values) x size / (the count over all processes). 0 (still part of the
        graph) where no process has any value. Every process must call it, in the same order."""
        count = torch.tensor(float(values.numel()), dtype=torch.float64)
        if self.distributed:
            dist.all_reduce(count, group=self.group)
        return values.sum() * (self.size / max(float(count), 1.0))

    def average(self, parts: dict[str, torch.Tensor]) -> dict[str, float]:
        """Loss parts (this process's shares, see `mean`) as one process would log them: their average over the
        processes."""
        values = torch.stack([v.detach().double().reshape(()) for v in parts.values()])
        if self.distributed:
            dist.all_reduce(values, group=self.group)
            values = values / self.size
        return {k: float(v) for k, v in zip(parts, values, strict=True)}

    def agree(self, value: float) -> float:
        """Rank 0's `value` on every process (e.g. the elapsed seconds that set the learning rate and the stop)."""
        if not self.distributed:
            return value
        t = torch.tensor([value if self.is_main else 0.0], dtype=torch.float64)
        dist.broadcast(t, src=0, group=self.group)
        return float(t[0])

    def wrap(self, model: nn.Module, device: torch.device, global_batchnorm: bool = True) -> nn.Module:
        """The module a training step calls: on one process `model` itself; on several, its dropouts (and, with
        global_batchnorm, its BatchNorms) made global (in place: the state dict keeps its names) inside
        DistributedDataParallel. Without global_batchnorm each process normalises with its own share's statistics
        (plain DDP): no collective per layer, but not one process's result."""
        if not self.distributed:
            return model
        globalise(model, self, global_batchnorm)
        ids = [device.index] if device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(model, device_ids=ids, forward_sync_buffers=False)


SINGLE = World()
"""One process."""


class _AllReduceSum(torch.autograd.Function):
    """The sum of a tensor over the processes, differentiable: its gradient is the sum of the processes'
    gradients. (torch.distributed.nn.functional.all_reduce does this but is deprecated, and the functional
    collectives it points to do not run backward over gloo in torch 2.13.)"""

    @staticmethod
    def forward(ctx, tensor: torch.Tensor, group: Any) -> torch.Tensor:  # type: ignore[override]
        ctx.group = group
        out = tensor.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, group=group)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        return _AllReduceSum.apply(grad, ctx.group), None


class GlobalBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over (rows, C) whose training statistics are those of every process's rows together (the
    biased variance normalises, the unbiased one updates running_var, as nn.BatchNorm1d); in eval mode or on one
    process it is nn.BatchNorm1d."""

    world: World = SINGLE

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and self.world.distributed):
            return super().forward(x)
        if x.dim() != 2:
            raise ValueError(f"GlobalBatchNorm1d expects (rows, C), got {tuple(x.shape)}")
        # One collective each way: every process's row count, sum and centred sum of squares (from its own mean,
        # in float32), summed in float64 (Chan et al.'s pairwise update: M2 = sum(M2_i + n_i m_i^2) - n m^2).
        rows = float(x.shape[0])
        local_mean = x.mean(dim=0)
        local_m2 = ((x - local_mean) ** 2).sum(dim=0)
        m = local_mean.double()
        packed = torch.cat([torch.full((1,), rows, dtype=torch.float64, device=x.device), rows * m, local_m2.double() + rows * m * m])
        total = _AllReduceSum.apply(packed, self.world.group)
        channels = x.shape[1]
        n = float(total[0])
        mean64 = total[1 : 1 + channels] / n
        var64 = (total[1 + channels :] / n - mean64 * mean64).clamp_min(0.0)
        mean, var = mean64.to(x.dtype), var64.to(x.dtype)
        centred = x - mean
        y = centred * torch.rsqrt(var + self.eps)
        if self.affine:
            y = y * self.weight + self.bias
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                rate = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1.0 - rate).add_(mean.detach(), alpha=rate)
                self.running_var.mul_(1.0 - rate).add_(var.detach() * (n / max(n - 1.0, 1.0)), alpha=rate)
        return y


class ShardedDropout(nn.Dropout):
    """Dropout over a process's share of the global batch (dim 0, equal shares): draws the global batch's mask
    from the generator every process seeded alike and keeps this process's rows, so the masks are one process's."""

    world: World = SINGLE

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and self.world.distributed and self.p > 0):
            return super().forward(x)
        share = x.shape[0]
        mask = torch.empty((share * self.world.size, *x.shape[1:]), dtype=x.dtype).bernoulli_(1.0 - self.p)
        mask = mask[self.world.rank * share : (self.world.rank + 1) * share].to(x.device)
        return x * mask / (1.0 - self.p)


def globalise(model: nn.Module, world: World, batchnorm: bool = True) -> None:
    """Turn every nn.Dropout of `model` into a ShardedDropout of `world` and (with `batchnorm`) every nn.BatchNorm1d
    into a GlobalBatchNorm1d, in place, keeping parameters, buffers and names."""
    for module in model.modules():
        if type(module) is nn.BatchNorm1d and batchnorm:
            module.__class__ = GlobalBatchNorm1d
            module.world = world
        elif type(module) is nn.Dropout:
            module.__class__ = ShardedDropout
            module.world = world


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def from_environment() -> World | None:
    """The World of a process started by torchrun or `launch` (RANK / WORLD_SIZE set): joins the process
    group (NCCL where CUDA is present, gloo otherwise). None where the variables are absent."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return None
    rank, size = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if size == 1:
        return World(rank=0, size=1, local_rank=local)
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group(backend, rank=rank, world_size=size, timeout=TIMEOUT)
    # The statistics collectives on a group of their own (gloo: also on GPUs they are a few scalars per layer).
    group = dist.new_group(backend=backend, timeout=TIMEOUT)
    threads = max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", size)))
    torch.set_num_threads(threads)
    return World(rank=rank, size=size, local_rank=local, group=group)


def _process(local_rank: int, size: int, port: int, fn: Callable[..., object], args: Sequence[object]) -> None:
    os.environ.update({"RANK": str(local_rank), "WORLD_SIZE": str(size), "LOCAL_RANK": str(local_rank),
                       "LOCAL_WORLD_SIZE": str(size), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    try:
        fn(*args)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def launch(nproc: int, fn: Callable[..., object], *args: object) -> None:
    """Run fn(*args) in `nproc` local processes that find each other through the environment (see
    from_environment); returns when all have, raises where one failed. fn and args must pickle."""
    import torch.multiprocessing as mp

    if nproc < 1:
        raise ValueError(f"nproc {nproc}: must be at least 1")
    mp.spawn(_process, args=(nproc, _free_port(), fn, args), nprocs=nproc, join=True)
