"""The nuScenes detection metric (docs/DESIGN.md section 5), vectorised, agreeing with nuscenes-devkit 1.2.0.

mAP over centre-distance thresholds 0.5 / 1 / 2 / 4 m, TP errors ATE / ASE / AOE / AVE / AAE at 2 m, and NDS,
computed on columnar :class:`EvalBoxes` that hold every box of a split at once (global frame).

Devkit behaviour reproduced exactly (``eval/common/loaders.py``, ``eval/detection/algo.py``):
- filters: xy distance to the sample's LIDAR_TOP ego position ``< class_range`` (strict), GT with
  ``num_pts == 0`` dropped (predictions carry -1), bicycles and motorcycles (GT and predictions) whose centre
  lies inside a ``static_object.bicycle_rack`` GT box of the same sample dropped (3D test, full rotation);
- matching: predictions of a class by descending score, ties broken by the *later* box first (the devkit
  reverses an ascending sort of ``(score, index)``); each takes the closest untaken GT of its sample and
  class, the first in GT order among equally close ones, and is a TP when that distance is ``< dist_th``;
- 101-point recall interpolation, ``cummean`` of the TP errors re-sampled on the confidence grid,
  ``calc_ap`` / ``calc_tp`` with ``min_recall`` / ``min_precision``, and the NaN rules for cones and barriers.

Box order matters for ties: rows of a container are in the devkit's ``EvalBoxes.all`` order, i.e. grouped
by sample in order of the sample's first row (a submission file's order, see ``pipelines.evaluation.submission``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import cast

import numpy as np

from pipelines.core.contract import StageError
from pipelines.core.geometry import in_boxes, quat_to_matrix, quat_to_yaw
from pipelines.core.vocabulary import ATTRIBUTE_NAMES, CLASS_INDEX, CLASS_RANGE, DETECTION_CLASSES

NELEM = 101  # recall operating points 0, 0.01, ..., 1
TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
_MD_ERRORS = ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err")  # MetricData's (devkit) field order
# TP errors that are undefined for a class (reported as NaN and left out of the means).
SKIPPED_TP: dict[str, tuple[str, ...]] = {
    "traffic_cone": ("attr_err", "vel_err", "orient_err"),
    "barrier": ("attr_err", "vel_err"),
}
CYCLES: tuple[int, ...] = (CLASS_INDEX["bicycle"], CLASS_INDEX["motorcycle"])
ATTRIBUTE_INDEX: dict[str, int] = {name: i for i, name in enumerate(ATTRIBUTE_NAMES)}


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class DetectionConfig:
    """Evaluation settings; field for field the devkit's ``DetectionConfig`` (serialised the same way)."""

    class_range: dict[str, float]        # detection class -> max xy distance to the ego (m), all ten classes
    dist_ths: tuple[float, ...]          # centre-distance match thresholds (m)
    dist_th_tp: float                    # threshold whose matches give the TP errors
    min_recall: float
    min_precision: float
    max_boxes_per_sample: int
    mean_ap_weight: float
    dist_fcn: str = "center_distance"    # the only matching distance of the devkit's detection task

    def __post_init__(self) -> None:
        if set(self.class_range) != set(DETECTION_CLASSES):
            raise StageError(f"detection config: class_range must name exactly {', '.join(DETECTION_CLASSES)}")
        if self.dist_th_tp not in self.dist_ths:
            raise StageError(f"detection config: dist_th_tp {self.dist_th_tp} must be one of dist_ths {self.dist_ths}")
        if not (0 <= self.min_precision < 1 and 0 <= self.min_recall <= 1):
            raise StageError("detection config: need 0 <= min_precision < 1 and 0 <= min_recall <= 1")
        if self.dist_fcn != "center_distance":
            raise StageError(f"detection config: dist_fcn {self.dist_fcn!r} unsupported; use 'center_distance'")
        object.__setattr__(self, "dist_ths", tuple(self.dist_ths))

    @classmethod
    def cvpr_2019(cls) -> DetectionConfig:
        """The devkit's ``detection_cvpr_2019.json``, the official nuScenes detection setting."""
        return cls(class_range=dict(CLASS_RANGE), dist_ths=(0.5, 1.0, 2.0, 4.0), dist_th_tp=2.0,
                   min_recall=0.1, min_precision=0.1, max_boxes_per_sample=500, mean_ap_weight=5)

    def to_dict(self) -> dict:
        """JSON-friendly dict with the devkit's keys (``DetectionConfig.serialize``)."""
        return {"class_range": dict(self.class_range), "dist_fcn": self.dist_fcn, "dist_ths": list(self.dist_ths),
                "dist_th_tp": self.dist_th_tp, "min_recall": self.min_recall, "min_precision": self.min_precision,
                "max_boxes_per_sample": self.max_boxes_per_sample, "mean_ap_weight": self.mean_ap_weight}

    @classmethod
    def from_dict(cls, d: dict) -> DetectionConfig:
        """Inverse of :meth:`to_dict` (reads a devkit config JSON too)."""
        keys = ("class_range", "dist_ths", "dist_th_tp", "min_recall", "min_precision", "max_boxes_per_sample",
                "mean_ap_weight")
        missing = [k for k in keys if k not in d]
        if missing:
            raise StageError(f"detection config: missing key {missing[0]!r}")
        return cls(**{k: d[k] for k in keys}, dist_fcn=d.get("dist_fcn", "center_distance"))


# ----------------------------------------------------------------------------- containers
def _column(value: object, n: int, width: int | None, dtype: type, fill: float, name: str) -> np.ndarray:
    """Coerce one container column to ``[n]`` / ``[n, width]`` of ``dtype`` (``fill`` when value is None)."""
    shape = (n,) if width is None else (n, width)
    arr = np.full(shape, fill, dtype=dtype) if value is None else np.asarray(value, dtype=dtype)
    if arr.shape != shape:
        raise ValueError(f"EvalBoxes.{name}: shape {arr.shape}, expected {shape}")
    return arr


# An EvalBoxes column left out: None, which __post_init__ fills; typed as the filled column, what every reader sees.
_FILLED = cast(np.ndarray, None)


@dataclass(frozen=True, eq=False)
class EvalBoxes:
    """All boxes (GT or predictions) of a split, one row per box, global frame.

    ``sample_tokens`` lists the split's samples; ``sample`` indexes it. Rows are in the devkit's
    ``EvalBoxes.all`` order (grouped by sample), which decides ties between equal scores.
    """

    sample_tokens: tuple[str, ...]       # S
    sample: np.ndarray                   # N int64, index into sample_tokens
    translation: np.ndarray              # N x 3 float64, box centre (global, m)
    size: np.ndarray                     # N x 3 float64, w, l, h (m)
    rotation: np.ndarray                 # N x 4 float64, quaternion w, x, y, z (global)
    label: np.ndarray                    # N int64, index into pipelines.core.vocabulary.DETECTION_CLASSES
    velocity: np.ndarray = _FILLED       # N x 2 float64, vx, vy (global, m/s); NaN allowed (unknown GT velocity)
    attribute: np.ndarray = _FILLED      # N int64, index into pipelines.core.vocabulary.ATTRIBUTE_NAMES, -1 = none
    score: np.ndarray = _FILLED          # N float64, detection score (-1 for GT)
    num_pts: np.ndarray = _FILLED        # N int64, LiDAR + radar points in the GT box (-1 for predictions)
    ego_dist: np.ndarray = _FILLED       # N float64, xy distance to the sample's LIDAR_TOP ego (NaN until set)

    def __post_init__(self) -> None:
        n = len(np.asarray(self.sample))
        cols = {"sample": (None, np.int64, 0), "translation": (3, np.float64, 0), "size": (3, np.float64, 0),
                "rotation": (4, np.float64, 0), "label": (None, np.int64, 0), "velocity": (2, np.float64, 0.0),
                "attribute": (None, np.int64, -1), "score": (None, np.float64, -1.0),
                "num_pts": (None, np.int64, -1), "ego_dist": (None, np.float64, np.nan)}
        for name, (width, dtype, fill) in cols.items():
            object.__setattr__(self, name, _column(getattr(self, name), n, width, dtype, fill, name))
        object.__setattr__(self, "sample_tokens", tuple(self.sample_tokens))
        if n and (self.sample.min() < 0 or self.sample.max() >= len(self.sample_tokens)):
            raise ValueError("EvalBoxes.sample: index out of range of sample_tokens")
        if n and (self.label.min() < 0 or self.label.max() >= len(DETECTION_CLASSES)):
            raise ValueError("EvalBoxes.label: index out of range of DETECTION_CLASSES")

    def __len__(self) -> int:
        return len(self.sample)

    def select(self, rows: np.ndarray) -> EvalBoxes:
        """Rows by boolean mask ``[N]`` or index array ``[M]``, order kept."""
        cols = ("sample", "translation", "size", "rotation", "label", "velocity", "attribute", "score", "num_pts",
                "ego_dist")
        return replace(self, **{c: getattr(self, c)[rows] for c in cols})

    @classmethod
    def empty(cls, sample_tokens: tuple[str, ...]) -> EvalBoxes:
        """No boxes over ``sample_tokens``."""
        return cls(sample_tokens, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)),
                   np.zeros(0, np.int64))

    def to_dict(self) -> dict:
        """Columnar JSON-friendly dict (class and attribute names instead of indices)."""
        names = np.array(ATTRIBUTE_NAMES + ("",))
        return {"sample_tokens": list(self.sample_tokens), "sample": self.sample.tolist(),
                "translation": self.translation.tolist(), "size": self.size.tolist(),
                "rotation": self.rotation.tolist(), "velocity": self.velocity.tolist(),
                "detection_name": [DETECTION_CLASSES[i] for i in self.label.tolist()],
                "attribute_name": names[self.attribute].tolist(), "score": self.score.tolist(),
                "num_pts": self.num_pts.tolist(), "ego_dist": self.ego_dist.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> EvalBoxes:
        """Inverse of :meth:`to_dict`."""
        n = len(d["sample"])
        return cls(d["sample_tokens"], d["sample"], np.reshape(d["translation"], (n, 3)),
                   np.reshape(d["size"], (n, 3)), np.reshape(d["rotation"], (n, 4)),
                   np.array([CLASS_INDEX[c] for c in d["detection_name"]], dtype=np.int64),
                   np.reshape(d["velocity"], (n, 2)),
                   np.array([ATTRIBUTE_INDEX.get(a, -1) for a in d["attribute_name"]], dtype=np.int64), d["score"],
                   d["num_pts"],
                   d["ego_dist"])


@dataclass(frozen=True, eq=False)
class RackBoxes:
    """``static_object.bicycle_rack`` GT boxes of a split (global frame); they only filter cycles."""

    sample: np.ndarray       # R int64, index into the split's sample_tokens
    translation: np.ndarray  # R x 3 float64 (m)
    size: np.ndarray         # R x 3 float64, w, l, h (m)
    rotation: np.ndarray     # R x 4 float64, quaternion w, x, y, z

    def __post_init__(self) -> None:
        n = len(np.asarray(self.sample))
        for name, width, dtype in (("sample", None, np.int64), ("translation", 3, np.float64),
                                   ("size", 3, np.float64), ("rotation", 4, np.float64)):
            object.__setattr__(self, name, _column(getattr(self, name), n, width, dtype, 0, name))

    def __len__(self) -> int:
        return len(self.sample)

    @classmethod
    def empty(cls) -> RackBoxes:
        """No racks."""
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))

    def to_dict(self) -> dict:
        """Columnar JSON-friendly dict."""
        return {k: getattr(self, k).tolist() for k in ("sample", "translation", "size", "rotation")}

    @classmethod
    def from_dict(cls, d: dict) -> RackBoxes:
        """Inverse of :meth:`to_dict`."""
        n = len(d["sample"])
        return cls(d["sample"], np.reshape(d["translation"], (n, 3)), np.reshape(d["size"], (n, 3)),
                   np.reshape(d["rotation"], (n, 4)))


# ----------------------------------------------------------------------------- per-match errors
def center_distance(a_xyz: np.ndarray, b_xyz: np.ndarray) -> np.ndarray:
    """xy distance between box centres ``[..., 3]`` (or ``[..., 2]``) -> ``[...]`` (m)."""
    d = np.asarray(b_xyz, dtype=np.float64)[..., :2] - np.asarray(a_xyz, dtype=np.float64)[..., :2]
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


def velocity_l2(gt_vel: np.ndarray, pred_vel: np.ndarray) -> np.ndarray:
    """L2 error of xy velocities ``[M, 2]`` -> ``[M]`` (m/s); NaN where either is NaN."""
    d = pred_vel - gt_vel
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


def scale_iou(gt_wlh: np.ndarray, pred_wlh: np.ndarray) -> np.ndarray:
    """3D IoU of sizes ``[M, 3]`` with centres and rotations aligned -> ``[M]``."""
    inter = np.minimum(gt_wlh, pred_wlh)
    inter = inter[:, 0] * inter[:, 1] * inter[:, 2]
    vol_gt = gt_wlh[:, 0] * gt_wlh[:, 1] * gt_wlh[:, 2]
    vol_pred = pred_wlh[:, 0] * pred_wlh[:, 1] * pred_wlh[:, 2]
    return inter / (vol_gt + vol_pred - inter)


def angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    """Signed smallest angle from ``y`` to ``x`` ``[M]`` modulo ``period`` (radians), the devkit's rule."""
    diff = np.mod(x - y + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def yaw_diff(gt_rot: np.ndarray, pred_rot: np.ndarray, period: float) -> np.ndarray:
    """Absolute yaw error of quaternions ``[M, 4]`` -> ``[M]`` in [0, pi] (``period`` pi for barriers)."""
    return np.abs(angle_diff(quat_to_yaw(gt_rot), quat_to_yaw(pred_rot), period))


def attr_acc(gt_attr: np.ndarray, pred_attr: np.ndarray) -> np.ndarray:
    """Attribute accuracy ``[M]`` (1.0 / 0.0), NaN where the GT has no attribute (-1)."""
    return np.where(gt_attr < 0, np.nan, (gt_attr == pred_attr).astype(np.float64))


def cummean(x: np.ndarray) -> np.ndarray:
    """NaN-aware cumulative mean ``[M]`` -> ``[M]``: NaNs skipped, 0 before the first number, all ones if all NaN."""
    nan = np.isnan(x)
    if nan.all():
        return np.ones(len(x))
    total = np.nancumsum(x.astype(float))
    count = np.cumsum(~nan)
    return np.divide(total, count, out=np.zeros_like(total), where=count != 0)


# ----------------------------------------------------------------------------- filters
def add_center_dist(boxes: EvalBoxes, ego_translations: np.ndarray) -> EvalBoxes:
    """Set ``ego_dist`` ``[N]``: xy distance of each box centre to its sample's LIDAR_TOP ego translation.

    ``ego_translations`` is ``[S, 3]`` (global, aligned with ``boxes.sample_tokens``).
    """
    ego = np.asarray(ego_translations, dtype=np.float64)
    if ego.shape != (len(boxes.sample_tokens), 3):
        raise ValueError(f"ego_translations: shape {ego.shape}, expected ({len(boxes.sample_tokens)}, 3)")
    d = boxes.translation[:, :2] - ego[boxes.sample, :2]
    return replace(boxes, ego_dist=np.sqrt(np.sum(d ** 2, axis=1)))


def class_range_mask(boxes: EvalBoxes, class_range: dict[str, float]) -> np.ndarray:
    """Boxes ``[N]`` closer to the ego (xy) than their class's range (strict ``<``)."""
    ranges = np.array([class_range[name] for name in DETECTION_CLASSES], dtype=np.float64)
    return boxes.ego_dist < ranges[boxes.label]


def in_bike_rack(points: np.ndarray, sample: np.ndarray, racks: RackBoxes) -> np.ndarray:
    """Points ``[N, 3]`` (global) of samples ``[N]`` inside any rack box of the same sample -> ``[N]`` bool."""
    n_samples = max(int(sample.max(initial=-1)), int(racks.sample.max(initial=-1))) + 1
    counts = np.bincount(racks.sample, minlength=n_samples)
    by_sample = np.argsort(racks.sample, kind="stable")
    first = np.cumsum(counts) - counts
    n_pair = counts[sample]                               # racks to test per point
    point = np.repeat(np.arange(len(sample)), n_pair)     # P pairs
    offset = np.arange(len(point)) - np.repeat(np.cumsum(n_pair) - n_pair, n_pair)
    rack = by_sample[np.repeat(first[sample], n_pair) + offset]
    hit = in_boxes(points[point], racks.translation[rack], racks.size[rack], quat_to_matrix(racks.rotation)[rack])
    return np.bincount(point[hit], minlength=len(sample)) > 0


def bike_rack_mask(boxes: EvalBoxes, racks: RackBoxes) -> np.ndarray:
    """Boxes ``[N]`` to keep: all but bicycles / motorcycles whose centre is in a rack of their sample."""
    cycle = np.flatnonzero(np.isin(boxes.label, CYCLES))
    keep = np.ones(len(boxes), dtype=bool)
    keep[cycle] = ~in_bike_rack(boxes.translation[cycle], boxes.sample[cycle], racks)
    return keep


def filter_eval_boxes(boxes: EvalBoxes, racks: RackBoxes, class_range: dict[str, float]) -> EvalBoxes:
    """The devkit's ``filter_eval_boxes``: class range, zero-point GT, bike racks (needs ``ego_dist`` set).

    The kept rows come out in the devkit's ``EvalBoxes.all`` order of the input (grouped by sample).
    """
    keep = class_range_mask(boxes, class_range) & (boxes.num_pts != 0) & bike_rack_mask(boxes, racks)
    rows = np.argsort(devkit_order(boxes.sample))
    return boxes.select(rows[keep[rows]])


# ----------------------------------------------------------------------------- matching
def group_rank(group: np.ndarray) -> np.ndarray:
    """Position of each row ``[N]`` among the rows of its group (same value of ``group``), in row order."""
    order = np.argsort(group, kind="stable")
    g = group[order]
    start = np.flatnonzero(np.r_[True, g[1:] != g[:-1]]) if len(g) else np.zeros(0, np.int64)
    sizes = np.diff(np.r_[start, len(g)])
    rank = np.empty(len(g), dtype=np.int64)
    rank[order] = np.arange(len(g)) - np.repeat(start, sizes)
    return rank


def devkit_order(sample: np.ndarray) -> np.ndarray:
    """Position ``[N]`` of each row in the devkit's ``EvalBoxes.all`` list: samples by first appearance."""
    _, first = np.unique(sample, return_index=True)
    first_row = np.empty(int(sample.max(initial=-1)) + 1, dtype=np.int64)
    first_row[sample[first]] = first
    order = np.argsort(first_row[sample], kind="stable")
    pos = np.empty(len(sample), dtype=np.int64)
    pos[order] = np.arange(len(sample))
    return pos


def score_order(score: np.ndarray, tie: np.ndarray) -> np.ndarray:
    """Indices ``[P]`` by descending score, equal scores by descending ``tie`` (the devkit's reversed sort)."""
    return np.lexsort((tie, score))[::-1]


def greedy_match(pred_xy: np.ndarray, pred_sample: np.ndarray, gt_xy: np.ndarray, gt_sample: np.ndarray,
                 n_samples: int, dist_ths: tuple[float, ...]) -> np.ndarray:
    """Greedy centre-distance matching of one class for every threshold at once.

    ``pred_xy [P, 2]`` / ``pred_sample [P]`` are in matching order (descending score); ``gt_xy [G, 2]`` /
    ``gt_sample [G]`` in GT order. Each prediction takes the closest untaken GT of its sample (first in GT order
    on equal distance) if that distance is below the threshold. Returns the matched GT index ``[T, P]``, -1 = FP.
    Samples are independent, so step ``r`` handles the ``r``-th prediction of every sample together.
    """
    ths = np.asarray(dist_ths, dtype=np.float64)
    match = np.full((len(ths), len(pred_xy)), -1, dtype=np.int64)
    if len(gt_xy) == 0 or len(pred_xy) == 0:
        return match
    slot = group_rank(gt_sample)
    slots = np.full((n_samples, int(slot.max()) + 1), -1, dtype=np.int64)      # S x Gmax GT index
    slots[gt_sample, slot] = np.arange(len(gt_xy))
    cand = slots[pred_sample]                                                  # P x Gmax GT candidates
    dist = np.where(cand >= 0, center_distance(gt_xy[cand], pred_xy[:, None]), np.inf)
    taken = np.zeros((len(ths),) + slots.shape, dtype=bool)                    # T x S x Gmax
    step = group_rank(pred_sample)
    by_step = np.argsort(step, kind="stable")
    bounds = np.searchsorted(step[by_step], np.arange(step.max() + 2))
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        idx = by_step[lo:hi]                                                   # A predictions, distinct samples
        s = pred_sample[idx]
        d = np.where(taken[:, s], np.inf, dist[idx])                           # T x A x Gmax
        j = np.argmin(d, axis=-1)                                              # T x A
        t, a = np.nonzero(np.take_along_axis(d, j[..., None], -1)[..., 0] < ths[:, None])
        taken[t, s[a], j[t, a]] = True
        match[t, idx[a]] = cand[idx[a], j[t, a]]
    return match


# ----------------------------------------------------------------------------- metric data
@dataclass(frozen=True, eq=False)
class MetricData:
    """One class at one threshold, re-sampled on 101 recall points (the devkit's ``DetectionMetricData``)."""

    recall: np.ndarray      # 101, 0 .. 1
    precision: np.ndarray   # 101
    confidence: np.ndarray  # 101, descending; 0 beyond the max recall
    trans_err: np.ndarray   # 101 each: cumulative-mean TP errors at each operating point
    vel_err: np.ndarray
    scale_err: np.ndarray
    orient_err: np.ndarray
    attr_err: np.ndarray

    @classmethod
    def no_predictions(cls) -> MetricData:
        """No GT or no match: zero precision and unit errors."""
        return cls(np.linspace(0, 1, NELEM), np.zeros(NELEM), np.zeros(NELEM), *np.ones((5, NELEM)))

    @property
    def max_recall_ind(self) -> int:
        """Index of the last operating point with confidence > 0 (0 if none)."""
        nonzero = np.flatnonzero(self.confidence)
        return int(nonzero[-1]) if len(nonzero) else 0

    def to_dict(self) -> dict:
        """The devkit's serialised form (``metrics_details.json`` entry)."""
        return {k: getattr(self, k).tolist() for k in ("recall", "precision", "confidence") + _MD_ERRORS}

def match_errors(gt: EvalBoxes, pred: EvalBoxes, gt_rows: np.ndarray, pred_rows: np.ndarray,
                 period: float) -> dict[str, np.ndarray]:
    """TP errors of matched pairs (rows ``[M]`` into gt / pred) -> name -> ``[M]``."""
    return {
        "trans_err": center_distance(gt.translation[gt_rows], pred.translation[pred_rows]),
        "vel_err": velocity_l2(gt.velocity[gt_rows], pred.velocity[pred_rows]),
        "scale_err": 1 - scale_iou(gt.size[gt_rows], pred.size[pred_rows]),
        "orient_err": yaw_diff(gt.rotation[gt_rows], pred.rotation[pred_rows], period),
        "attr_err": 1 - attr_acc(gt.attribute[gt_rows], pred.attribute[pred_rows]),
    }


def metric_data(gt: EvalBoxes, pred: EvalBoxes, pred_rows: np.ndarray, gt_match: np.ndarray, npos: int,
                period: float) -> MetricData:
    """PR curve and TP-error curves of one class at one threshold.

    ``pred_rows [P]``: the class's predictions in matching order; ``gt_match [P]``: matched GT row, -1 = FP.
    """
    is_tp = gt_match >= 0
    if not is_tp.any():
        return MetricData.no_predictions()
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    rec = tp / float(npos)
    grid = np.linspace(0, 1, NELEM)
    prec = np.interp(grid, rec, tp / (fp + tp), right=0)
    conf = np.interp(grid, rec, pred.score[pred_rows], right=0)
    matched = pred_rows[is_tp]
    match_conf = pred.score[matched][::-1]
    errors = match_errors(gt, pred, gt_match[is_tp], matched, period)
    curves = {k: np.interp(conf[::-1], match_conf, cummean(v)[::-1])[::-1] for k, v in errors.items()}
    return MetricData(recall=grid, precision=prec, confidence=conf, **curves)


def accumulate_class(gt: EvalBoxes, pred: EvalBoxes, label: int, dist_ths: tuple[float, ...]) -> list[MetricData]:
    """The devkit's ``accumulate`` for class ``label`` at each threshold of ``dist_ths`` (one matching pass).

    ``gt`` / ``pred`` are filtered containers over the same samples. Returns one :class:`MetricData` per threshold.
    """
    gt_rows = np.flatnonzero(gt.label == label)
    if len(gt_rows) == 0:
        return [MetricData.no_predictions() for _ in dist_ths]
    rows, gt_match = class_matches(gt, pred, label, dist_ths)
    return [metric_data(gt, pred, rows, m, len(gt_rows), yaw_period(label)) for m in gt_match]


def yaw_period(label: int) -> float:
    """The heading period the metric compares yaws with: pi for barriers, else 2 pi."""
    return np.pi if DETECTION_CLASSES[label] == "barrier" else 2 * np.pi


def class_matches(gt: EvalBoxes, pred: EvalBoxes, label: int, dist_ths: tuple[float, ...]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Class ``label``'s predictions in matching order (descending score, the devkit's ties) ``[P]`` and the GT row
    each matches at every threshold ``[T, P]`` (-1 = false positive)."""
    gt_rows = np.flatnonzero(gt.label == label)
    rows = np.flatnonzero(pred.label == label)
    rows = rows[score_order(pred.score[rows], devkit_order(pred.sample)[rows])]
    match = greedy_match(pred.translation[rows, :2], pred.sample[rows], gt.translation[gt_rows, :2],
                         gt.sample[gt_rows], len(gt.sample_tokens), dist_ths)
    return rows, np.where(match >= 0, gt_rows[match], -1)


def accumulate(gt: EvalBoxes, pred: EvalBoxes, label: int, dist_th: float) -> MetricData:
    """The devkit's ``accumulate`` for one class and one threshold."""
    return accumulate_class(gt, pred, label, (dist_th,))[0]


def calc_ap(md: MetricData, min_recall: float, min_precision: float) -> float:
    """Average precision: mean of ``precision - min_precision`` (clipped at 0) above ``min_recall``, normalised."""
    prec = md.precision[round(100 * min_recall) + 1:] - min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(md: MetricData, min_recall: float, metric_name: str) -> float:
    """Mean of one TP-error curve from just above ``min_recall`` to the max recall (1.0 if that is lower)."""
    first = round(100 * min_recall) + 1
    last = md.max_recall_ind
    if last < first:
        return 1.0
    return float(np.mean(getattr(md, metric_name)[first:last + 1]))


# ----------------------------------------------------------------------------- summary
@dataclass(frozen=True)
class DetectionMetrics:
    """Per-class APs and TP errors with the devkit's summaries (mAP, mean TP errors, TP scores, NDS)."""

    cfg: DetectionConfig
    label_aps: dict[str, dict[float, float]]        # class -> dist_th -> AP
    label_tp_errors: dict[str, dict[str, float]]    # class -> TP metric -> error (NaN when undefined)
    eval_time: float | None = None                  # seconds

    @property
    def mean_dist_aps(self) -> dict[str, float]:
        """Class -> AP averaged over the distance thresholds."""
        return {name: float(np.mean(list(aps.values()))) for name, aps in self.label_aps.items()}

    @property
    def mean_ap(self) -> float:
        """mAP over classes and thresholds."""
        return float(np.mean(list(self.mean_dist_aps.values())))

    @property
    def tp_errors(self) -> dict[str, float]:
        """TP metric -> error averaged over the classes that define it."""
        return {m: float(np.nanmean([self.label_tp_errors[c][m] for c in self.cfg.class_range])) for m in TP_METRICS}

    @property
    def tp_scores(self) -> dict[str, float]:
        """TP metric -> ``max(0, 1 - error)``."""
        return {m: max(0.0, 1.0 - e) for m, e in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        """NDS: ``(w * mAP + sum of TP scores) / (w + 5)`` with ``w = mean_ap_weight``."""
        total = float(self.cfg.mean_ap_weight * self.mean_ap + np.sum(list(self.tp_scores.values())))
        return total / float(self.cfg.mean_ap_weight + len(TP_METRICS))

    def serialize(self) -> dict:
        """The devkit's ``metrics_summary.json`` content (without ``meta``)."""
        return {"label_aps": {c: dict(v) for c, v in self.label_aps.items()}, "mean_dist_aps": self.mean_dist_aps,
                "mean_ap": self.mean_ap, "label_tp_errors": {c: dict(v) for c, v in self.label_tp_errors.items()},
                "tp_errors": self.tp_errors, "tp_scores": self.tp_scores, "nd_score": self.nd_score,
                "eval_time": self.eval_time, "cfg": self.cfg.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> DetectionMetrics:
        """Inverse of :meth:`serialize`; threshold keys may be strings (as read back from JSON)."""
        aps = {c: {float(th): float(ap) for th, ap in v.items()} for c, v in d["label_aps"].items()}
        tps = {c: {m: float(e) for m, e in v.items()} for c, v in d["label_tp_errors"].items()}
        return cls(DetectionConfig.from_dict(d["cfg"]), aps, tps, d.get("eval_time"))


def summarise(data: dict[tuple[str, float], MetricData], cfg: DetectionConfig,
              eval_time: float | None = None) -> DetectionMetrics:
    """APs at every threshold and TP errors at ``dist_th_tp`` of every class -> :class:`DetectionMetrics`."""
    aps: dict[str, dict[float, float]] = {}
    tps: dict[str, dict[str, float]] = {}
    for name in cfg.class_range:
        aps[name] = {th: calc_ap(data[(name, th)], cfg.min_recall, cfg.min_precision) for th in cfg.dist_ths}
        md = data[(name, cfg.dist_th_tp)]
        tps[name] = {m: np.nan if m in SKIPPED_TP.get(name, ()) else calc_tp(md, cfg.min_recall, m)
                     for m in TP_METRICS}
    return DetectionMetrics(cfg, aps, tps, eval_time)


def filtered(gt: EvalBoxes, gt_racks: RackBoxes, pred: EvalBoxes, ego_translations: np.ndarray,
             cfg: DetectionConfig) -> tuple[EvalBoxes, EvalBoxes]:
    """GT and predictions after the devkit's filtering (class range from the sample's ego, empty GT, bike racks)."""
    gt_kept, pred_kept = (filter_eval_boxes(add_center_dist(b, ego_translations), gt_racks, cfg.class_range)
                          for b in (gt, pred))
    return gt_kept, pred_kept


def score_detections(gt: EvalBoxes, gt_racks: RackBoxes, pred: EvalBoxes, ego_translations: np.ndarray,
             cfg: DetectionConfig) -> tuple[DetectionMetrics, dict[tuple[str, float], MetricData]]:
    """The nuScenes detection metric of ``pred`` against ``gt`` (both over the same samples, unfiltered).

    ``ego_translations [S, 3]``: the LIDAR_TOP ego position of each sample (global). Returns the metrics and
    the metric data keyed by (class name, threshold); ``eval_time`` covers filtering and accumulation.
    """
    t0 = time.perf_counter()
    if gt.sample_tokens != pred.sample_tokens:
        raise StageError("score_detections: ground truth and predictions cover different samples")
    gt, pred = filtered(gt, gt_racks, pred, ego_translations, cfg)
    data: dict[tuple[str, float], MetricData] = {}
    for name in cfg.class_range:
        for th, md in zip(cfg.dist_ths, accumulate_class(gt, pred, CLASS_INDEX[name], cfg.dist_ths)):
            data[(name, th)] = md
    return summarise(data, cfg, time.perf_counter() - t0), data


def metric_details(data: dict[tuple[str, float], MetricData]) -> dict:
    """Metric data in the devkit's ``metrics_details.json`` layout: ``"car:2.0" -> curves``."""
    return {f"{name}:{th}": md.to_dict() for (name, th), md in data.items()}
