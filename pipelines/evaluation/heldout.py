"""Held-out scoring: a split's ground truth read once from ``ingest.zarr``, predictions on it, and their metric.

Ground truth, bicycle racks and ego positions come from ``ingest.zarr`` (global frame, the stored values exactly);
predictions are per-sample BEV-frame boxes from :func:`pipelines.evaluation.decode.decode` (moved to the global
frame and given attributes by :func:`pipelines.evaluation.decode.global_boxes`).
:func:`pipelines.evaluation.metrics.score_detections` computes the metric.

Box order (which decides ties between equal scores) follows the devkit's ``DetectionEval``: for its predefined
split names the submission is read in file order; for a custom split (``splits.json``) the devkit re-reads the
samples in split order (``sample.json`` order), so predictions are regrouped by sample in the store's row
order, which is (scene, time) order: the same wherever ``sample.json`` lists samples by scene and time, as
``sfcli synth`` writes them.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Protocol, cast

import numpy as np
import torch
import zarr

from pipelines.core.contract import StageError
from pipelines.core.precision import cast_batch
from pipelines.core.stores import array_at, group_at, ragged_offsets
from pipelines.data.history_store import VolumeDataset, collate_volumes
from pipelines.data.pairs import collate_pairs
from pipelines.data.splits import resolve_split, split_rows
from pipelines.evaluation.decode import attribute_names, decode, global_boxes
from pipelines.evaluation.metrics import ATTRIBUTE_INDEX, DetectionConfig, EvalBoxes, RackBoxes, score_detections
from pipelines.model.encoder import EncoderModel
from pipelines.model.fusion import FusionDetector

# Split names the devkit maps to its own scene lists (``nuscenes.utils.splits.create_splits_scenes``).
PREDEFINED_SPLITS = ("train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track")


DEFAULT_SPLIT_SUFFIX = "val"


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
    return {n: np.asarray(array_at(group, f"{n}/values")[lo:hi])[index - lo] for n in names}, sample


def gt_from_ingest(ingest: zarr.Group, rows: np.ndarray) -> tuple[EvalBoxes, RackBoxes, np.ndarray, list[str]]:
    """GT boxes and bicycle racks of ``rows`` (global frame, the stored values), the LIDAR_TOP ego translation of
    each sample ``[S, 3]`` and the sample tokens ``[S]``; boxes keep their stored (sample_annotation) order."""
    rows = np.asarray(rows, dtype=np.int64)
    tokens = [str(t) for t in np.asarray(array_at(ingest, "samples/token").oindex[rows])]
    ego = np.asarray(array_at(ingest, "samples/lidar_ego2global").oindex[rows], dtype=np.float64)[:, :3, 3]
    b, sample = read_ragged_rows(group_at(ingest, "boxes"), ("center_global", "size", "rotation_global", "label",
                                                                "velocity_global", "attribute", "num_pts"), rows)
    gt = EvalBoxes(tuple(tokens), sample, b["center_global"], b["size"], b["rotation_global"], b["label"],
                   b["velocity_global"], b["attribute"], np.full(len(sample), -1.0), b["num_pts"])
    r, rack_sample = read_ragged_rows(group_at(ingest, "racks"), ("center_global", "size", "rotation_global"), rows)
    return gt, RackBoxes(rack_sample, r["center_global"], r["size"], r["rotation_global"]), ego, tokens


def predictions_to_boxes(preds: Sequence[Mapping[str, np.ndarray | torch.Tensor]], ingest: zarr.Group,
                         rows: np.ndarray) -> EvalBoxes:
    """Per-row BEV-frame detections (``decode.decode`` dicts: center [M, 3], size [M, 3], yaw [M], velocity
    [M, 2], label [M], score [M]) -> global-frame :class:`EvalBoxes` over ``rows``' samples, grouped by sample,
    attributes from speed."""
    rows = np.asarray(rows, dtype=np.int64)
    if len(preds) != len(rows):
        raise ValueError(f"predictions_to_boxes: {len(preds)} prediction sets for {len(rows)} samples")
    tokens = tuple(str(t) for t in np.asarray(array_at(ingest, "samples/token").oindex[rows]))
    ego2global = np.asarray(array_at(ingest, "samples/lidar_ego2global").oindex[rows], dtype=np.float64)
    parts = [global_boxes(p, e2g) for p, e2g in zip(preds, ego2global)]
    if not parts:
        return EvalBoxes.empty(tokens)
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    attrs = np.array([ATTRIBUTE_INDEX.get(a, -1) for a in attribute_names(cat["label"], cat["speed"])], dtype=np.int64)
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


class SizedDataset(Protocol):
    """What prediction reads of a dataset: its length and ``dataset[(index, epoch)]``."""

    def __len__(self) -> int: ...

    def __getitem__(self, key: tuple[int, int]) -> dict: ...


def predict(model: FusionDetector, dataset: VolumeDataset, batch_size: int, device: torch.device,
            progress=lambda it, n: it) -> list[dict[str, np.ndarray]]:
    """Decoded BEV-frame boxes (numpy dicts, best first) for every row of ``dataset``, in order."""
    def head_maps(items: list[dict]) -> list[dict[str, torch.Tensor]]:
        batch = collate_volumes(items)
        return model({"volume": batch["volume"].to(device), "ages": batch["ages"].to(device)})
    return _decoded(model, dataset, batch_size, head_maps, progress)


def predict_frames(model: EncoderModel, dataset: SizedDataset, batch_size: int, device: torch.device, *,
                   progress=lambda it, n: it) -> list[dict[str, np.ndarray]]:
    """The decoded BEV-frame boxes for every row of ``dataset`` of a detector that reads images: phase 1's
    (single-frame + stereo, a :class:`PairDataset`), or the end-to-end phase 2's (an ``EndToEndDataset``)."""
    dtype = next(model.parameters()).dtype
    return _decoded(model, dataset, batch_size,
                    lambda items: model(cast_batch(collate_pairs(items), device, dtype))[0], progress)


@torch.no_grad()
def _decoded(model: FusionDetector | EncoderModel, dataset: SizedDataset, batch_size: int,
             head_maps: Callable[[list[dict]], list[dict[str, torch.Tensor]]],
             progress=lambda it, n: it) -> list[dict[str, np.ndarray]]:
    """Decoded boxes of every row of ``dataset``: ``head_maps`` turns a list of items into the head's maps."""
    model.eval()
    out: list[dict[str, np.ndarray]] = []
    starts = range(0, len(dataset), batch_size)
    for s in progress(starts, len(starts)):
        maps = head_maps([dataset[(i, 0)] for i in range(s, min(s + batch_size, len(dataset)))])
        out += [{k: v.cpu().numpy() for k, v in d.items()} for d in decode(maps, model.grid, model.cfg.decode)]
    return out


class HeldOutSplit:
    """One split's ground truth, read once, and the metric of decoded predictions on it, exactly as
    :func:`run_eval` computes it (``sfcli train --eval-every`` scores the same split many times)."""

    def __init__(self, ingest: zarr.Group, split: str | None = None) -> None:
        self.ingest = ingest
        names = cast(list[str], ingest.attrs.get("splits", []))  # the store's split names (a JSON list)
        self.name = resolve_split(list(names), split, DEFAULT_SPLIT_SUFFIX)
        self.rows = split_rows(ingest, self.name, DEFAULT_SPLIT_SUFFIX)
        self.gt, self.racks, self.ego, self.tokens = gt_from_ingest(ingest, self.rows)

    def scores(self, preds: Sequence[Mapping]) -> dict[str, float]:
        """mAP, NDS and the mean TP errors of ``preds`` (one decoded dict per row of the split, in row order)."""
        cfg = DetectionConfig.cvpr_2019()
        pred = devkit_box_order(predictions_to_boxes(preds, self.ingest, self.rows), self.name)
        check_box_counts(pred, cfg)
        metrics, _ = score_detections(self.gt, self.racks, pred, self.ego, cfg)
        return {"mean_ap": metrics.mean_ap, "nd_score": metrics.nd_score, **metrics.tp_errors}
