"""One training step of each phase at the embedded (synthetic) config: float32 (+ channels_last) vs bfloat16
autocast (+ channels_last), measured side by side in one run (variants interleaved, so machine load hits them alike).

    python benchmarks/bench_train_step.py [--steps 6] [--batch 2] [--config configs/synthetic.toml] [--json OUT]

Builds its own one-scene world (synth + ingest, about 20 s) for real phase-1 batches; phase 2 gets volumes of the
config's shape (random, T = 16) with the same GT boxes. Prints JSON: median seconds per step of every variant and
their ratios to float32, the CPU's capability (``AVX2``, ``AVX512``, ``... + AMX``) and what ``precision = "auto"``
picks on it.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from jsonout import emit  # (benchmarks/, the script's folder)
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


def world(root: Path, cfg) -> str:
    """A one-scene synthetic world, ingested; returns the ingest store's path."""
    small = dataclasses.replace(cfg, synth=dataclasses.replace(cfg.synth, scenes=1, val_scenes=0, frames=4))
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2, help="timed steps per variant per round (3 rounds)")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--config", default=None)
    p.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    a = p.parse_args()
    cfg = load_config(a.config)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        pairs, volumes = batches(world(Path(tmp), cfg), cfg, a.batch)
        enc, fus = EncoderModel(cfg).train(), FusionDetector(cfg, FRAMES).train()
        out = {"config": a.config or "embedded synthetic", "batch": a.batch, "threads": torch.get_num_threads(),
               "cpu_capability": cpu_capability(), "auto_picks": resolve_precision("auto", torch.device("cpu")),
               "phase1": measure({v: variant_model(enc, v) for v in VARIANTS}, pairs, phase1_loss,
                                 cfg.train_encoder, a.steps),
               "phase2": measure({v: variant_model(fus, v) for v in VARIANTS}, volumes, phase2_loss, cfg.train,
                                 a.steps)}
    emit(out, a.json)


if __name__ == "__main__":
    main()
