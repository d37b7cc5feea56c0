"""The one training loop both phases use: AdamW, gradient clipping, exact resume, JSONL log (the stage draws it).

Determinism: batch order is a permutation drawn from ``(seed, epoch)`` and every sample's augmentation from
``(seed, epoch, index)``, so a resumed run replays the same batches; model/optimizer state and the torch RNG
are checkpointed. An epoch's items are the split's, each once, or (``fit(epoch_items=...)``, ``[data] cbgs``) a
list drawn from ``(seed, epoch)`` too (a rank's share of it changes length from epoch to epoch), replayed alike.
While training, state goes to ``OUT.resume``; ``OUT`` itself is written once, at the end, with ``complete = True``.

Under ``torchrun`` (a :class:`~pipelines.core.distributed.Ranks` of W ranks) the model runs in
DistributedDataParallel with batch statistics and loss normalisers over every rank; each rank draws its batches
(``batch_size`` each, so W x ``batch_size`` per step) from its own whole scenes
(:func:`~pipelines.core.distributed.scene_partition`), and only rank 0 writes checkpoints and the log.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator, Sized
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipelines.core import distributed
from pipelines.core.checkpoint import load_checkpoint, save_checkpoint
from pipelines.core.contract import StageError, StageRun
from pipelines.core.distributed import Ranks
from pipelines.core.precision import (
    AUTOCAST,
    DTYPES,
    autocast,
    batchnorm_in_float32,
    cast_batch,
    convolutions_channels_last,
    default_dtype,
)

LossFn = Callable[[torch.nn.Module, dict], tuple[torch.Tensor, dict[str, float]]]
Scorer = Callable[[torch.nn.Module], dict[str, float]]   # model -> held-out metrics (mean_ap, nd_score, trans_err...)
EpochItems = Callable[[int], np.ndarray]  # epoch -> dataset indices [L] of its list, repeats allowed (CBGS), all ranks'
HELD_OUT_KEYS = ("mean_ap", "nd_score", "trans_err")


@dataclass(frozen=True)
class TrainPlan:
    """What :func:`fit` needs to know about a run (taken from a ``TrainConfig``)."""

    steps: int
    batch_size: int
    lr: float
    weight_decay: float
    grad_clip: float
    seed: int
    log_every: int
    checkpoint_every: int
    ema: float = 0.0
    precision: str = "float32"
    eval_every: int = 0             # > 0: score the held-out split every this many steps and at the end
    channels_last: bool = False     # 2D convolution weights channels_last
    lr_schedule: str = "constant"   # "constant" or "cosine" (to 0 at plan.steps)
    warmup_steps: int = 0           # linear warm-up over the first steps
    ema_warmup: int = 0             # > 0: the EMA's exponential warm-up (Ema), in steps


class Ema:
    """Exponential moving average of a model's floating-point state (``decay`` per step; 0 disables).

    With ``warmup`` > 0 the weight on the new state starts near 1 and decays exponentially to ``1 - decay``:
    ``momentum(step) = decay * exp(-(step + 1) / warmup) + (1 - decay)`` (the reference's ExpMomentumEMA with
    momentum ``1 - decay`` and ``total_iter = warmup``), so the average does not drag the random init along.
    """

    def __init__(self, model: torch.nn.Module, decay: float, warmup: int = 0) -> None:
        self.decay, self.warmup = decay, warmup
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()} if decay > 0 else {}

    def momentum(self, step: int) -> float:
        """The weight on the new state after optimiser step ``step`` (0-based)."""
        m = 1.0 - self.decay
        return self.decay * math.exp(-(step + 1) / self.warmup) + m if self.warmup > 0 else m

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        momentum = self.momentum(step)
        for k, v in model.state_dict().items() if self.decay > 0 else ():
            if v.dtype.is_floating_point:
                self.state[k].mul_(1.0 - momentum).add_(v.detach(), alpha=momentum)
            else:
                self.state[k].copy_(v)

    @contextmanager
    def applied(self, model: torch.nn.Module) -> Iterator[torch.nn.Module]:
        """``model`` with the averaged state loaded (what ``eval`` and ``detect`` load), restored afterwards."""
        if self.decay <= 0:
            yield model
            return
        own = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.state)
        try:
            yield model
        finally:
            model.load_state_dict(own)


def batch_order(num_items: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """Item indices of each batch of one epoch (a seeded permutation; the last short batch is dropped)."""
    perm = np.random.default_rng([seed, epoch]).permutation(num_items)
    n = max(1, num_items // batch_size)
    return [perm[i * batch_size:(i + 1) * batch_size] for i in range(n)] if num_items >= batch_size else [perm]


def schedule(plan: TrainPlan, num_items: int, start_step: int, *,
             epoch_size: Callable[[int], int] | None = None) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield ``(step, epoch, indices)`` from ``start_step`` to ``plan.steps``: ``indices`` are positions in the
    epoch's item list, ``num_items`` long, or ``epoch_size(epoch)`` long where epochs differ (CBGS shares)."""
    size = epoch_size or (lambda _: num_items)
    epoch, first = 0, 0                                 # first: the step epoch `epoch` starts at
    while first < plan.steps:
        n = size(epoch)
        count = max(1, n // plan.batch_size)            # len(batch_order(n, ...))
        if first + count > start_step:
            batches = batch_order(n, plan.batch_size, plan.seed, epoch)
            for k in range(max(0, start_step - first), min(count, plan.steps - first)):
                yield first + k, epoch, batches[k]
        epoch, first = epoch + 1, first + count


def training_log(out: Path) -> Path:
    """The JSONL training log written beside checkpoint ``out``."""
    return out.with_name(out.stem + ".log.jsonl")


def resume_path(out: Path) -> Path:
    """Where the in-progress state of ``out`` lives."""
    return out.with_name(out.name + ".resume")


def _restore(model: torch.nn.Module, opt: torch.optim.Optimizer, ema: Ema, out: Path, resume: bool) -> int:
    state = resume_path(out)
    if not resume:
        return 0
    if not state.is_file():
        raise StageError(f"{state}: nothing to resume; start without --resume")
    ckpt = load_checkpoint(state)
    model.load_state_dict(ckpt["model"])
    opt.load_state_dict(ckpt["optimizer"])
    if ckpt.get("ema"):
        ema.state = ckpt["ema"]
    torch.set_rng_state(ckpt["torch_rng"])
    return int(ckpt["step"])


def _save(path: Path, model, opt, ema: Ema, step: int, meta: dict, complete: bool) -> None:
    save_checkpoint(path, {"model": model.state_dict(), "optimizer": opt.state_dict(), "ema": ema.state or None,
                           "step": step, "torch_rng": torch.get_rng_state(), "complete": complete, **meta})


def rank_share(drawn: np.ndarray, items: np.ndarray, batch_size: int, epoch: int) -> np.ndarray:
    """The entries ``[L_r]`` of an epoch's list ``drawn`` ``[L]`` (dataset indices) among this rank's ``items``, in
    order: the ranks split the list as they split the items (whole scenes each)."""
    share = drawn[np.isin(drawn, items)]
    if len(share) < batch_size:
        raise StageError(f"epoch {epoch}'s class-balanced list holds {len(share)} samples of this rank's scenes, "
                         f"fewer than batch_size {batch_size}; use fewer ranks or a smaller batch_size")
    return share


def copy_numbers(drawn: np.ndarray) -> np.ndarray:
    """``[L]``: how many earlier entries of ``drawn`` ``[L]`` hold the same value (0 for a value's first entry)."""
    order = np.argsort(drawn, kind="stable")
    ranked = drawn[order]
    starts = np.flatnonzero(np.r_[True, ranked[1:] != ranked[:-1]])       # first position of each value
    copies = np.empty(len(drawn), np.int64)
    copies[order] = np.arange(len(drawn)) - np.repeat(starts, np.diff(np.r_[starts, len(drawn)]))
    return copies


class _Batches(torch.utils.data.Sampler):
    """Batch sampler replaying :func:`schedule` over ``items`` (dataset indices): each batch is a list of
    ``(index, epoch)`` pairs. With ``epoch_items`` each epoch draws from this rank's share of that epoch's list."""

    def __init__(self, plan: TrainPlan, items: np.ndarray, start: int, *,
                 epoch_items: EpochItems | None = None) -> None:
        self.plan, self.items, self.start, self.epoch_items = plan, items, start, epoch_items
        self._pool: tuple[int, np.ndarray, np.ndarray] = (-1, items, np.zeros(len(items), np.int64))  # last epoch's

    def pool(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """Dataset indices ``[L_e]`` epoch ``epoch`` permutes (``items``, or their share of its list) and each
        entry's copy number ``[L_e]`` (0 for an index's first entry in the list, 1 for its second, ...)."""
        if self.epoch_items is not None and self._pool[0] != epoch:
            share = rank_share(self.epoch_items(epoch), self.items, self.plan.batch_size, epoch)
            self._pool = (epoch, share, copy_numbers(share))
        return self._pool[1], self._pool[2]

    def __iter__(self):
        """Batches of ``(index, epoch)`` keys; a repeated index's later copies get ``(index, epoch, copy)``, so that
        the dataset draws them their own augmentation."""
        for _, epoch, idx in schedule(self.plan, len(self.items), self.start,
                                      epoch_size=lambda e: len(self.pool(e)[0])):
            pool, copies = self.pool(epoch)
            yield [(int(pool[i]), epoch) + ((int(copies[i]),) if copies[i] else ()) for i in idx]

    def __len__(self) -> int:
        return self.plan.steps - self.start


def rank_items(num_items: int, scenes: np.ndarray | None, ranks: Ranks, batch_size: int) -> np.ndarray:
    """Dataset indices this rank draws from: all of them in one process, else its whole scenes."""
    if ranks.size == 1:
        return np.arange(num_items)
    if scenes is None or len(scenes) != num_items:
        raise StageError("training on several ranks needs the scene of every sample")
    items = distributed.scene_partition(scenes, ranks.size)[ranks.rank]
    if len(items) < batch_size:
        raise StageError(f"rank {ranks.rank} of {ranks.size} holds {len(items)} samples (whole scenes), fewer than "
                         f"batch_size {batch_size}; use fewer ranks or a smaller batch_size")
    return items


class _Ddp(torch.nn.parallel.DistributedDataParallel):
    """DistributedDataParallel that also answers the wrapped model's attributes (``cfg``, ``grid``)."""

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self.module, name)


def make_optimizer(model: torch.nn.Module, plan: TrainPlan) -> torch.optim.Optimizer:
    """AdamW over the trainable parameters, as one fused kernel (``fused=True``: the same update as the loop over
    parameters within float rounding, 5x faster on CPU for the demo's 366 tensors)."""
    return torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=plan.lr,
                             weight_decay=plan.weight_decay, fused=True)


def learning_rate(plan: TrainPlan, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): linear warm-up, then constant or cosine to 0."""
    warm = min(1.0, (step + 1) / plan.warmup_steps) if plan.warmup_steps > 0 else 1.0
    if plan.lr_schedule == "constant":
        return plan.lr * warm
    progress = min(1.0, max(0, step - plan.warmup_steps) / max(1, plan.steps - plan.warmup_steps))
    return plan.lr * warm * 0.5 * (1.0 + math.cos(math.pi * progress))


def set_learning_rate(opt: torch.optim.Optimizer, lr: float) -> None:
    for group in opt.param_groups:
        group["lr"] = lr


def train_step(model: torch.nn.Module, opt: torch.optim.Optimizer, batch: dict, loss_fn: LossFn,
               plan: TrainPlan) -> tuple[torch.Tensor, dict[str, float], float]:
    """One optimisation step on a batch (already on the device): loss, its named parts (means over ranks) and
    the clipped gradient norm. ``model`` may be the DDP wrapper."""
    with autocast(plan.precision, next(model.parameters()).device):
        loss, parts = loss_fn(model, batch)
    logged = distributed.mean_scalars({"loss": float(loss.detach()), **parts})
    if not math.isfinite(logged["loss"]):
        raise StageError(f"loss became {logged['loss']}; lower the learning rate")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), plan.grad_clip)
    opt.step()
    return loss, logged, float(gnorm)


@dataclass
class _Session:
    """What the steps of one :func:`fit` share."""

    model: torch.nn.Module          # the model itself (what is saved)
    trained: torch.nn.Module        # the model or its DDP wrapper (what is called)
    opt: torch.optim.Optimizer
    ema: Ema
    plan: TrainPlan
    out: Path
    meta: dict
    ranks: Ranks
    device: torch.device
    dtype: torch.dtype
    scorer: Scorer | None = None
    first_loss: tuple[int, LossFn] | None = None  # (n, fn): the first n steps use fn (phase 1's depth warm-up)

    def loss_at(self, step: int, loss_fn: LossFn) -> LossFn:
        """The loss of optimiser step ``step`` (0-based)."""
        return self.first_loss[1] if self.first_loss and step < self.first_loss[0] else loss_fn

    @property
    def log_path(self) -> Path:
        return training_log(self.out)


def fit(model: torch.nn.Module, dataset: torch.utils.data.Dataset, collate: Callable, loss_fn: LossFn,
        plan: TrainPlan, out: Path, *, resume: bool, run: StageRun, meta: dict, workers: int = 0,
        device: torch.device = torch.device("cpu"), ranks: Ranks = Ranks(),
        scenes: np.ndarray | None = None, scorer: Scorer | None = None,
        epoch_items: EpochItems | None = None, first_loss: tuple[int, LossFn] | None = None) -> dict:
    """Train ``model`` for ``plan.steps`` steps. ``dataset[(index, epoch)]`` gives one sample; ``collate`` a batch.

    Batches are loaded by ``workers`` processes ahead of the step (overlapping compute); ``loss_fn(model, batch)``
    returns the loss and a dict of named parts to log. Writes ``out`` (checkpoint) and ``<stem>.log.jsonl``
    (rank 0). ``scenes`` ``[len(dataset)]``: each sample's scene (needed when ``ranks`` has
    several ranks). ``scorer(model)`` (rank 0, every ``plan.eval_every`` steps and after the last) returns
    held-out metrics, logged as ``{"step", "eval": {...}}`` records. ``epoch_items(epoch)``: that epoch's item list
    (the class-balanced one of ``[data] cbgs``), else every item once; each rank permutes its share of it.
    ``first_loss`` ``(n, fn)``: the first ``n`` steps use ``fn`` instead (it may leave parameters without gradients:
    AdamW skips them, DDP is told to expect it).
    """
    torch.manual_seed(plan.seed)
    assert isinstance(dataset, Sized)  # a map-style dataset of len(dataset) items
    items = rank_items(len(dataset), scenes, ranks, plan.batch_size)
    dtype = DTYPES[plan.precision]
    model = distributed.sync_batchnorm(model.to(dtype)) if ranks.size > 1 else model.to(dtype)
    if plan.precision in AUTOCAST:
        batchnorm_in_float32(model)
    if plan.channels_last:
        convolutions_channels_last(model)
    opt = make_optimizer(model, plan)
    ema = Ema(model, plan.ema, plan.ema_warmup)
    start = _restore(model, opt, ema, out, resume)
    trained = _Ddp(model, device_ids=[device] if device.type == "cuda" else None,
                   find_unused_parameters=bool(first_loss and first_loss[0] > start)) if ranks.size > 1 else model
    s = _Session(model, trained, opt, ema, plan, out, meta, ranks, device, dtype, scorer, first_loss)
    if ranks.main:
        _truncate_log(s.log_path, start)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=_Batches(plan, items, start, epoch_items=epoch_items),
                                         collate_fn=collate, num_workers=workers,
                                         persistent_workers=False, prefetch_factor=2 if workers else None)
    model.train()
    with default_dtype(dtype):
        last = _steps(s, loader, loss_fn, start, run)
    run.items, run.item_name = ranks.size * plan.batch_size * (plan.steps - start), "samples"
    if ranks.main:
        _save(out, model, opt, ema, plan.steps, meta, complete=True)
        resume_path(out).unlink(missing_ok=True)
    distributed.barrier()
    return {"final_loss": last.get("loss", math.nan), "log": str(s.log_path)}


def _steps(s: _Session, loader, loss_fn: LossFn, start: int, run: StageRun) -> dict:
    """Steps ``start .. plan.steps`` of :func:`fit`, logging and checkpointing on rank 0; the last log record."""
    t0, last, data_t = time.perf_counter(), {}, time.perf_counter()
    for step, batch in enumerate(run.track(loader, s.plan.steps - start, "steps"), start):
        run.phases["data"] = run.phases.get("data", 0.0) + time.perf_counter() - data_t
        with run.phase("step"):
            set_learning_rate(s.opt, learning_rate(s.plan, step))
            try:
                _, logged, gnorm = train_step(s.trained, s.opt, cast_batch(batch, s.device, s.dtype),
                                             s.loss_at(step, loss_fn), s.plan)
            except StageError as e:
                raise StageError(f"{s.out}: {e} (step {step})") from None
            s.ema.update(s.model, step)
        n = s.ranks.size * s.plan.batch_size * (step + 1 - start)
        last = {"step": step + 1, **logged, "grad_norm": gnorm, "lr": s.opt.param_groups[0]["lr"],
                "samples_per_s": n / max(time.perf_counter() - t0, 1e-9)}
        run.status = f"loss {last['loss']:.3f}  {last['samples_per_s']:.2f} samples/s"
        if s.ranks.main:
            _append_log(s.log_path, last, (step + 1) % s.plan.log_every == 0 or step + 1 == s.plan.steps
                        or step == start)
            _held_out(s, step + 1, run)
            if (step + 1) % s.plan.checkpoint_every == 0 and step + 1 < s.plan.steps:
                with run.phase("checkpoint"):
                    _save(resume_path(s.out), s.model, s.opt, s.ema, step + 1, s.meta, complete=False)
        data_t = time.perf_counter()
    return last


def _held_out(s: _Session, step: int, run: StageRun) -> None:
    """Score the held-out split after ``step`` when it is due, log it, and return the model to training."""
    due = s.plan.eval_every > 0 and (step % s.plan.eval_every == 0 or step == s.plan.steps)
    if s.scorer is None or not due:
        return
    with run.phase("held-out eval"), s.ema.applied(s.model) as model:
        scores = s.scorer(model)
    s.model.train()
    _append_log(s.log_path, {"step": step, "eval": scores}, True)
    run.say(f"step {step}: held-out " + ", ".join(f"{k} {v:.4f}" for k, v in scores.items() if k in HELD_OUT_KEYS))


def _truncate_log(path: Path, start: int) -> None:
    """Drop log records after the resumed step (they will be replayed)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start]
    path.write_text("".join(ln + "\n" for ln in keep))


def _append_log(path: Path, record: dict, keep: bool) -> None:
    if keep:
        with path.open("a") as f:
            f.write(json.dumps(record) + "\n")
