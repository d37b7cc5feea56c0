"""Running on several processes: ``torchrun`` ranks for training, ``--shard i/n`` (or ranks) for data stages.

- :class:`Ranks` reads the ranks ``torchrun`` sets (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``); one process is
  one rank and every function here is then a no-op or the identity.
- Training: :func:`join` starts the process group (gloo on CPU, nccl on CUDA); :func:`mean_denominator` makes a
  loss normaliser global, and :class:`SyncBatchNorm` takes batch statistics over every rank, so that one step
  of W ranks with batch b is one step of one process with batch W * b (gradients are averaged by DDP).
- :func:`scene_partition` gives each training rank whole scenes; :func:`parse_shard` reads ``--shard i/n`` and
  :func:`shard_scenes` picks a data stage's scenes.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from pipelines.core.contract import StageError

T = TypeVar("T")


@dataclass(frozen=True)
class Ranks:
    """This process's place among the ranks of one job."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes checkpoints, logs and summaries."""
        return self.rank == 0


def ranks_from_env() -> Ranks:
    """The ranks set by ``torchrun`` (one rank when they are absent)."""
    env = os.environ
    try:
        ranks = Ranks(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0)))
    except ValueError:
        raise StageError("RANK / WORLD_SIZE / LOCAL_RANK must be integers (torchrun sets them)") from None
    if not 0 <= ranks.rank < ranks.size:
        raise StageError(f"RANK={ranks.rank} with WORLD_SIZE={ranks.size}: needs 0 <= RANK < WORLD_SIZE")
    return ranks


def active() -> bool:
    """True inside a started process group of more than one rank."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def join(ranks: Ranks, device: torch.device) -> None:
    """Start the process group of several ``ranks`` (nccl for CUDA devices, gloo otherwise)."""
    if ranks.size == 1 or dist.is_initialized():
        return
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend, rank=ranks.rank, world_size=ranks.size)


def leave() -> None:
    """End the process group, if one was started."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every rank (no-op in one process)."""
    if active():
        dist.barrier()


def global_sum(value: Tensor) -> Tensor:
    """``value`` summed over ranks (no gradient; any shape)."""
    total = value.detach().clone()
    if active():
        dist.all_reduce(total)
    return total


def mean_denominator(count: Tensor, minimum: float = 0.0, eps: float = 0.0) -> Tensor:
    """This rank's share of a loss normaliser taken over the whole batch: ``max(sum_r count_r + eps, minimum) / W``.

    A rank dividing its loss sum by this, with gradients averaged over W ranks, gives the loss of one process
    dividing the sum over the whole batch by ``max(count + eps, minimum)``.
    """
    total = (global_sum(count.float()) + eps).clamp_min(minimum)
    return total / (dist.get_world_size() if active() else 1)


def collective_device() -> torch.device:
    """Where tensors made for a collective must live: this rank's GPU under nccl, else the CPU."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def mean_scalars(values: dict[str, float]) -> dict[str, float]:
    """Per-rank numbers (losses to log) averaged over ranks."""
    if not active() or not values:
        return values
    t = torch.tensor(list(values.values()), dtype=torch.float64, device=collective_device())
    return dict(zip(values, (global_sum(t) / dist.get_world_size()).tolist()))


# ----------------------------------------------------------------------------- batch statistics over ranks
class _SyncBatchNormFn(torch.autograd.Function):
    """Batch norm with statistics over every rank: forward and its closed-form backward, one all-reduce each.

    ``x`` ``B x C x ...``; ``shift`` ``[C]`` is any per-channel value equal on every rank (the running mean), which
    keeps the combined variance free of cancellation. Returns ``y``, and the global mean, biased variance and
    count (no gradient) for the running statistics.
    """

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor, shift: Tensor, eps: float):
        c, dims = x.shape[1], (0,) + tuple(range(2, x.dim()))
        var_r, mean_r = torch.var_mean(x, dims, correction=0)  # C, C (this rank)
        n_r = x.numel() // c
        off = mean_r - shift
        total = torch.cat([n_r * off, n_r * (var_r + off * off), off.new_tensor([n_r])])  # 2C + 1
        dist.all_reduce(total)
        count = total[-1]
        mean_off = total[:c] / count
        var = (total[c:2 * c] / count - mean_off * mean_off).clamp_min(0)
        mean = shift + mean_off
        invstd = torch.rsqrt(var + eps)
        y = F.batch_norm(x, mean, var, weight, bias, False, 0.0, eps)  # (x - mean) * invstd * weight + bias
        ctx.save_for_backward(x, weight, mean, invstd, count)
        ctx.mark_non_differentiable(mean, var, count)
        return y, mean, var, count

    @staticmethod
    def backward(ctx, g: Tensor, *_):
        x, weight, mean, invstd, count = ctx.saved_tensors
        dims, shape = (0,) + tuple(range(2, x.dim())), (1, -1) + (1,) * (x.dim() - 2)
        xhat = (x - mean.view(shape)) * invstd.view(shape)
        sum_g, sum_gx = g.sum(dims), (g * xhat).sum(dims)  # C, C (this rank: the gradients of bias, weight)
        total = torch.cat([sum_g, sum_gx])
        dist.all_reduce(total)  # every rank's loss depends on every rank's inputs through the statistics
        c = x.shape[1]
        dx = (g - (total[:c] / count).view(shape) - xhat * (total[c:] / count).view(shape)) \
            * (weight * invstd).view(shape)
        return dx, sum_gx, sum_g, None, None


class SyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm (1d, 2d or 3d) whose training statistics span every rank (gloo and nccl); the same state dict.

    Input ``B x C [x ...]`` (``B x C``, ``B x C x H x W``, ``B x C x D x H x W``). The mean and biased variance
    normalise; the unbiased variance updates the running estimate, exactly as BatchNorm on the concatenated
    batch. Needs ``affine`` and ``track_running_stats`` (the defaults, and what every model here uses).
    """

    def _check_input_dim(self, x: Tensor) -> None:
        if not 2 <= x.dim() <= 5:
            raise ValueError(f"SyncBatchNorm: expected a 2D to 5D input, got {x.dim()}D")

    def forward(self, x: Tensor) -> Tensor:
        if not (self.training and active()):
            return super().forward(x)
        assert self.running_mean is not None  # track_running_stats is required
        y, mean, var, count = _SyncBatchNormFn.apply(x, self.weight, self.bias, self.running_mean.detach().clone(),
                                                     self.eps)
        self._update_running(mean, var, count)
        return y

    @torch.no_grad()
    def _update_running(self, mean: Tensor, var: Tensor, count: Tensor) -> None:
        assert self.num_batches_tracked is not None and self.running_mean is not None and self.running_var is not None
        self.num_batches_tracked += 1
        m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
        self.running_mean.mul_(1 - m).add_(mean, alpha=m)
        self.running_var.mul_(1 - m).add_(var * count / (count - 1).clamp_min(1), alpha=m)


def sync_batchnorm(module: nn.Module) -> nn.Module:
    """``module`` with every BatchNorm1d / 2d / 3d replaced in place by a :class:`SyncBatchNorm` with the same state."""
    for name, child in module.named_children():
        if isinstance(child, nn.modules.batchnorm._BatchNorm) \
                and type(child) in (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d):  # exactly these, no subclass
            if not (child.affine and child.track_running_stats):
                raise ValueError(f"{name}: SyncBatchNorm needs affine=True and track_running_stats=True")
            sync = SyncBatchNorm(child.num_features, child.eps, child.momentum).to(child.weight.device,
                                                                                  child.weight.dtype)
            sync.load_state_dict(child.state_dict())
            sync.weight.requires_grad_(child.weight.requires_grad)   # a frozen BN (the stem) stays frozen
            sync.bias.requires_grad_(child.bias.requires_grad)
            sync.train(child.training)
            setattr(module, name, sync)
        else:
            sync_batchnorm(child)
    return module


# ----------------------------------------------------------------------------- who does what
def scene_partition(scenes: np.ndarray, parts: int) -> list[np.ndarray]:
    """Item indices ``[n_r]`` of each of ``parts`` ranks, whole scenes each, balanced by item count.

    ``scenes`` ``[N]`` is each item's scene id. Scenes go, largest first (ties: first seen), to the rank holding
    the fewest items so far (ties: lowest rank); each rank's items keep their order.
    """
    ids, first, counts = np.unique(np.asarray(scenes), return_index=True, return_counts=True)
    order = sorted(range(len(ids)), key=lambda s: (-counts[s], first[s]))
    owner, load = np.zeros(len(ids), dtype=np.int64), np.zeros(parts, dtype=np.int64)
    for s in order:
        owner[s] = int(np.argmin(load))
        load[owner[s]] += counts[s]
    item_owner = owner[np.searchsorted(ids, scenes)]
    return [np.flatnonzero(item_owner == r) for r in range(parts)]


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``; None stays None."""
    if text is None:
        return None
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise StageError(f"--shard {text}: expected i/n, e.g. 0/4") from None
    return check_shard((i, n))


def check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    """``shard`` if ``0 <= i < n``, else a StageError."""
    i, n = shard
    if not 0 <= i < n:
        raise StageError(f"--shard {i}/{n}: needs 0 <= i < n")
    return shard


def shard_scenes(scenes: Sequence[T], shard: tuple[int, int]) -> Sequence[T]:
    """The scenes (one entry each, in order) of shard ``(i, n)``: ordinals ``i, i + n, ...``."""
    i, n = check_shard(shard)
    if n > len(scenes):
        raise StageError(f"--shard {i}/{n}: only {len(scenes)} scenes to split; use at most {len(scenes)} shards")
    return scenes[i::n]
