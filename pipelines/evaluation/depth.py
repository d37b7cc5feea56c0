"""The depth quality of a phase-1 encoder: its depth (centre of the most probable bin) against LiDAR at stride 16,
mono only and mono + stereo, by distance band (``sfcli features --depth-report``).
"""
from __future__ import annotations

import numpy as np
import torch
from rich.table import Table

from pipelines.core import stores
from pipelines.core.contract import StageRun, console
from pipelines.data.pairs import PairDataset
from pipelines.data.reader import IngestReader
from pipelines.data.splits import split_rows
from pipelines.model.checkpoints import encoder_model
from pipelines.model.encoder import STRIDE

# m: LiDAR depth bands of the depth report (the last holds every point)
REPORT_DEPTH_BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, 58.0), (0.0, float("inf")))


def depth_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, dict[str, float]]:
    """abs-rel, RMSE and delta < 1.25 of depths ``[P]`` against LiDAR ``[P]`` (metres), per distance band."""
    out = {}
    for lo, hi in REPORT_DEPTH_BANDS:
        m = (target >= lo) & (target < hi)
        p, t = pred[m], target[m]
        name = f"{lo:g}-{hi:g} m" if np.isfinite(hi) else "all"
        out[name] = {"abs_rel": float(np.mean(np.abs(p - t) / t)) if m.any() else float("nan"),
                     "rmse": float(np.sqrt(np.mean((p - t) ** 2))) if m.any() else float("nan"),
                     "delta_1.25": float(np.mean(np.maximum(p / t, t / p) < 1.25)) if m.any() else float("nan"),
                     "points": int(m.sum())}
    return out


@torch.no_grad()
def depth_report(ingest: str, ckpt: dict, device: torch.device, run: StageRun, split: str | None = None, *,
                 dataroot: str | None = None) -> dict:
    """Depth (centre of the most probable bin) vs LiDAR at stride 16, mono only and mono + stereo, same weights."""

    cfg, model = encoder_model(ckpt)
    model.to(device)
    reader = IngestReader(ingest, dataroot)
    rows = split_rows(stores.open_store(ingest), split, "val")
    ds = PairDataset(reader, rows, cfg.data, STRIDE, train=False)
    depths = model.depths.cpu().numpy()
    preds: dict[str, list[np.ndarray]] = {"mono": [], "mono+stereo": []}  # per sample: depths [valid pixels]
    targets = []
    for i in run.track(range(len(rows)), len(rows), "depth report"):
        batch = {k: v[None].to(device) for k, v in ds[(i, 0)].items() if torch.is_tensor(v)}
        out = model.encode(batch)
        target = batch["depth"][0].cpu().numpy()  # N x h x w
        valid = (target >= cfg.model.depth_min) & (target < cfg.model.depth_max)
        targets.append(target[valid])
        for name, logits in (("mono", out.mono_logits), ("mono+stereo", out.depth_logits)):
            preds[name].append(depths[logits[0].argmax(1).cpu().numpy()][valid])
    target = np.concatenate(targets)
    report = {name: depth_metrics(np.concatenate(p), target) for name, p in preds.items()}
    print_depth_report(report, run)
    return report


def print_depth_report(report: dict, run: StageRun) -> None:
    """The report as a table on the console (nothing under ``run.quiet``)."""
    if run.quiet:
        return
    t = Table("model", "band", "abs-rel", "RMSE (m)", "δ<1.25", "points", title="depth vs LiDAR (stride 16)")
    for name, bands in report.items():
        for band, m in bands.items():
            t.add_row(name, band, f"{m['abs_rel']:.3f}", f"{m['rmse']:.2f}", f"{m['delta_1.25']:.3f}",
                      str(m["points"]))
    console.print(t)
