"""``sfcli eval``: the nuScenes detection metric of decoded predictions or of any submission file (docs/DESIGN.md section 5).

Ground truth, bicycle racks and ego positions come from ``ingest.zarr`` (global frame, the stored values exactly);
predictions are either per-sample BEV-frame boxes from :func:`pipelines.evaluation.decode.decode` (moved to the global frame
and given attributes by :func:`pipelines.evaluation.decode.global_boxes`) or a devkit-format submission read by
:func:`pipelines.evaluation.submission.load_submission`. :func:`pipelines.evaluation.metrics.evaluate` computes the metric.

Outputs in ``out_dir``: ``results_nusc.json`` (decoded predictions only), ``metrics_summary.json`` and
``metrics_details.json`` (devkit keys), ``plots/pr_curves.png`` and ``plots/tp_errors.png``,
``renders/<k>_<sample token>.png`` (BEV renders of predictions vs GT).

Box order (which decides ties between equal scores) follows the devkit's ``DetectionEval``: for its predefined
split names the submission is read in file order; for a custom split (``splits.json``) the devkit re-reads the
samples in split order (``sample.json`` order), so predictions are regrouped by sample in the store's row
order, which is (scene, time) order: the same wherever ``sample.json`` lists samples by scene and time, as
``sfcli synth`` writes them.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
import zarr
from rich.table import Table

from pipelines.core import stores
from pipelines.core.contract import StageError, StageRun, claim_output, console, dir_bytes
from pipelines.core.precision import cast_batch
from pipelines.core.stores import ragged_offsets, require_complete
from pipelines.data.pairs import PairDataset, collate_pairs
from pipelines.data.volumes import VolumeDataset, collate_volumes
from pipelines.evaluation import plots
from pipelines.evaluation.decode import attribute_names, decode, global_boxes
from pipelines.evaluation.metrics import (
    ATTRIBUTE_INDEX,
    TP_METRICS,
    DetectionConfig,
    DetectionMetrics,
    EvalBoxes,
    MetricData,
    RackBoxes,
)
from pipelines.evaluation.metrics import evaluate as score_detections
from pipelines.evaluation.submission import DEFAULT_META, load_submission, write_metrics, write_submission
from pipelines.model.encoder import EncoderModel
from pipelines.model.fusion import FusionDetector
from pipelines.stages.common import (
    load_stage_checkpoint,
    open_costvolume,
    pick_device,
    resolve_split,
    split_rows,
    stored_config,
)

# Split names the devkit maps to its own scene lists (``nuscenes.utils.splits.create_splits_scenes``).
PREDEFINED_SPLITS = ("train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track")
DEFAULT_SPLIT_SUFFIX = "val"
SUBMISSION_NAME = "results_nusc.json"
TP_HEADERS = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}


# ----------------------------------------------------------------------------- ground truth
def ragged_index(offsets: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value indices ``[M]`` of ``rows`` ``[S]`` of a ragged array and the position in ``rows`` of each ``[M]``."""
    counts = offsets[rows + 1] - offsets[rows]
    sample = np.repeat(np.arange(len(rows)), counts)
    starts = np.repeat(offsets[rows] - (np.cumsum(counts) - counts), counts)
    return starts + np.arange(int(counts.sum())), sample


def read_ragged_rows(group: zarr.Group, names: Sequence[str], rows: np.ndarray) -> tuple[dict, np.ndarray]:
    """Fields ``names`` of a ragged group for ``rows`` ``[S]``: each read once over the rows' span.

    Returns name -> values ``[M, ...]`` (rows' values concatenated in ``rows`` order) and the position in
    ``rows`` of each value ``[M]``. All fields share the first field's offsets (written together).
    """
    offsets = ragged_offsets(group, names[0])
    index, sample = ragged_index(offsets, rows)
    lo, hi = (int(index.min()), int(index.max()) + 1) if len(index) else (0, 0)
    return {n: np.asarray(group[f"{n}/values"][lo:hi])[index - lo] for n in names}, sample


def gt_from_ingest(ingest: zarr.Group, rows: np.ndarray) -> tuple[EvalBoxes, RackBoxes, np.ndarray, list[str]]:
    """GT boxes and bicycle racks of ``rows`` (global frame, the stored values), the LIDAR_TOP ego translation of
    each sample ``[S, 3]`` and the sample tokens ``[S]``; boxes keep their stored (sample_annotation) order."""
    rows = np.asarray(rows, dtype=np.int64)
    tokens = [str(t) for t in np.asarray(ingest["samples/token"].oindex[rows])]
    ego = np.asarray(ingest["samples/lidar_ego2global"].oindex[rows], dtype=np.float64)[:, :3, 3]
    b, sample = read_ragged_rows(ingest["boxes"], ("center_global", "size", "rotation_global", "label",
                                                   "velocity_global", "attribute", "num_pts"), rows)
    gt = EvalBoxes(tuple(tokens), sample, b["center_global"], b["size"], b["rotation_global"], b["label"],
                   b["velocity_global"], b["attribute"], np.full(len(sample), -1.0), b["num_pts"])
    r, rack_sample = read_ragged_rows(ingest["racks"], ("center_global", "size", "rotation_global"), rows)
    return gt, RackBoxes(rack_sample, r["center_global"], r["size"], r["rotation_global"]), ego, tokens


# ----------------------------------------------------------------------------- predictions
def predictions_to_boxes(preds: Sequence[Mapping[str, np.ndarray | torch.Tensor]], ingest: zarr.Group,
                         rows: np.ndarray) -> EvalBoxes:
    """Per-row BEV-frame detections (``decode.decode`` dicts: center [M, 3], size [M, 3], yaw [M], velocity
    [M, 2], label [M], score [M]) -> global-frame :class:`EvalBoxes` over ``rows``' samples, grouped by sample,
    attributes from speed."""
    rows = np.asarray(rows, dtype=np.int64)
    if len(preds) != len(rows):
        raise ValueError(f"predictions_to_boxes: {len(preds)} prediction sets for {len(rows)} samples")
    tokens = tuple(str(t) for t in np.asarray(ingest["samples/token"].oindex[rows]))
    ego2global = np.asarray(ingest["samples/lidar_ego2global"].oindex[rows], dtype=np.float64)
    parts = [global_boxes(p, e2g) for p, e2g in zip(preds, ego2global)]
    if not parts:
        return EvalBoxes.empty(tokens)
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    attrs = [ATTRIBUTE_INDEX.get(a, -1) for a in attribute_names(cat["label"], cat["speed"])]
    sample = np.repeat(np.arange(len(parts)), [len(p["score"]) for p in parts])
    return EvalBoxes(tokens, sample, cat["translation"], cat["size"], cat["rotation"], cat["label"],
                     cat["velocity"], attrs, cat["score"])


def devkit_box_order(pred: EvalBoxes, split: str) -> EvalBoxes:
    """Rows in the order the devkit's ``DetectionEval`` sees them for ``split`` (see module docstring)."""
    if split in PREDEFINED_SPLITS:
        return pred
    return pred.select(np.argsort(pred.sample, kind="stable"))


def check_box_counts(pred: EvalBoxes, cfg: DetectionConfig) -> None:
    """At most ``cfg.max_boxes_per_sample`` predictions per sample (the devkit's rule)."""
    counts = np.bincount(pred.sample, minlength=len(pred.sample_tokens))
    if len(counts) and counts.max() > cfg.max_boxes_per_sample:
        s = int(np.argmax(counts))
        raise StageError(f"predictions: sample {pred.sample_tokens[s]} has {counts[s]} boxes, at most "
                         f"{cfg.max_boxes_per_sample} allowed; decode with max_boxes <= {cfg.max_boxes_per_sample}")


# ----------------------------------------------------------------------------- figures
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


# ----------------------------------------------------------------------------- report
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


# ----------------------------------------------------------------------------- the stage
def load_predictions(ingest: zarr.Group, rows: np.ndarray, tokens: list[str], cfg: DetectionConfig,
                     preds: Sequence[Mapping] | None, submission: Path | None,
                     out_dir: Path) -> tuple[EvalBoxes, dict]:
    """Predictions over the split's samples and the submission meta; decoded ones are also written out as
    ``results_nusc.json``."""
    if submission is not None:
        return load_submission(submission, tuple(tokens), cfg.max_boxes_per_sample)
    pred = predictions_to_boxes(preds, ingest, rows)
    check_box_counts(pred, cfg)
    write_submission(out_dir / SUBMISSION_NAME, pred, DEFAULT_META)
    return pred, dict(DEFAULT_META)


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
    with run.phase("plots"):
        write_plots(out_dir, metrics, data)
    with run.phase("renders"):
        e2g = np.asarray(ingest["samples/lidar_ego2global"].oindex[rows], dtype=np.float64)
        write_renders(out_dir, gt, pred, e2g, renders)
    summary = json.loads((out_dir / "metrics_summary.json").read_text())
    _finish(run, summary, len(rows), out_dir)
    return summary


def _finish(run: StageRun, summary: dict, n: int, out_dir: Path) -> None:
    """Print the metric tables and fill ``run``'s closing summary."""
    if not run.quiet:
        for table in metrics_tables(summary):
            console.print(table)
    run.items, run.item_name = n, "samples"
    run.bytes_written = dir_bytes(out_dir)
    run.extra.update({"mAP": f"{summary['mean_ap']:.4f}", "NDS": f"{summary['nd_score']:.4f}",
                      "outputs": str(out_dir)})


def evaluate(ingest_url: str, out_dir: Path, *, split: str | None, costvolume_url: str | None,
             checkpoint: Path | None, submission: Path | None, device: str, run: StageRun,
             overwrite: bool = False) -> dict:
    """``sfcli eval``: a head checkpoint on a costvolume store, or any submission file, against ingest GT."""

    if (submission is None) == (checkpoint is None):
        raise StageError("pass either --checkpoint (with --costvolume) or --submission")
    out_dir = Path(out_dir)
    claim_output(out_dir, overwrite, False, True if (out_dir / "metrics_summary.json").is_file() else None)
    if submission is not None:
        summary = run_eval(ingest_url, out_dir, split, run, submission=Path(submission))
        return {"metrics": summary, **run.print_summary()}
    if costvolume_url is None:
        raise StageError("--costvolume is required with --checkpoint")
    cv = open_costvolume(costvolume_url, ingest_url)
    ckpt = load_stage_checkpoint(Path(checkpoint), "head", "sfcli train --costvolume ...")
    if ckpt["frames"] != int(cv.attrs["frames"]):
        raise StageError(f"{checkpoint}: trained on {ckpt['frames']} history frames, {costvolume_url} has "
                         f"{cv.attrs['frames']}; rerun `sfcli costvolume --frames {ckpt['frames']}` and evaluate "
                         f"on that store")
    cfg = stored_config(ckpt["config"])
    dev = pick_device(device)
    model = FusionDetector(cfg, ckpt["frames"]).to(dev)
    model.load_state_dict(ckpt["ema"] if ckpt.get("ema") else ckpt["model"])
    rows = split_rows(stores.open_store(ingest_url), split, DEFAULT_SPLIT_SUFFIX)
    ds = VolumeDataset(costvolume_url, ingest_url, rows, cfg, train=False)
    with run.phase("predict"):
        preds = predict(model, ds, cfg.train.batch_size, dev, lambda it, n: run.track(it, n, "batches"))
    with run.phase("metric"):
        summary = run_eval(ingest_url, out_dir, split, run, preds=preds)
    run.items, run.item_name = len(rows), "samples"
    return {"metrics": summary, **run.print_summary()}


def predict(model: FusionDetector, dataset: VolumeDataset, batch_size: int, device: torch.device,
            progress=lambda it, n: it) -> list[dict[str, np.ndarray]]:
    """Decoded BEV-frame boxes (numpy dicts, best first) for every row of ``dataset``, in order."""
    def head_maps(items: list[dict]) -> list[dict[str, torch.Tensor]]:
        batch = collate_volumes(items)
        return model({"volume": batch["volume"].to(device), "ages": batch["ages"].to(device)})
    return _decoded(model, dataset, batch_size, head_maps, progress)


def predict_frames(model: EncoderModel, dataset: PairDataset, batch_size: int,
                   device: torch.device) -> list[dict[str, np.ndarray]]:
    """The phase-1 (single-frame + stereo) detector's decoded BEV-frame boxes for every row of ``dataset``."""
    dtype = next(model.parameters()).dtype
    return _decoded(model, dataset, batch_size, lambda items: model(cast_batch(collate_pairs(items), device, dtype))[0])


@torch.no_grad()
def _decoded(model: torch.nn.Module, dataset: torch.utils.data.Dataset, batch_size: int,
             head_maps: Callable[[list[dict]], list[dict[str, torch.Tensor]]],
             progress=lambda it, n: it) -> list[dict[str, np.ndarray]]:
    """Decoded boxes of every row of ``dataset``: ``head_maps`` turns a list of items into the head's maps."""
    model.eval()
    out: list[dict[str, np.ndarray]] = []
    starts = range(0, len(dataset), batch_size)
    for s in progress(starts, len(starts)):
        maps = head_maps([dataset[(i, 0)] for i in range(s, min(s + batch_size, len(dataset)))])
        out += [{k: v.cpu().numpy() for k, v in d.items()} for d in decode(maps, model.grid)]
    return out


class HeldOutSplit:
    """One split's ground truth, read once, and the metric of decoded predictions on it, exactly as
    :func:`run_eval` computes it (``sfcli train --eval-every`` scores the same split many times)."""

    def __init__(self, ingest: zarr.Group, split: str | None = None) -> None:
        self.ingest = ingest
        self.name = resolve_split(list(ingest.attrs.get("splits", [])), split, DEFAULT_SPLIT_SUFFIX)
        self.rows = split_rows(ingest, self.name, DEFAULT_SPLIT_SUFFIX)
        self.gt, self.racks, self.ego, self.tokens = gt_from_ingest(ingest, self.rows)

    def scores(self, preds: Sequence[Mapping]) -> dict[str, float]:
        """mAP, NDS and the mean TP errors of ``preds`` (one decoded dict per row of the split, in row order)."""
        cfg = DetectionConfig.cvpr_2019()
        pred = devkit_box_order(predictions_to_boxes(preds, self.ingest, self.rows), self.name)
        check_box_counts(pred, cfg)
        metrics, _ = score_detections(self.gt, self.racks, pred, self.ego, cfg)
        return {"mean_ap": metrics.mean_ap, "nd_score": metrics.nd_score, **metrics.tp_errors}
