"""Phase-1 sample loading: IngestReader (per-sample columns read once per process) vs reading every key from zarr
for every sample (the reader before, kept here as the reference), interleaved in one run; items must be equal.

    python benchmarks/bench_pair_loading.py --ingest work/demo/ingest.zarr [--samples 20] [--rounds 3] [--out JSON]
Prints JSON with the seconds per sample of each and their ratio.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core import stores
from pipelines.core.config import load_config
from pipelines.data.pairs import PairDataset
from pipelines.data.reader import BOX_KEYS, SAMPLE_KEYS, IngestReader
from pipelines.model.encoder import STRIDE


class PerKeyReader(IngestReader):
    """Every ``samples/*`` key, box key and camera's LiDAR targets as its own zarr read (looked up by name)."""

    def sample(self, row: int) -> dict[str, np.ndarray]:
        g = self._open()
        return {k: np.asarray(g[f"samples/{k}"][row]) for k in SAMPLE_KEYS}

    def boxes(self, row: int) -> dict[str, np.ndarray]:
        g = self._open()
        return {k: stores.read_ragged(g["boxes"], k, row, self._cache["boxes/center"]) for k in BOX_KEYS}

    def lidar_depths(self, row: int, num_cams: int) -> list[np.ndarray]:
        g = self._open()
        return [stores.read_ragged(g["depth"], "uvd", row * num_cams + c, self._cache["depth/uvd"])
                for c in range(num_cams)]


def seconds_per_sample(ds: PairDataset, n: int) -> float:
    t0 = time.perf_counter()
    for i in range(n):
        ds[(i, 1)]
    return (time.perf_counter() - t0) / n


def same_items(a: PairDataset, b: PairDataset, n: int) -> bool:
    def equal(x, y) -> bool:
        if isinstance(x, dict):
            return all(equal(x[k], y[k]) for k in x)
        return torch.equal(x, y) if torch.is_tensor(x) else bool(np.array_equal(x, y))
    return all(equal(a[(i, 1)], b[(i, 1)]) for i in range(n))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ingest", required=True)
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3)
    a = add_out(p).parse_args()
    cfg = load_config(None)
    rows = np.arange(min(a.samples, IngestReader(a.ingest).num_samples))
    sets = {name: PairDataset(cls(a.ingest), rows, cfg.data, STRIDE, train=True, seed=0)
            for name, cls in (("per_key", PerKeyReader), ("columns_once", IngestReader))}
    times = {name: [] for name in sets}
    for _ in range(a.rounds):
        for name, ds in sets.items():
            times[name].append(seconds_per_sample(ds, len(rows)))
    best = {name: min(t) for name, t in times.items()}
    emit({"samples": len(rows), "rounds": a.rounds, "torch_threads": torch.get_num_threads(),
          "s_per_sample": {k: round(v, 4) for k, v in best.items()},
          "ratio_columns_once_over_per_key": round(best["columns_once"] / best["per_key"], 3),
          "items_equal": same_items(sets["per_key"], sets["columns_once"], min(4, len(rows)))}, a.out)


if __name__ == "__main__":
    main()
