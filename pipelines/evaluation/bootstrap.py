"""Scene bootstrap of the detection metric: confidence intervals that tell a difference from noise.

Scenes, not samples, are resampled (with replacement): the keyframes of one scene are strongly correlated, so
the scene is the unit of independent evidence. Every copy of a scene becomes new samples (tokens
``<token>#<k>``), so the metric itself (:func:`pipelines.evaluation.metrics.score_detections`) runs unchanged. Paired
comparisons (T = 16 vs T = 0) draw the same scenes for both runs.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from pipelines.evaluation.metrics import DetectionConfig, EvalBoxes, RackBoxes, score_detections

SCORES = ("mean_ap", "nd_score", "trans_err", "vel_err")


@dataclass(frozen=True)
class Interval:
    """A metric's value on the split and its percentile bootstrap interval."""

    value: float
    low: float
    high: float
    level: float = 0.9

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Split:
    """What the metric needs of one split: GT, racks, ego positions ``[S, 3]`` and each sample's scene ``[S]``."""

    gt: EvalBoxes
    racks: RackBoxes
    ego: np.ndarray
    scenes: np.ndarray


def _sample_rows(sample: np.ndarray, picks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``[M]`` of boxes whose sample is in ``picks [S']`` (copy by copy, order kept) and their new sample."""
    order = np.argsort(sample, kind="stable")
    lo = np.searchsorted(sample[order], picks, side="left")
    hi = np.searchsorted(sample[order], picks, side="right")
    rows = np.concatenate([order[a:b] for a, b in zip(lo, hi)] or [np.zeros(0, np.int64)])
    return rows, np.repeat(np.arange(len(picks)), hi - lo)


def resample_boxes(boxes: EvalBoxes, picks: np.ndarray) -> EvalBoxes:
    """The boxes of samples ``picks [S']`` (indices into ``boxes.sample_tokens``, repeats allowed), copy ``k``
    of each being sample ``k`` of the result."""
    rows, new_sample = _sample_rows(boxes.sample, picks)
    tokens = tuple(f"{boxes.sample_tokens[p]}#{k}" for k, p in enumerate(picks))
    return replace(boxes.select(rows), sample_tokens=tokens, sample=new_sample)


def resample_racks(racks: RackBoxes, picks: np.ndarray) -> RackBoxes:
    """The racks of samples ``picks [S']``, renumbered as :func:`resample_boxes` does."""
    rows, new_sample = _sample_rows(racks.sample, picks)
    return RackBoxes(new_sample, racks.translation[rows], racks.size[rows], racks.rotation[rows])


def scene_picks(scenes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sample indices ``[S']`` of one bootstrap draw: as many scenes as the split has, with replacement."""
    names = np.unique(scenes)
    drawn = rng.choice(names, size=len(names), replace=True)
    return np.concatenate([np.flatnonzero(scenes == s) for s in drawn])


def scores(split: Split, pred: EvalBoxes, picks: np.ndarray | None = None) -> dict[str, float]:
    """mAP, NDS, mATE and mAVE of ``pred`` on the split, or on the resampled samples ``picks``."""
    cfg = DetectionConfig.cvpr_2019()
    if picks is None:
        m, _ = score_detections(split.gt, split.racks, pred, split.ego, cfg)
    else:
        m, _ = score_detections(resample_boxes(split.gt, picks), resample_racks(split.racks, picks),
                                resample_boxes(pred, picks), split.ego[picks], cfg)
    return {"mean_ap": m.mean_ap, "nd_score": m.nd_score, **{k: m.tp_errors[k] for k in SCORES[2:]}}


def paired_bootstrap(split: Split, preds: dict[str, EvalBoxes], *, draws: int,
                     seed: int = 0) -> list[dict[str, dict[str, float]]]:
    """The scores of every run in ``preds`` (name -> boxes over the split) on ``draws`` scene resamples, the same
    scenes for every run: one ``{name: scores}`` dict per draw."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(draws):
        picks = scene_picks(split.scenes, rng)
        out.append({name: scores(split, pred, picks) for name, pred in preds.items()})
    return out


def interval(value: float, samples: np.ndarray, level: float = 0.9) -> Interval:
    """``value`` with the central ``level`` percentile interval of its bootstrap ``samples [K]``."""
    s = np.asarray(samples, np.float64)
    s = s[np.isfinite(s)]
    if not len(s):
        return Interval(float(value), float("nan"), float("nan"), level)
    lo, hi = np.quantile(s, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(value), float(lo), float(hi), level)
