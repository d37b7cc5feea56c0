"""Heading errors per class: how far off the matched boxes' yaw is, and how often it is off by about pi.

nuScenes' AOE is a recall-weighted mean, so a detector that sees a vehicle but not which end is its front scores
near pi/2 on average without saying why. :func:`heading_errors` takes the metric's own matching (greedy by
score, centre distance 2 m, the filtered boxes) and reports, per class, the matched pairs' mean yaw error and the
share within ``FLIP_MARGIN`` of pi: the front/back confusions. ``sfcli eval`` writes it as
``heading_errors.json`` beside the devkit's files.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipelines.core.vocabulary import CLASS_INDEX
from pipelines.evaluation.metrics import (
    SKIPPED_TP,
    DetectionConfig,
    EvalBoxes,
    RackBoxes,
    class_matches,
    filtered,
    yaw_diff,
    yaw_period,
)

FLIP_MARGIN = np.pi / 6  # an error above pi - 30 degrees counts as a front/back flip


@dataclass(frozen=True)
class ClassHeading:
    """One class's matched pairs at the TP threshold."""

    matched: int           # matched prediction-GT pairs
    mean_error: float      # mean |yaw error| (rad); NaN without pairs
    near_pi: float         # share of pairs with an error above pi - FLIP_MARGIN; NaN without pairs or for period pi
    period: float          # 2 pi, or pi for barriers (as the metric)


def flip_share(errors: np.ndarray, *, margin: float = FLIP_MARGIN) -> float:
    """Share of ``errors [M]`` (rad, in [0, pi]) above ``pi - margin``; NaN for none."""
    return float(np.mean(errors > np.pi - margin)) if len(errors) else float("nan")


def class_heading(gt: EvalBoxes, pred: EvalBoxes, name: str, *, dist_th: float) -> ClassHeading:
    """Matched yaw errors of class ``name`` (filtered containers over the same samples)."""
    label = CLASS_INDEX[name]
    rows, gt_match = class_matches(gt, pred, label, (dist_th,))
    hit = gt_match[0] >= 0
    period = yaw_period(label)
    err = yaw_diff(gt.rotation[gt_match[0][hit]], pred.rotation[rows[hit]], period)
    mean = float(np.mean(err)) if len(err) else float("nan")
    return ClassHeading(int(len(err)), mean, flip_share(err) if period > np.pi else float("nan"), period)


def heading_errors(gt: EvalBoxes, gt_racks: RackBoxes, pred: EvalBoxes, ego_translations: np.ndarray,
                   cfg: DetectionConfig) -> dict[str, dict]:
    """Per class the metric orients, :class:`ClassHeading` as a dict, after the metric's filtering (unfiltered
    inputs over the same samples, ``ego_translations [S, 3]``), at the metric's TP threshold."""
    gt, pred = filtered(gt, gt_racks, pred, ego_translations, cfg)
    return {name: asdict(class_heading(gt, pred, name, dist_th=cfg.dist_th_tp))
            for name in cfg.class_range if "orient_err" not in SKIPPED_TP.get(name, ())}
