"""Heading errors per class: how far off the matched boxes' yaw is, and how often it is off by about pi.

nuScenes' AOE is a recall-weighted mean, so a detector that sees a vehicle but not which end is its front scores
near pi/2 on average without saying why. :func:`heading_errors` takes the metric's own matching (greedy by
score, centre distance 2 m, the filtered boxes) and reports, per class, the matched pairs' mean yaw error and the
share within ``FLIP_MARGIN`` of pi: the front/back confusions. ``sfcli eval`` writes it as
``heading_errors.json`` beside the devkit's files.

The pairs are also split by how the ego sees the GT box (:func:`view_angle`, the heading relative to the ray
from the ego to the box): "end" views (front or back towards the ego, within 45 degrees) and "side" views. A
detector that cannot tell a vehicle's appearance from its mirror image (image flips in training are mirror images
the labels do not follow) confuses a view angle ``a`` with ``-a``: a side view then flips by about pi, an end
view hardly moves. One that cannot tell front from back flips both alike.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipelines.core.geometry import quat_to_yaw
from pipelines.core.vocabulary import CLASS_INDEX
from pipelines.evaluation.metrics import (
    SKIPPED_TP,
    DetectionConfig,
    EvalBoxes,
    RackBoxes,
    angle_diff,
    class_matches,
    filtered,
    yaw_diff,
    yaw_period,
)

FLIP_MARGIN = np.pi / 6  # an error above pi - 30 degrees counts as a front/back flip
SIDE_VIEW = np.sin(np.pi / 4)  # |sin(view angle)| above it: the ego sees the box's side


@dataclass(frozen=True)
class ClassHeading:
    """One class's matched pairs at the TP threshold."""

    matched: int           # matched prediction-GT pairs
    mean_error: float      # mean |yaw error| (rad); NaN without pairs
    near_pi: float         # share of pairs with an error above pi - FLIP_MARGIN; NaN without pairs or for period pi
    period: float          # 2 pi, or pi for barriers (as the metric)
    side_matched: int      # of the pairs, those whose GT the ego sees from the side (:data:`SIDE_VIEW`)
    side_near_pi: float    # ``near_pi`` of the side views
    end_near_pi: float     # ``near_pi`` of the end views (front or back towards the ego)


def flip_share(errors: np.ndarray, *, margin: float = FLIP_MARGIN) -> float:
    """Share of ``errors [M]`` (rad, in [0, pi]) above ``pi - margin``; NaN for none."""
    return _share(errors > np.pi - margin)


def _share(flags: np.ndarray) -> float:
    """Mean of boolean ``flags``; NaN for none."""
    return float(np.mean(flags)) if len(flags) else float("nan")


def bearing(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Bearing of the ray from each ``origin [N, 2]`` (or one ``[2]``) to each point ``xy [N, 2]`` ``[N]`` (rad)."""
    ray = np.asarray(xy, dtype=np.float64) - np.asarray(origin, dtype=np.float64)  # N x 2
    return np.arctan2(ray[:, 1], ray[:, 0])


def relative_yaw(yaw: np.ndarray, xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Headings ``yaw [N]`` of objects at ``xy [N, 2]`` relative to the ray from ``origin`` to them ``[N]`` (rad,
    in [-pi, pi)): 0 when the origin sees the object's back, pi its front, +-pi/2 a side."""
    return angle_diff(np.asarray(yaw, dtype=np.float64), bearing(xy, origin), 2 * np.pi)


def ray_bearing(boxes: EvalBoxes, ego_translations: np.ndarray) -> np.ndarray:
    """Global bearing of the ray from each box's sample's ego to its centre ``[N]`` (rad; egos ``[S, 3]``)."""
    return bearing(boxes.translation[:, :2], np.asarray(ego_translations, dtype=np.float64)[boxes.sample, :2])


def view_angle(boxes: EvalBoxes, ego_translations: np.ndarray) -> np.ndarray:
    """:func:`relative_yaw` of each box from its sample's ego ``[N]``; ``ego_translations [S, 3]`` (global)."""
    egos = np.asarray(ego_translations, dtype=np.float64)[boxes.sample, :2]
    return relative_yaw(quat_to_yaw(boxes.rotation), boxes.translation[:, :2], egos)


def matched_errors(gt: EvalBoxes, pred: EvalBoxes, label: int, *, dist_th: float,
                   period: float) -> tuple[np.ndarray, np.ndarray]:
    """Class ``label``'s matched pairs at ``dist_th``: their GT rows ``[M]`` and yaw errors ``[M]`` (``period``)."""
    rows, gt_match = class_matches(gt, pred, label, (dist_th,))
    hit = gt_match[0] >= 0
    return gt_match[0][hit], yaw_diff(gt.rotation[gt_match[0][hit]], pred.rotation[rows[hit]], period)


def class_heading(gt: EvalBoxes, pred: EvalBoxes, name: str, *, dist_th: float,
                  ego_translations: np.ndarray) -> ClassHeading:
    """Matched yaw errors of class ``name`` (filtered containers over the same samples, their egos ``[S, 3]``)."""
    label = CLASS_INDEX[name]
    period = yaw_period(label)
    g, err = matched_errors(gt, pred, label, dist_th=dist_th, period=period)
    side = np.abs(np.sin(view_angle(gt, ego_translations)[g])) > SIDE_VIEW
    flips = [flip_share(e) if period > np.pi else float("nan") for e in (err, err[side], err[~side])]
    mean = float(np.mean(err)) if len(err) else float("nan")
    return ClassHeading(int(len(err)), mean, flips[0], period, int(side.sum()), flips[1], flips[2])


def heading_errors(gt: EvalBoxes, gt_racks: RackBoxes, pred: EvalBoxes, ego_translations: np.ndarray,
                   cfg: DetectionConfig) -> dict[str, dict]:
    """Per class the metric orients, :class:`ClassHeading` as a dict, after the metric's filtering (unfiltered
    inputs over the same samples, ``ego_translations [S, 3]``), at the metric's TP threshold."""
    gt, pred = filtered(gt, gt_racks, pred, ego_translations, cfg)
    return {name: asdict(class_heading(gt, pred, name, dist_th=cfg.dist_th_tp, ego_translations=ego_translations))
            for name in cfg.class_range if "orient_err" not in SKIPPED_TP.get(name, ())}


def flip_line(errors: dict[str, dict]) -> str:
    """One line on the front/back flips of :func:`heading_errors`' output, pooled over the classes with a 2 pi
    period: "heading: 41 % of 120 matched pairs flipped (side views 52 % of 60, end views 30 % of 60)"."""
    rows = [e for e in errors.values() if e["period"] > np.pi and e["matched"]]
    side = [(e["side_matched"], e["side_near_pi"]) for e in rows]
    end = [(e["matched"] - e["side_matched"], e["end_near_pi"]) for e in rows]
    parts = [_pooled(pairs) for pairs in ([(e["matched"], e["near_pi"]) for e in rows], side, end)]
    return (f"heading: {parts[0]} matched pairs flipped by about pi (side views {parts[1]}, end views "
            f"{parts[2]})")


def _pooled(pairs: list[tuple[int, float]]) -> str:
    """``"41 % of 120"`` from (pairs, share) per class; ``"none of 0"`` without pairs."""
    n = sum(k for k, _ in pairs)
    if not n:
        return "none of 0"
    return f"{100 * sum(k * share for k, share in pairs if k) / n:.0f} % of {n}"


def end_views(gt: EvalBoxes, pred: EvalBoxes, name: str, *, dist_th: float, ego_translations: np.ndarray,
              ego_yaws: np.ndarray) -> dict[str, dict]:
    """Class ``name``'s matched end views (filtered containers, their egos' positions ``[S, 3]`` and headings
    ``[S]``), by where the box is (``ahead`` of the ego or ``behind`` it, in the ego's frame) and which of its ends
    the ego sees (``back``: heading away along the ray, ``front``): per cell the pairs and the shares right and
    flipped. A detector that gives the class one heading in the ego frame is right in two cells and flipped in the
    other two; one that reads the ends is right in all four. Right and flipped: within :data:`FLIP_MARGIN`."""
    g, err = matched_errors(gt, pred, CLASS_INDEX[name], dist_th=dist_th, period=2 * np.pi)
    ego_yaw = np.asarray(ego_yaws, dtype=np.float64)[gt.sample[g]]  # M
    ahead = np.cos(ray_bearing(gt, ego_translations)[g] - ego_yaw) > 0
    view = view_angle(gt, ego_translations)[g]
    cells = {}
    for where, at in (("ahead", ahead), ("behind", ~ahead)):
        for end, sees in (("back", np.abs(view) < np.pi / 4), ("front", np.abs(view) > 3 * np.pi / 4)):
            e = err[at & sees]
            cells[f"{where}, {end}"] = {"pairs": int(len(e)), "right": _share(e < FLIP_MARGIN),
                                        "flipped": flip_share(e)}
    return cells
