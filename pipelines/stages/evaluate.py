"""``sfcli eval``: the nuScenes detection metric of a phase-2 checkpoint on a costvolume store, or of any submission
file (docs/DESIGN.md section 5).

The driver checks its arguments and inputs, predicts (:func:`pipelines.evaluation.heldout.predict`) and writes the
report (:func:`pipelines.evaluation.report.run_eval`: ``results_nusc.json``, ``metrics_summary.json``,
``metrics_details.json``, ``plots/``, ``renders/``).
"""
from __future__ import annotations

from pathlib import Path

from pipelines.core import stores
from pipelines.core.contract import StageError, StageRun, claim_output
from pipelines.data.history_store import VolumeDataset
from pipelines.data.splits import split_rows
from pipelines.evaluation.heldout import DEFAULT_SPLIT_SUFFIX, predict
from pipelines.evaluation.report import run_eval
from pipelines.model.checkpoints import fusion_model, load_fusion_checkpoint, require_same_encoder, weights_name
from pipelines.stages.common import open_costvolume, pick_device


def evaluate(ingest_url: str, out_dir: Path, *, split: str | None, costvolume_url: str | None,
             checkpoint: Path | None, submission: Path | None, device: str, run: StageRun,
             overwrite: bool = False) -> dict:
    """``sfcli eval``: a phase-2 checkpoint on a costvolume store, or any submission file, against ingest GT."""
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
    require_same_encoder(ckpt, Path(checkpoint), stores.upstream_fingerprint(cv, "encoder"), costvolume_url)
    dev = pick_device(device)
    model = fusion_model(ckpt, dev)
    run.extra["weights"] = weights_name(ckpt)
    rows = split_rows(stores.open_store(ingest_url), split, DEFAULT_SPLIT_SUFFIX)
    ds = VolumeDataset(costvolume_url, ingest_url, rows, model.cfg, train=False)
    with run.phase("predict"):
        preds = predict(model, ds, model.cfg.train_fusion.batch_size, dev, lambda it, n: run.track(it, n, "batches"))
    with run.phase("metric"):
        summary = run_eval(ingest_url, out_dir, split, run, preds=preds)
    run.items, run.item_name = len(rows), "samples"
    return {"metrics": summary, **run.print_summary()}


def check_frames(ckpt: dict, checkpoint: Path, frames: int, costvolume_url: str) -> None:
    """Refuse a phase-2 checkpoint trained on another T than the costvolume store's."""
    if ckpt["frames"] != int(frames):
        raise StageError(f"{checkpoint}: trained on {ckpt['frames']} history frames, {costvolume_url} has "
                         f"{frames}; rerun `sfcli costvolume --frames {ckpt['frames']}` and evaluate on that store")
