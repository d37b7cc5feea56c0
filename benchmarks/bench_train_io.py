"""Phase-2 training step time reading volumes from the store vs from tensors already in memory (same run).

    python benchmarks/bench_train_io.py --costvolume work/demo/costvolume-16.zarr --ingest work/demo/ingest.zarr \
        [--steps 20] [--workers 1] [--out JSON]
Prints JSON with both step times and their ratio (aim: store / memory <= 1.15, i.e. loading overlaps compute).
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core import stores
from pipelines.core.config import load_config
from pipelines.core.contract import StageRun
from pipelines.core.trainer import fit
from pipelines.data.history_store import VolumeDataset, collate_volumes
from pipelines.model.fusion import FusionDetector, phase2_loss
from pipelines.stages.train import _with_model_of, train_plan


class InMemory(torch.utils.data.Dataset):
    """The same samples, decoded once up front (no augmentation, as the store run below)."""

    def __init__(self, ds: VolumeDataset):
        self.items = [ds[(i, 0)] for i in range(len(ds))]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, key):
        return self.items[key[0]]


def timed_fit(dataset, cfg, frames: int, steps: int, workers: int) -> float:
    torch.manual_seed(0)
    model = FusionDetector(cfg, frames)
    plan = dataclasses.replace(train_plan(cfg.train_fusion), steps=steps, checkpoint_every=10 ** 9, log_every=10 ** 9)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        fit(model, dataset, collate_volumes, phase2_loss, plan,
            Path(tmp) / "h.pt", resume=False, run=StageRun("b", True), meta={},
            workers=workers)
        return (time.perf_counter() - t0) / steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--costvolume", required=True)
    p.add_argument("--ingest", required=True)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--workers", type=int, default=1)
    a = add_out(p).parse_args()
    cv = stores.open_store(a.costvolume)
    cfg = _with_model_of(load_config(None), cv)
    frames, n = int(cv.attrs["frames"]), int(cv.attrs["num_samples"])
    rows = np.arange(min(n, a.steps * cfg.train_fusion.batch_size))
    store_ds = VolumeDataset(a.costvolume, a.ingest, rows, cfg, train=False)
    memory_ds = InMemory(store_ds)
    timed_fit(memory_ds, cfg, frames, 2, 0)  # warm-up
    mem = timed_fit(memory_ds, cfg, frames, a.steps, 0)
    store = timed_fit(store_ds, cfg, frames, a.steps, a.workers)
    emit({"frames": frames, "batch_size": cfg.train_fusion.batch_size, "steps": a.steps, "workers": a.workers,
          "step_s_memory": round(mem, 4), "step_s_store": round(store, 4),
          "ratio_store_over_memory": round(store / mem, 3)}, a.out, precision=train_plan(cfg.train_fusion).precision)


if __name__ == "__main__":
    main()
