"""The report of ``sfcli eval`` (and of ``sfcli detect`` on a whole split): metric files, figures, tables.

Outputs in ``out_dir``: ``results_nusc.json`` (decoded predictions only), ``metrics_summary.json`` and
``metrics_details.json`` (devkit keys), ``heading_errors.json`` (:mod:`pipelines.evaluation.heading`),
``plots/pr_curves.png`` and ``plots/tp_errors.png``,
``renders/<k>_<sample token>.png`` (BEV renders of predictions vs GT).
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import zarr
from rich.table import Table

from pipelines.core.contract import StageError, StageRun, console, dir_bytes
from pipelines.core.stores import array_at, require_complete
from pipelines.evaluation import plots
from pipelines.evaluation.heading import flip_line, heading_errors
from pipelines.evaluation.heldout import HeldOutSplit, check_box_counts, devkit_box_order, predictions_to_boxes
from pipelines.evaluation.metrics import (
    TP_METRICS,
    DetectionConfig,
    DetectionMetrics,
    EvalBoxes,
    MetricData,
    score_detections,
)
from pipelines.evaluation.submission import DEFAULT_META, load_submission, write_metrics, write_submission

SUBMISSION_NAME = "results_nusc.json"


TP_HEADERS = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}


def write_plots(out_dir: Path, metrics: DetectionMetrics, data: Mapping[tuple[str, float], MetricData]) -> list[Path]:
    """``plots/pr_curves.png`` (PR curves per class and threshold) and ``plots/tp_errors.png``."""
    cfg = metrics.cfg
    pr = plots.pr_figure(data, metrics.label_aps, cfg.min_recall, cfg.min_precision,
                         f"Precision-recall per class at {', '.join(f'{t:g}' for t in cfg.dist_ths)} m  "
                         f"(mAP {metrics.mean_ap:.4f})")
    tp = plots.tp_figure(metrics.label_tp_errors, f"TP errors at {cfg.dist_th_tp:g} m  (NDS {metrics.nd_score:.4f})")
    return [plots.write_png(out_dir / "plots" / "pr_curves.png", pr),
            plots.write_png(out_dir / "plots" / "tp_errors.png", tp)]


def render_rows(n_samples: int, renders: int) -> np.ndarray:
    """Up to ``renders`` sample positions ``[K]`` spread evenly over a split of ``n_samples``."""
    if renders <= 0 or n_samples == 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.linspace(0, n_samples - 1, min(renders, n_samples)).round().astype(np.int64))


def write_renders(out_dir: Path, gt: EvalBoxes, pred: EvalBoxes, ego2global: np.ndarray, renders: int) -> list[Path]:
    """BEV renders of predictions vs GT for ``renders`` samples; ``ego2global [S, 4, 4]`` per split sample."""
    paths = []
    for k, s in enumerate(render_rows(len(gt.sample_tokens), renders)):
        g, p = gt.select(gt.sample == s), pred.select(pred.sample == s)
        img = plots.bev_figure(plots.bev_footprints(g.translation, g.size, g.rotation, ego2global[s]),
                               plots.bev_footprints(p.translation, p.size, p.rotation, ego2global[s]), p.score,
                               f"sample {s + 1}/{len(gt.sample_tokens)}  {gt.sample_tokens[s]}  "
                               f"GT {len(g)}  predictions {len(p)}")
        paths.append(plots.write_png(out_dir / "renders" / f"{k:02d}_{gt.sample_tokens[s]}.png", img))
    return paths


def _cell(x: float) -> str:
    return "-" if np.isnan(x) else f"{x:.4f}"


def metrics_tables(summary: Mapping) -> tuple[Table, Table]:
    """Rich tables of a ``metrics_summary.json`` dict: per class AP and TP errors, then the summary metrics."""
    per_class = Table(title="nuScenes detection: per class", title_justify="left")
    for header in ("class", "AP") + tuple(TP_HEADERS[m] for m in TP_METRICS):
        per_class.add_column(header, justify="left" if header == "class" else "right")
    for name, ap in summary["mean_dist_aps"].items():
        tp = summary["label_tp_errors"][name]
        per_class.add_row(name, _cell(ap), *(_cell(tp[m]) for m in TP_METRICS))
    total = Table(title="nuScenes detection: summary", title_justify="left")
    headers = ("mAP",) + tuple(f"m{TP_HEADERS[m]}" for m in TP_METRICS) + ("NDS",)
    for header in headers:
        total.add_column(header, justify="right")
    total.add_row(_cell(summary["mean_ap"]), *(_cell(summary["tp_errors"][m]) for m in TP_METRICS),
                  _cell(summary["nd_score"]))
    return per_class, total


def load_predictions(ingest: zarr.Group, rows: np.ndarray, tokens: list[str], cfg: DetectionConfig,
                     preds: Sequence[Mapping] | None, submission: Path | None,
                     out_dir: Path) -> tuple[EvalBoxes, dict]:
    """Predictions over the split's samples and the submission meta; decoded ones are also written out as
    ``results_nusc.json``."""
    if submission is not None:
        return load_submission(submission, tuple(tokens), cfg.max_boxes_per_sample)
    assert preds is not None  # run_eval gives exactly one of preds, submission
    pred = predictions_to_boxes(preds, ingest, rows)
    check_box_counts(pred, cfg)
    write_submission(out_dir / SUBMISSION_NAME, pred, DEFAULT_META)
    return pred, dict(DEFAULT_META)


HEADING_NAME = "heading_errors.json"  # per class: matched pairs, mean yaw error, share of front/back flips


def run_eval(ingest_url: str, out_dir: Path, split: str | None, run: StageRun,
             preds: Sequence[Mapping] | None = None, submission: Path | None = None, renders: int = 4) -> dict:
    """Evaluate decoded ``preds`` (one dict per split sample, store row order) or a ``submission`` file on a split.

    Writes the files listed in the module docstring into ``out_dir``, prints the metric tables (unless the run
    is quiet) and returns the content of ``metrics_summary.json`` (devkit keys, thresholds as strings, ``meta``).
    """
    if (preds is None) == (submission is None):
        raise StageError("eval: give exactly one of decoded predictions or --submission FILE")
    out_dir = Path(out_dir)
    cfg = DetectionConfig.cvpr_2019()
    with run.phase("load"):
        ingest = require_complete(ingest_url, "ingest", f"sfcli ingest DATAROOT --out {ingest_url}")
        held = HeldOutSplit(ingest, split)
        name, rows, gt, racks, ego, tokens = held.name, held.rows, held.gt, held.racks, held.ego, held.tokens
        out_dir.mkdir(parents=True, exist_ok=True)
        pred, meta = load_predictions(ingest, rows, tokens, cfg, preds, submission, out_dir)
        pred = devkit_box_order(pred, name)
    run.say(f"{len(tokens)} samples of split {name}: {len(gt)} GT boxes, {len(pred)} predictions")
    with run.phase("metric"):
        metrics, data = score_detections(gt, racks, pred, ego, cfg)
        write_metrics(out_dir, metrics, data, meta)
        headings = heading_errors(gt, racks, pred, ego, cfg)
        (out_dir / HEADING_NAME).write_text(json.dumps(headings, indent=2))
    run.say(flip_line(headings))
    with run.phase("plots"):
        write_plots(out_dir, metrics, data)
    with run.phase("renders"):
        e2g = np.asarray(array_at(ingest, "samples/lidar_ego2global").oindex[rows], dtype=np.float64)
        write_renders(out_dir, gt, pred, e2g, renders)
    summary = json.loads((out_dir / "metrics_summary.json").read_text())
    _summarise(run, summary, len(rows), out_dir)
    return summary


def _summarise(run: StageRun, summary: dict, n: int, out_dir: Path) -> None:
    """Print the metric tables and fill ``run``'s closing summary."""
    if not run.quiet:
        for table in metrics_tables(summary):
            console.print(table)
    run.items, run.item_name = n, "samples"
    run.bytes_written = dir_bytes(out_dir)
    run.extra.update({"mAP": f"{summary['mean_ap']:.4f}", "NDS": f"{summary['nd_score']:.4f}",
                      "outputs": str(out_dir)})
