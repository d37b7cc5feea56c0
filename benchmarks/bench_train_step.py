"""One training step of each phase at the embedded (synthetic) config, measured side by side in one run.

    python benchmarks/bench_train_step.py [--steps 2] [--batch 2] [--config configs/synthetic.toml]
                                          [--baseline-rev a16a2c9] [--out JSON]

1. ``phase1_baseline_s`` vs ``phase1_step_s``: the phase-1 step of the code at ``--baseline-rev`` (the pair path
   before the reference's stereo cost net and the fused optimiser, from this repository's history: ``git archive``
   into a temporary folder, imported beside this checkout) against this checkout's, each with its own shipped
   demo config at the precision and memory format ``precision = "auto"`` picks on this CPU, alternating step by
   step (``--paired-steps`` each) on the same batch of the same world: this machine's speed drifts by up to 40 %
   over minutes, so only steps taken side by side compare.
   ``depth_warmup``: this checkout's step on the depth loss alone (``[train_encoder] depth_warmup``) against its
   whole step, alternating the same way.
2. Variants of this checkout's step, float32 (+ channels_last) vs bfloat16 autocast (+ channels_last), for both
   phases, interleaved in this process.

Builds its own one-scene world (synth + ingest, about 20 s) for real phase-1 batches; phase 2 gets volumes of the
config's shape (random, T = 16) with the same GT boxes. Prints JSON: median seconds per step, the ratios, the CPU's
capability (``AVX2``, ``AVX512``, ``... + AMX``) and what ``precision = "auto"`` picks on it.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from common import REPO, add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core.config import load_config
from pipelines.core.contract import StageRun
from pipelines.core.precision import (
    batchnorm_in_float32,
    convolutions_channels_last,
    cpu_capability,
    resolve_precision,
)
from pipelines.core.trainer import make_optimizer, train_step
from pipelines.data.pairs import PairDataset, collate_pairs
from pipelines.data.reader import IngestReader
from pipelines.model.encoder import STRIDE, EncoderModel, phase1_loss
from pipelines.model.fusion import FusionDetector, phase2_loss
from pipelines.stages.ingest import ingest
from pipelines.stages.synth import synth
from pipelines.stages.train import train_plan

VARIANTS = ("float32", "float32+channels_last", "bfloat16", "bfloat16+channels_last")
FRAMES = 16
BASELINE_REV = "a16a2c9"  # the last commit before the phase-1 step was made cheaper


def world(root: Path, cfg) -> str:
    """A one-scene synthetic world, ingested; returns the ingest store's path."""
    small = dataclasses.replace(cfg, synth=dataclasses.replace(cfg.synth, scenes=1, val_scenes=0, keyframes=4))
    synth(root / "data", small, preview=False, overwrite=False, resume=False, run=StageRun("synth", quiet=True))
    ingest(root / "data", version=None, split=None, out=str(root / "ingest.zarr"), cfg=small, overwrite=False,
           resume=False, run=StageRun("ingest", quiet=True))
    return str(root / "ingest.zarr")


def batches(ingest_url: str, cfg, batch: int) -> tuple[dict, dict]:
    """A phase-1 batch of real pairs and a phase-2 batch ``B x (T+1) x C x H x W`` with the same boxes."""
    ds = PairDataset(IngestReader(ingest_url), np.arange(batch), cfg.data, STRIDE, train=True, seed=0)
    pairs = collate_pairs([ds[(i, 0)] for i in range(batch)])
    c, (h, w) = cfg.model.context_channels, cfg.grid.shape
    g = torch.Generator().manual_seed(0)
    volumes = {"volume": torch.randn(batch, FRAMES + 1, c, h, w, generator=g),
               "ages": torch.arange(FRAMES + 1, dtype=torch.float32).repeat(batch, 1) * 0.5,
               "boxes": pairs["boxes"]}
    return pairs, volumes


def variant_model(model: torch.nn.Module, name: str) -> torch.nn.Module:
    """A copy of ``model`` set up for the variant (bf16: batch norm fed float32; channels_last memory format)."""
    m = copy.deepcopy(model)
    if name.startswith("bfloat16"):
        batchnorm_in_float32(m)
    return convolutions_channels_last(m) if name.endswith("channels_last") else m


def time_steps(model, batch: dict, loss_fn, plan, steps: int) -> list[float]:
    """Seconds of each of ``steps`` optimiser steps (after one warm-up step)."""
    opt = make_optimizer(model, plan)
    train_step(model, opt, batch, loss_fn, plan)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        train_step(model, opt, batch, loss_fn, plan)
        times.append(time.perf_counter() - t0)
    return times


def measure(models: dict, batch: dict, loss_fn, t_cfg, steps: int, rounds: int = 3) -> dict:
    """Median step time per variant, the variants interleaved over ``rounds``."""
    times = {name: [] for name in models}
    for _ in range(rounds):
        for name, model in models.items():
            plan = train_plan(dataclasses.replace(t_cfg, precision=name.split("+")[0]))
            times[name] += time_steps(model, batch, loss_fn, plan, steps)
    med = {name: statistics.median(t) for name, t in times.items()}
    return {"s_per_step": {k: round(v, 4) for k, v in med.items()},
            "ratio_to_float32": {k: round(v / med["float32"], 3) for k, v in med.items()}}


def shipped_stepper(ingest_url: str, batch: int, *, depth_only: bool = False) -> Callable[[], float]:
    """One phase-1 step of whichever ``pipelines`` is imported, set up as its ``fit`` sets the model up for its
    shipped demo config (precision ``auto`` resolved here, batch norm in float32 under autocast, channels_last):
    a callable that runs a step and returns its seconds. ``depth_only``: a step of ``[train_encoder]
    depth_warmup`` (the depth loss alone)."""
    from pipelines.core.config import load_config
    from pipelines.core.precision import batchnorm_in_float32, convolutions_channels_last
    from pipelines.core.trainer import make_optimizer, train_step
    from pipelines.model import encoder  # depth_warmup_loss: only this checkout's (the baseline's steps are whole)
    from pipelines.stages.train import train_plan
    loss_fn = encoder.depth_warmup_loss if depth_only else encoder.phase1_loss
    cfg = load_config(None)
    plan = train_plan(cfg.train_encoder)
    torch.manual_seed(0)
    model = encoder.EncoderModel(cfg).train()
    if plan.precision == "bfloat16":
        batchnorm_in_float32(model)
    if plan.channels_last:
        convolutions_channels_last(model)
    pairs, _ = batches(ingest_url, cfg, batch)
    opt = make_optimizer(model, plan)
    train_step(model, opt, pairs, loss_fn, plan)  # warm-up

    def step() -> float:
        t0 = time.perf_counter()
        train_step(model, opt, pairs, loss_fn, plan)
        return time.perf_counter() - t0
    return step


def baseline_tree(rev: str, into: Path) -> Path:
    """``pipelines/`` and ``configs/`` of commit ``rev`` of this repository, extracted into ``into``."""
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "pipelines", "configs"], capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def stepper_of(tree: Path, ingest_url: str, batch: int) -> Callable[[], float]:
    """:func:`shipped_stepper` of the ``pipelines`` package in ``tree``, imported beside this checkout's: its modules
    live only in the objects it builds (their functions keep their own globals), and this checkout's are put back."""
    ours = {name: mod for name, mod in sys.modules.items() if name == "pipelines" or name.startswith("pipelines.")}
    for name in ours:
        del sys.modules[name]
    sys.path.insert(0, str(tree))
    try:
        return shipped_stepper(ingest_url, batch)
    finally:
        sys.path.remove(str(tree))
        for name in [n for n in sys.modules if n == "pipelines" or n.startswith("pipelines.")]:
            del sys.modules[name]
        sys.modules.update(ours)


def baseline_vs_new(ingest_url: str, rev: str, tmp: Path, batch: int, steps: int) -> dict:
    """Median phase-1 step of commit ``rev`` and of this checkout, the two alternating step by step."""
    med = alternate({"phase1_baseline_s": stepper_of(baseline_tree(rev, tmp / "baseline"), ingest_url, batch),
                     "phase1_step_s": shipped_stepper(ingest_url, batch)}, steps)
    return {"baseline_rev": rev, "alternated_steps": steps, **med,
            "ratio": round(med["phase1_step_s"] / med["phase1_baseline_s"], 3)}


def depth_warmup_vs_full(ingest_url: str, batch: int, steps: int) -> dict:
    """Median seconds of a ``depth_warmup`` step (the depth loss alone) and of a whole phase-1 step, alternating."""
    med = alternate({"depth_only_s": shipped_stepper(ingest_url, batch, depth_only=True),
                     "phase1_step_s": shipped_stepper(ingest_url, batch)}, steps)
    return {"alternated_steps": steps, **med, "ratio": round(med["depth_only_s"] / med["phase1_step_s"], 3)}


def alternate(steppers: dict[str, Callable[[], float]], steps: int) -> dict[str, float]:
    """Median seconds of each stepper over ``steps`` rounds, one step of each per round."""
    times = {key: [] for key in steppers}
    for _ in range(steps):
        for key, step in steppers.items():
            times[key].append(step())
    return {key: round(statistics.median(t), 4) for key, t in times.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2, help="timed steps per variant per round (3 rounds)")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--config", default=None)
    p.add_argument("--baseline-rev", default=BASELINE_REV, help="the commit whose phase-1 step is the baseline")
    p.add_argument("--paired-steps", type=int, default=12, help="alternated steps of the baseline and this checkout")
    p.add_argument("--no-variants", action="store_true", help="only the baseline-vs-checkout pair (no precision table)")
    a = add_out(p).parse_args()
    cfg = load_config(a.config)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        ingest_url = world(Path(tmp), cfg)
        pairs, volumes = batches(ingest_url, cfg, a.batch)
        enc, fus = EncoderModel(cfg).train(), FusionDetector(cfg, FRAMES).train()
        out = {"config": a.config or "embedded synthetic", "batch": a.batch, "threads": torch.get_num_threads(),
               "cpu_capability": cpu_capability(), "auto_picks": resolve_precision("auto", torch.device("cpu")),
               **baseline_vs_new(ingest_url, a.baseline_rev, Path(tmp), a.batch, a.paired_steps),
               "depth_warmup": depth_warmup_vs_full(ingest_url, a.batch, a.paired_steps)}
        if not a.no_variants:
            out["phase1"] = measure({v: variant_model(enc, v) for v in VARIANTS}, pairs, phase1_loss,
                                    cfg.train_encoder, a.steps)
            out["phase2"] = measure({v: variant_model(fus, v) for v in VARIANTS}, volumes, phase2_loss,
                                    cfg.train_fusion, a.steps)
    emit(out, a.out, precision=out['auto_picks'])


if __name__ == "__main__":
    main()
