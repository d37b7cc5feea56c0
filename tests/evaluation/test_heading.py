"""Heading errors per class (pipelines/evaluation/heading.py): exact numbers on hand-made boxes."""
from __future__ import annotations

import numpy as np

from pipelines.core.geometry import yaw_to_quat
from pipelines.core.vocabulary import CLASS_INDEX
from pipelines.evaluation.heading import FLIP_MARGIN, flip_line, flip_share, heading_errors, view_angle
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
    # seen from the ego at the origin: the first two cars show their backs (view angle 0 and 0.04), the third
    # its side (1.46): both flips are end views
    assert car["side_matched"] == 1 and car["side_near_pi"] == 0.0 and car["end_near_pi"] == 1.0
    # pooled over the 2 pi classes: the 3 cars and the pedestrian (the barrier's period is pi)
    assert flip_line(out) == ("heading: 50 % of 4 matched pairs flipped by about pi (side views 0 % of 1, end views "
                              "67 % of 3)")
    assert out["barrier"]["matched"] == 1 and np.isclose(out["barrier"]["mean_error"], 0.1)
    assert np.isnan(out["barrier"]["near_pi"]) and out["barrier"]["period"] == np.pi
    assert out["pedestrian"]["matched"] == 1 and np.isclose(out["pedestrian"]["mean_error"], 0.0, atol=1e-9)


def test_a_prediction_beyond_the_tp_threshold_is_not_a_pair():
    gt = boxes([(0, 0)], [0.0], ["car"])
    pred = boxes([(2.5, 0)], [np.pi], ["car"], score=[0.9])
    assert heading_errors(gt, RackBoxes.empty(), pred, np.zeros((1, 3)), CFG)["car"]["matched"] == 0


def test_view_angle_is_the_heading_relative_to_the_ray_from_the_ego():
    gt = boxes([(0, 0), (0, 0), (-10, 10), (0, 0)], [0.0, np.pi, 0.0, np.pi / 2], ["car"] * 4)
    gt2 = EvalBoxes(("s0", "s1"), np.array([0, 0, 0, 1]), gt.translation, gt.size, gt.rotation, gt.label)
    egos = np.array([[0.0, 0, 0], [10, -10, 0]])  # the last box is seen from (10, -10): the ray points along +y
    # back view, front view, a box at (0, 10) heading +x seen from the origin (ray +y): its side, and the last one
    # heading +y along its ray: its back
    assert np.allclose(view_angle(gt2, egos), [0.0, -np.pi, -np.pi / 2, 0.0])


def test_end_views_show_a_detector_that_gives_every_car_one_heading():
    from pipelines.evaluation.heading import end_views
    from pipelines.evaluation.metrics import filtered

    # the ego at the origin heading +x; cars ahead (x = 10) and behind (x = -10), heading +x or -x; every
    # prediction heads +x
    xy = [(0, 0), (0, 3), (-20, 0), (-20, 3)]  # (boxes() adds 10 m to x)
    yaw = [0.0, np.pi, 0.0, np.pi]  # ahead: its back, its front; behind: its front, its back
    gt = boxes(xy, yaw, ["car"] * 4)
    pred = boxes(xy, [0.0] * 4, ["car"] * 4, score=[0.9, 0.8, 0.7, 0.6])
    gt, pred = filtered(gt, RackBoxes.empty(), pred, np.zeros((1, 3)), CFG)
    cells = end_views(gt, pred, "car", dist_th=2.0, ego_translations=np.zeros((1, 3)), ego_yaws=np.zeros(1))
    assert cells["ahead, back"] == {"pairs": 1, "right": 1.0, "flipped": 0.0}
    assert cells["ahead, front"] == {"pairs": 1, "right": 0.0, "flipped": 1.0}
    assert cells["behind, front"] == {"pairs": 1, "right": 1.0, "flipped": 0.0}
    assert cells["behind, back"] == {"pairs": 1, "right": 0.0, "flipped": 1.0}
    turned = end_views(gt, pred, "car", dist_th=2.0, ego_translations=np.zeros((1, 3)), ego_yaws=np.full(1, np.pi))
    assert turned["behind, back"]["pairs"] == 1 and turned["behind, back"]["right"] == 1.0  # the ego faces -x
