"""Heading errors per class (pipelines/evaluation/heading.py): exact numbers on hand-made boxes."""
from __future__ import annotations

import numpy as np

from pipelines.core.geometry import yaw_to_quat
from pipelines.core.vocabulary import CLASS_INDEX
from pipelines.evaluation.heading import FLIP_MARGIN, flip_share, heading_errors
from pipelines.evaluation.metrics import DetectionConfig, EvalBoxes, RackBoxes

CFG = DetectionConfig.cvpr_2019()


def boxes(xy: list[tuple[float, float]], yaw: list[float], label: list[str], score: list[float] | None = None,
          ) -> EvalBoxes:
    """Boxes of one sample, 10 m ahead of the ego, 1 m tall; GT (with points) when ``score`` is None."""
    n = len(xy)
    return EvalBoxes(("s0",), np.zeros(n, np.int64), np.c_[np.asarray(xy, float) + [10, 0], np.zeros(n)],
                     np.ones((n, 3)), yaw_to_quat(np.asarray(yaw, float)),
                     np.array([CLASS_INDEX[c] for c in label]), score=score,
                     num_pts=None if score is not None else np.full(n, 5))


def test_flip_share_counts_errors_near_pi():
    assert flip_share(np.array([0.0, np.pi, np.pi - FLIP_MARGIN + 1e-3, np.pi / 2])) == 0.5
    assert np.isnan(flip_share(np.zeros(0)))


def test_flipped_cars_show_as_near_pi_and_barriers_take_heading_modulo_pi():
    gt = boxes([(0, 0), (0, 5), (0, -5), (8, 0), (8, 5)], [0.0, 0.5, 1.0, 0.0, 0.2],
               ["car", "car", "car", "barrier", "pedestrian"])
    pred = boxes([(0.3, 0), (0, 5.2), (0, -5), (8, 0), (8, 5.5)], [np.pi, 0.5 + np.pi - 0.1, 1.2, np.pi + 0.1, 0.2],
                 ["car", "car", "car", "barrier", "pedestrian"], score=[0.9, 0.8, 0.7, 0.6, 0.5])
    out = heading_errors(gt, RackBoxes.empty(), pred, np.zeros((1, 3)), CFG)
    assert "traffic_cone" not in out and out["truck"]["matched"] == 0 and np.isnan(out["truck"]["mean_error"])
    car = out["car"]
    assert car["matched"] == 3 and np.isclose(car["mean_error"], (np.pi + np.pi - 0.1 + 0.2) / 3)
    assert np.isclose(car["near_pi"], 2 / 3) and car["period"] == 2 * np.pi
    assert out["barrier"]["matched"] == 1 and np.isclose(out["barrier"]["mean_error"], 0.1)
    assert np.isnan(out["barrier"]["near_pi"]) and out["barrier"]["period"] == np.pi
    assert out["pedestrian"]["matched"] == 1 and np.isclose(out["pedestrian"]["mean_error"], 0.0, atol=1e-9)


def test_a_prediction_beyond_the_tp_threshold_is_not_a_pair():
    gt = boxes([(0, 0)], [0.0], ["car"])
    pred = boxes([(2.5, 0)], [np.pi], ["car"], score=[0.9])
    assert heading_errors(gt, RackBoxes.empty(), pred, np.zeros((1, 3)), CFG)["car"]["matched"] == 0
