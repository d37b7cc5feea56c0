"""``sfcli eval``: the nuScenes detection metric of a phase-2 checkpoint on a costvolume store, or of any submission
file (docs/DESIGN.md section 5).

The driver checks its arguments and inputs, predicts (:func:`pipelines.evaluation.heldout.predict`) and writes the
report (:func:`pipelines.evaluation.report.run_eval`: ``results_nusc.json``, ``metrics_summary.json``,
``metrics_details.json``, ``plots/``, ``renders/``).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from pipelines.core import stores
from pipelines.core.contract import StageError, StageRun, claim_output
from pipelines.data.end_to_end import EndToEndDataset
from pipelines.data.history_store import VolumeDataset
from pipelines.data.reader import IngestReader
from pipelines.data.splits import split_rows
from pipelines.evaluation.heldout import DEFAULT_SPLIT_SUFFIX, predict, predict_frames
from pipelines.evaluation.report import run_eval
from pipelines.model.checkpoints import (
    end_to_end_model,
    fusion_model,
    load_encoder_checkpoint,
    load_fusion_checkpoint,
    require_history_encoder,
    require_same_encoder,
    weights_name,
)
from pipelines.model.encoder import STRIDE
from pipelines.stages.common import open_costvolume, pick_device


def evaluate(ingest_url: str, out_dir: Path, *, split: str | None, costvolume_url: str | None,
             checkpoint: Path | None, submission: Path | None, device: str, run: StageRun,
             overwrite: bool = False, encoder: Path | None = None, dataroot: str | None = None) -> dict:
    """``sfcli eval``: a phase-2 checkpoint on a costvolume store, or any submission file, against ingest GT. With
    ``encoder`` (the end-to-end phase 2's fine-tuned encoder) the current keyframe is read from its images through
    it and only the T previous maps come from the store, which may be the one that phase 2 trained on."""
    if (submission is None) == (checkpoint is None):
        raise StageError("pass either --fusion (with --costvolume) or --submission")
    out_dir = Path(out_dir)
    claim_output(out_dir, overwrite, False, True if (out_dir / "metrics_summary.json").is_file() else None)
    if submission is not None:
        summary = run_eval(ingest_url, out_dir, split, run, submission=Path(submission))
        return {"metrics": summary, **run.print_summary()}
    if costvolume_url is None:
        raise StageError("--costvolume is required with --fusion")
    cv = open_costvolume(costvolume_url, ingest_url)
    ckpt = load_fusion_checkpoint(Path(checkpoint))
    check_frames(ckpt, checkpoint, cv.attrs["frames"], costvolume_url)
    dev = pick_device(device)
    run.extra["weights"] = weights_name(ckpt)
    rows = split_rows(stores.open_store(ingest_url), split, DEFAULT_SPLIT_SUFFIX)
    progress = lambda it, n: run.track(it, n, "batches")  # noqa: E731
    with run.phase("predict"):
        if encoder is None:
            require_same_encoder(ckpt, Path(checkpoint), stores.upstream_fingerprint(cv, "encoder"), costvolume_url)
            model = fusion_model(ckpt, dev)
            ds = VolumeDataset(costvolume_url, ingest_url, rows, model.cfg, train=False)
            preds = predict(model, ds, model.cfg.train_fusion.batch_size, dev, progress)
        else:
            preds = _predict_from_images(ckpt, Path(checkpoint), Path(encoder), history=costvolume_url,
                                         store_encoder=stores.upstream_fingerprint(cv, "encoder"),
                                         ingest_url=ingest_url, rows=rows, dev=dev, progress=progress,
                                         dataroot=dataroot)
    with run.phase("metric"):
        summary = run_eval(ingest_url, out_dir, split, run, preds=preds)
    run.items, run.item_name = len(rows), "samples"
    return {"metrics": summary, **run.print_summary()}


def _predict_from_images(ckpt: dict, checkpoint: Path, encoder: Path, *, history: str, store_encoder: str | None,
                         ingest_url: str, rows: np.ndarray, dev: torch.device, progress: Callable,
                         dataroot: str | None) -> list[dict]:
    """The end-to-end detector's predictions: the current keyframe through ``encoder``, the history from the store
    at ``history`` (built with encoder ``store_encoder``)."""
    enc = load_encoder_checkpoint(encoder)
    require_same_encoder(ckpt, checkpoint, str(enc["fingerprint"]), str(encoder))
    require_history_encoder(ckpt, checkpoint, store_encoder, encoder=str(enc["fingerprint"]), store=history)
    model = end_to_end_model(enc, ckpt, dev)
    ds = EndToEndDataset(history, IngestReader(ingest_url, dataroot), rows, model.cfg, STRIDE, train=False)
    return predict_frames(model, ds, model.cfg.train_fusion.batch_size, dev, progress=progress)


def check_frames(ckpt: dict, checkpoint: Path, frames: int, costvolume_url: str) -> None:
    """Refuse a phase-2 checkpoint trained on another T than the costvolume store's."""
    if ckpt["frames"] != int(frames):
        raise StageError(f"{checkpoint}: trained on {ckpt['frames']} history frames, {costvolume_url} has "
                         f"{frames}; rerun `sfcli costvolume --frames {ckpt['frames']}` and evaluate on that store")
