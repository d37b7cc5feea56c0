"""Parity of pipelines.evaluation.metrics with nuscenes-devkit 1.2.0 (test-time reference), hand-checked numbers,
loader errors.

The devkit runs on the same synthetic boxes without a NuScenes database: a tiny fake ``nusc`` serves the
``sample`` / ``sample_data`` / ``ego_pose`` / ``sample_annotation`` records that ``add_center_dist`` and
``filter_eval_boxes`` read, and the devkit's own ``DetectionEval.evaluate`` runs on the filtered boxes.
"""
from __future__ import annotations

import json
import types

import numpy as np
import pytest
from nuscenes.eval.common import loaders as dk_loaders
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes as DkEvalBoxes
from nuscenes.eval.detection import algo as dk_algo
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.detection.data_classes import DetectionConfig as DkConfig
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion

from pipelines.core.contract import StageError
from pipelines.core.geometry import yaw_to_quat
from pipelines.core.vocabulary import ATTRIBUTE_NAMES, BICYCLE_RACK, CLASS_INDEX, DETECTION_CLASSES
from pipelines.evaluation import metrics as M
from pipelines.evaluation.submission import load_submission, submission_dict, write_metrics, write_submission

CFG = M.DetectionConfig.cvpr_2019()
ATTRS = ATTRIBUTE_NAMES + ("",)
TOL = 1e-6
PARKED = ATTRIBUTE_NAMES.index("vehicle.parked")


# ----------------------------------------------------------------------------- devkit adapters
def to_devkit(boxes: M.EvalBoxes) -> DkEvalBoxes:
    """Devkit EvalBoxes built row by row (so its ``all`` order is the rows grouped by first appearance)."""
    eb = DkEvalBoxes()
    tok = boxes.sample_tokens
    cols = zip(boxes.sample.tolist(), boxes.translation.tolist(), boxes.size.tolist(), boxes.rotation.tolist(),
               boxes.velocity.tolist(), boxes.label.tolist(), boxes.score.tolist(), boxes.attribute.tolist(),
               boxes.num_pts.tolist(), range(len(boxes)))
    for s, t, sz, r, v, c, sc, a, n, row in cols:
        box = DetectionBox(sample_token=tok[s], translation=tuple(t), size=tuple(sz), rotation=tuple(r),
                           velocity=tuple(v), num_pts=int(n), detection_name=DETECTION_CLASSES[c],
                           detection_score=float(sc), attribute_name=ATTRS[a])
        box.row = row
        eb.add_boxes(tok[s], [box])
    for t in tok:
        eb.add_boxes(t, [])
    return eb


class FakeNusc:
    """The records ``add_center_dist`` / ``filter_eval_boxes`` read, for synthetic samples."""

    def __init__(self, sample_tokens: tuple[str, ...], ego: np.ndarray, racks: M.RackBoxes):
        self.tables: dict[str, dict[str, dict]] = {"sample": {}, "sample_data": {}, "ego_pose": {},
                                                   "sample_annotation": {}}
        for i, tok in enumerate(sample_tokens):
            self.tables["sample"][tok] = {"anns": [f"car{i}"], "data": {"LIDAR_TOP": f"sd{i}"}}
            self.tables["sample_data"][f"sd{i}"] = {"ego_pose_token": f"ep{i}"}
            self.tables["ego_pose"][f"ep{i}"] = {"translation": ego[i].tolist()}
            # A non-rack annotation at the ego position: the filter must ignore its category.
            self.tables["sample_annotation"][f"car{i}"] = {"category_name": "vehicle.car",
                                                           "translation": ego[i].tolist(), "size": [50, 50, 50],
                                                           "rotation": [1, 0, 0, 0]}
        for k in range(len(racks)):
            tok = sample_tokens[racks.sample[k]]
            self.tables["sample"][tok]["anns"].append(f"rack{k}")
            self.tables["sample_annotation"][f"rack{k}"] = {
                "category_name": BICYCLE_RACK, "translation": racks.translation[k].tolist(),
                "size": racks.size[k].tolist(), "rotation": racks.rotation[k].tolist()}

    def get(self, table: str, token: str) -> dict:
        return self.tables[table][token]


def devkit_filtered(boxes: M.EvalBoxes, racks: M.RackBoxes, ego: np.ndarray) -> DkEvalBoxes:
    """add_center_dist + filter_eval_boxes of the devkit."""
    nusc = FakeNusc(boxes.sample_tokens, ego, racks)
    eb = dk_loaders.add_center_dist(nusc, to_devkit(boxes))
    return dk_loaders.filter_eval_boxes(nusc, eb, DkConfig.deserialize(CFG.to_dict()).class_range)


def devkit_evaluate(gt, racks, pred, ego, cfg=CFG):
    """The devkit's DetectionEval.evaluate on its own filtered boxes -> (DetectionMetrics, DetectionMetricDataList)."""
    dk_cfg = DkConfig.deserialize(cfg.to_dict())
    fake_eval = types.SimpleNamespace(verbose=False, cfg=dk_cfg, gt_boxes=devkit_filtered(gt, racks, ego),
                                      pred_boxes=devkit_filtered(pred, racks, ego))
    return DetectionEval.evaluate(fake_eval)


def assert_close(ours: object, theirs: object, where: str = "") -> None:
    """Nested dicts / numbers equal within TOL, NaN equal to NaN, same keys."""
    if isinstance(theirs, dict):
        assert isinstance(ours, dict) and list(map(str, ours)) == list(map(str, theirs)), where
        for (k, v), w in zip(ours.items(), theirs.values()):
            assert_close(v, w, f"{where}/{k}")
    elif isinstance(theirs, str):
        assert ours == theirs, where
    elif isinstance(theirs, (list, tuple, np.ndarray)):
        a, b = np.asarray(ours, dtype=float), np.asarray(theirs, dtype=float)
        assert a.shape == b.shape, where
        assert np.allclose(a, b, rtol=0, atol=TOL, equal_nan=True), f"{where}: {a} vs {b}"
    else:
        a, b = float(ours), float(theirs)
        assert (np.isnan(a) and np.isnan(b)) or abs(a - b) <= TOL, f"{where}: {a} vs {b}"


def assert_parity(gt, racks, pred, ego):
    """Every metric and every metric-data curve of ours equals the devkit's."""
    ours, data = M.score_detections(gt, racks, pred, ego, CFG)
    theirs, dk_data = devkit_evaluate(gt, racks, pred, ego)
    a, b = ours.serialize(), theirs.serialize()
    a.pop("eval_time"), b.pop("eval_time")
    assert_close(json.loads(json.dumps(a)), json.loads(json.dumps(b)))
    for (name, th), md in data.items():
        assert_close(md.to_dict(), dk_data[(name, th)].serialize(), f"{name}:{th}")
    return ours


# ----------------------------------------------------------------------------- synthetic splits
def random_gt(rng: np.random.Generator, n_samples: int, mean_gt: int, tag: str, twins: bool = True):
    """Random GT of all classes around random ego positions (some beyond range, zero points, NaN velocity)."""
    tokens = tuple(f"{tag}{i:04d}" for i in range(n_samples))
    ego = np.c_[rng.uniform(-1500, 1500, (n_samples, 2)), np.zeros(n_samples)]
    counts = rng.integers(0, 2 * mean_gt + 1, n_samples)
    counts[:2] = 0                                           # samples without GT
    sample = np.repeat(np.arange(n_samples), counts)
    n = len(sample)
    radius, phi = rng.uniform(0, 60, n), rng.uniform(-np.pi, np.pi, n)
    xyz = np.c_[ego[sample, :2] + radius[:, None] * np.c_[np.cos(phi), np.sin(phi)], rng.uniform(-1, 2, n)]
    label = rng.integers(0, len(DETECTION_CLASSES), n)
    attribute = rng.integers(-1, len(ATTRIBUTE_NAMES), n)
    attribute[np.isin(label, [CLASS_INDEX["traffic_cone"], CLASS_INDEX["barrier"]])] = -1
    velocity = rng.normal(0, 3, (n, 2))
    velocity[rng.random(n) < 0.1] = np.nan
    num_pts = rng.integers(0, 40, n)
    num_pts[rng.random(n) < 0.1] = 0
    gt = M.EvalBoxes(tokens, sample, xyz, rng.uniform(0.3, 5, (n, 3)), tilted_quat(rng, rng.uniform(-4, 4, n)),
                     label, velocity, attribute, np.full(n, -1.0), num_pts)
    return (with_twins(rng, gt, n // 20) if twins else gt), ego


def with_twins(rng: np.random.Generator, gt: M.EvalBoxes, n_twins: int) -> M.EvalBoxes:
    """Add GT sharing the xy centre of another GT (next to it) but not its z, size, yaw, velocity, attribute.

    Predictions are then equally close to both: which one the matching takes shows in the TP errors.
    """
    src = np.sort(rng.choice(len(gt), size=n_twins, replace=False))
    t = gt.select(src)
    twin = M.EvalBoxes(t.sample_tokens, t.sample, t.translation + [0, 0, 0.5], t.size * 1.4,
                       qmul(t.rotation, yaw_to_quat(np.full(len(t), 0.8))), t.label, t.velocity + 1.0,
                       np.where(t.attribute >= 0, (t.attribute + 1) % len(ATTRIBUTE_NAMES), -1), t.score, t.num_pts)
    rows = np.r_[np.arange(len(gt)), src]
    return concat([gt, twin]).select(np.argsort(rows, kind="stable"))


def tilted_quat(rng: np.random.Generator, yaw: np.ndarray) -> np.ndarray:
    """Quaternions ``[n, 4]``: yaw plus a small roll on a third of them, some not unit length."""
    roll = np.where(rng.random(len(yaw)) < 0.33, rng.normal(0, 0.1, len(yaw)), 0.0)
    q = qmul(yaw_to_quat(yaw), np.c_[np.cos(roll / 2), np.sin(roll / 2), np.zeros((len(yaw), 2))])
    return q * np.where(rng.random(len(yaw)) < 0.1, 2.0, 1.0)[:, None]


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions ``[n, 4]`` (w, x, y, z): rotation a after b."""
    w1, x1, y1, z1 = np.asarray(a, dtype=float).T
    w2, x2, y2, z2 = np.broadcast_to(np.asarray(b, dtype=float), np.shape(a)).T
    return np.c_[w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                 w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]


def racks_on_cycles(rng: np.random.Generator, gt: M.EvalBoxes) -> M.RackBoxes:
    """Racks around half the cycles (1 m above or in the box's height band) plus random racks."""
    cycles = np.flatnonzero(np.isin(gt.label, M.CYCLES))
    on = cycles[rng.random(len(cycles)) < 0.5]
    centre = gt.translation[on] + np.c_[rng.uniform(-0.5, 0.5, (len(on), 2)), rng.uniform(-0.3, 0.3, len(on))]
    stray = rng.choice(len(gt), size=min(len(gt), 10), replace=False)
    centre = np.r_[centre, gt.translation[stray] + rng.uniform(-3, 3, (len(stray), 3))]
    m = len(centre)
    return M.RackBoxes(np.r_[gt.sample[on], gt.sample[stray]], centre,
                       np.c_[rng.uniform(1.5, 3, m), rng.uniform(3, 8, m), rng.uniform(1, 2, m)],
                       tilted_quat(rng, rng.uniform(-np.pi, np.pi, m)))


def perturbed(rng: np.random.Generator, gt: M.EvalBoxes, keep: float, sigma: float) -> M.EvalBoxes:
    """Predictions from GT: a share kept, jittered, rescaled, some yaws flipped, noisy velocity/attributes."""
    rows = np.flatnonzero(rng.random(len(gt)) < keep)
    p = gt.select(rows)
    n = len(p)
    trans = p.translation + rng.normal(0, 1, (n, 3)) * rng.choice([0.1, 0.4, 1.0, 2.5], n)[:, None] * sigma
    yaw = rng.normal(0, 0.3, n) + np.where(rng.random(n) < 0.1, np.pi, 0)
    rot = qmul(p.rotation, yaw_to_quat(yaw))
    vel = np.where(np.isnan(p.velocity), rng.normal(0, 3, (n, 2)), p.velocity + rng.normal(0, 0.5, (n, 2)))
    vel[rng.random(n) < 0.03] = np.nan
    attr = np.where(rng.random(n) < 0.2, rng.integers(-1, len(ATTRIBUTE_NAMES), n), p.attribute)
    return M.EvalBoxes(p.sample_tokens, p.sample, trans, p.size * rng.uniform(0.8, 1.25, (n, 3)), rot, p.label,
                       vel, attr, tied_scores(rng, n))


def tied_scores(rng: np.random.Generator, n: int) -> np.ndarray:
    """Scores quantised to 0.1 (many ties), a few exactly 0."""
    return np.round(rng.uniform(0, 1, n), 1)


def false_positives(rng: np.random.Generator, gt: M.EvalBoxes, ego: np.ndarray, per_sample: int) -> M.EvalBoxes:
    """Random boxes of random classes around each ego."""
    s = len(gt.sample_tokens)
    sample = np.repeat(np.arange(s), rng.integers(0, 2 * per_sample + 1, s))
    n = len(sample)
    xyz = np.c_[ego[sample, :2] + rng.uniform(-55, 55, (n, 2)), rng.uniform(-1, 2, n)]
    return M.EvalBoxes(gt.sample_tokens, sample, xyz, rng.uniform(0.3, 5, (n, 3)),
                       yaw_to_quat(rng.uniform(-np.pi, np.pi, n)), rng.integers(0, len(DETECTION_CLASSES), n),
                       rng.normal(0, 3, (n, 2)), rng.integers(-1, len(ATTRIBUTE_NAMES), n), tied_scores(rng, n))


def concat(parts: list[M.EvalBoxes]) -> M.EvalBoxes:
    """Rows of several containers over the same samples, in order."""
    cols = ("sample", "translation", "size", "rotation", "label", "velocity", "attribute", "score", "num_pts")
    return M.EvalBoxes(parts[0].sample_tokens, *[np.concatenate([getattr(p, c) for p in parts]) for c in cols])


def crowded_sample(rng: np.random.Generator, gt: M.EvalBoxes, sample: int, n: int) -> M.EvalBoxes:
    """``n`` predictions in one sample, jittered copies of its GT (many duplicates per GT)."""
    src = rng.choice(np.flatnonzero(gt.sample == sample), size=n)
    p = gt.select(src)
    return M.EvalBoxes(p.sample_tokens, p.sample, p.translation + rng.normal(0, 0.6, (n, 3)), p.size, p.rotation,
                       p.label, np.nan_to_num(p.velocity), p.attribute, tied_scores(rng, n))


def random_case(seed: int, n_samples: int = 30, mean_gt: int = 15, fp_per_sample: int = 8, crowd: int = 500):
    """A random split with every edge case: (gt, racks, pred, ego)."""
    rng = np.random.default_rng(seed)
    gt, ego = random_gt(rng, n_samples, mean_gt, f"r{seed}_")
    gt = gt.select(gt.label != CLASS_INDEX["construction_vehicle"])   # a class only predictions have
    racks = racks_on_cycles(rng, gt)
    pred = concat([perturbed(rng, gt, 0.8, 1.0), false_positives(rng, gt, ego, fp_per_sample)])
    pred = pred.select(pred.sample != 3)                               # a sample with GT but no predictions
    crowd_sample = int(np.argmax(np.bincount(gt.sample)))
    pred = pred.select(pred.sample != crowd_sample)
    pred = concat([pred, crowded_sample(rng, gt, crowd_sample, crowd)])
    return gt, racks, pred.select(np.argsort(rng.permutation(n_samples)[pred.sample], kind="stable")), ego


# ----------------------------------------------------------------------------- config and containers
def test_cvpr_2019_config_equals_devkit():
    assert CFG.to_dict() == config_factory("detection_cvpr_2019").serialize()
    assert M.DetectionConfig.from_dict(json.loads(json.dumps(CFG.to_dict()))) == CFG
    with pytest.raises(StageError, match="dist_th_tp"):
        M.DetectionConfig.from_dict({**CFG.to_dict(), "dist_th_tp": 3.0})
    with pytest.raises(StageError, match="class_range"):
        M.DetectionConfig.from_dict({**CFG.to_dict(), "class_range": {"car": 50}})


def test_containers_round_trip():
    _, racks, pred, _ = random_case(0, n_samples=6, crowd=20)
    back = M.EvalBoxes.from_dict(json.loads(json.dumps(pred.to_dict())))
    for col in ("sample", "translation", "size", "rotation", "velocity", "label", "attribute", "score", "num_pts"):
        np.testing.assert_array_equal(getattr(back, col), getattr(pred, col))
    assert back.sample_tokens == pred.sample_tokens
    r = M.RackBoxes.from_dict(json.loads(json.dumps(racks.to_dict())))
    np.testing.assert_array_equal(r.rotation, racks.rotation)


# ----------------------------------------------------------------------------- filters
def test_filters_keep_exactly_the_devkits_boxes_in_its_order():
    gt, racks, pred, ego = random_case(1, n_samples=25)
    for boxes in (gt, pred):
        ours = M.filter_eval_boxes(M.add_center_dist(boxes, ego), racks, CFG.class_range)
        theirs = devkit_filtered(boxes, racks, ego)
        rows = np.array([b.row for b in theirs.all])
        np.testing.assert_array_equal(ours.translation, boxes.translation[rows])
        np.testing.assert_array_equal(ours.ego_dist, [b.ego_dist for b in theirs.all])
        assert len(rows) < len(boxes)


def test_bike_rack_filter_semantics():
    ego = np.zeros((2, 3))
    rack = M.RackBoxes([0], [[10.0, 0, 1]], [[2.0, 6.0, 2.0]], [yaw_to_quat(0.5)])
    # 3 boxes in the rack (bicycle, motorcycle, car), one above it, one in the other sample at the same spot.
    xyz = [[10, 0, 1], [11, 0.5, 1.5], [10, 0, 1], [10, 0, 2.5], [10, 0, 1]]
    labels = [CLASS_INDEX[c] for c in ("bicycle", "motorcycle", "car", "bicycle", "bicycle")]
    boxes = M.EvalBoxes(("a", "b"), [0, 0, 0, 0, 1], xyz, np.ones((5, 3)), yaw_to_quat(np.zeros(5)), labels)
    keep = M.bike_rack_mask(boxes, rack)
    np.testing.assert_array_equal(keep, [False, False, True, True, True])
    dk_box = Box([10.0, 0, 1], [2.0, 6.0, 2.0], Quaternion(yaw_to_quat(0.5)))
    np.testing.assert_array_equal(~keep[:4] | (np.array(labels[:4]) == CLASS_INDEX["car"]),
                                  points_in_box(dk_box, np.array(xyz[:4], dtype=float).T))
    kept = devkit_filtered(M.add_center_dist(boxes, ego), rack, ego)
    assert sorted(b.row for b in kept.all) == [2, 3, 4]


def test_class_range_is_strict_and_xy_only():
    ego = np.array([[100.0, 200.0, 0.0]])
    xyz = [[150, 200, 30], [149.999, 200, -5], [100, 240, 0], [100, 239.9, 0]]
    labels = [CLASS_INDEX["car"], CLASS_INDEX["car"], CLASS_INDEX["pedestrian"], CLASS_INDEX["pedestrian"]]
    boxes = M.add_center_dist(M.EvalBoxes(("a",), [0] * 4, xyz, np.ones((4, 3)), yaw_to_quat(np.zeros(4)), labels),
                              ego)
    np.testing.assert_array_equal(M.class_range_mask(boxes, CFG.class_range), [False, True, False, True])


# ----------------------------------------------------------------------------- parity
def test_gt_equal_submission_scores_one():
    rng = np.random.default_rng(7)
    gt, ego = random_gt(rng, 12, 25, "eq", twins=False)  # a twin's copy could take its twin: not GT-equal
    racks = racks_on_cycles(rng, gt)
    kept = M.filter_eval_boxes(M.add_center_dist(gt, ego), racks, CFG.class_range)
    pred = M.EvalBoxes(kept.sample_tokens, kept.sample, kept.translation, kept.size, kept.rotation, kept.label,
                       kept.velocity, kept.attribute, rng.uniform(0.1, 1, len(kept)))
    ours = assert_parity(gt, racks, pred, ego)
    assert ours.mean_ap == pytest.approx(1, abs=1e-12) and ours.nd_score == pytest.approx(1, abs=1e-12)
    assert all(abs(e) < 1e-12 for e in ours.tp_errors.values())


def isolated(boxes: M.EvalBoxes, radius: float) -> np.ndarray:
    """Boxes ``[N]`` with no other box of their sample and class within ``radius`` (xy)."""
    same = (boxes.sample[:, None] == boxes.sample) & (boxes.label[:, None] == boxes.label)
    near = M.center_distance(boxes.translation[:, None], boxes.translation[None]) < radius
    return ~(same & near & ~np.eye(len(boxes), dtype=bool)).any(1)


@pytest.mark.parametrize("kind", ["offset0.3", "offset0.7", "offset1.5", "offset3", "scale", "yawflip",
                                  "velocity", "attribute"])
def test_fixed_perturbations(kind):
    rng = np.random.default_rng(11)
    gt, ego = random_gt(rng, 10, 25, "fx")
    gt = gt.select((gt.num_pts > 0) & isolated(gt, 7.0))
    racks = M.RackBoxes.empty()
    n = len(gt)
    trans, size, rot, vel, attr = gt.translation.copy(), gt.size.copy(), gt.rotation.copy(), gt.velocity, gt.attribute
    if kind.startswith("offset"):
        phi = rng.uniform(-np.pi, np.pi, n)
        trans[:, :2] += float(kind[6:]) * np.c_[np.cos(phi), np.sin(phi)]
    elif kind == "scale":
        size *= 1.3
    elif kind == "yawflip":
        rot = qmul(rot, [0.0, 0.0, 0.0, 1.0])                          # +pi about the box's z
    elif kind == "velocity":
        vel = np.nan_to_num(vel) + [1.0, 0.0]
    else:
        attr = np.where(attr >= 0, (attr + 1) % len(ATTRIBUTE_NAMES), attr)
    pred = M.EvalBoxes(gt.sample_tokens, gt.sample, trans, size, rot, gt.label, vel, attr, tied_scores(rng, n))
    ours = assert_parity(gt, racks, pred, ego)
    if kind.startswith("offset"):
        d = float(kind[6:])
        ate = [ours.label_tp_errors[c]["trans_err"] for c in DETECTION_CLASSES]
        np.testing.assert_allclose(ate, d if d < CFG.dist_th_tp else 1.0, atol=1e-9)
        assert all(ours.label_aps[c][th] == 0 for c in DETECTION_CLASSES for th in CFG.dist_ths if th < d)


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_random_submissions_match_devkit(seed):
    gt, racks, pred, ego = random_case(seed)
    ours = assert_parity(gt, racks, pred, ego)
    assert 0 < ours.mean_ap < 1 and 0 < ours.nd_score < 1


def test_interleaved_rows_and_all_tied_scores_match_devkit():
    gt, racks, pred, ego = random_case(5, n_samples=20, crowd=50)
    rng = np.random.default_rng(5)
    pred = M.EvalBoxes(pred.sample_tokens, pred.sample, pred.translation, pred.size, pred.rotation, pred.label,
                       pred.velocity, pred.attribute, np.full(len(pred), 0.5)).select(rng.permutation(len(pred)))
    assert_parity(gt, racks, pred, ego)


def test_accumulate_calc_ap_calc_tp_per_class_match_devkit():
    gt, racks, pred, ego = random_case(6, n_samples=15, crowd=60)
    g = M.filter_eval_boxes(M.add_center_dist(gt, ego), racks, CFG.class_range)
    p = M.filter_eval_boxes(M.add_center_dist(pred, ego), racks, CFG.class_range)
    dk_g, dk_p = to_devkit(g), to_devkit(p)
    for name in ("car", "barrier", "bicycle", "construction_vehicle"):
        for th in (0.5, 2.0):
            ours = M.accumulate(g, p, CLASS_INDEX[name], th)
            theirs = dk_algo.accumulate(dk_g, dk_p, name, dk_algo.center_distance, th)
            assert_close(ours.to_dict(), theirs.serialize(), f"{name}:{th}")
            assert M.calc_ap(ours, 0.1, 0.1) == pytest.approx(dk_algo.calc_ap(theirs, 0.1, 0.1), abs=TOL)
            for metric in M.TP_METRICS:
                assert M.calc_tp(ours, 0.1, metric) == pytest.approx(dk_algo.calc_tp(theirs, 0.1, metric), abs=TOL)


def test_cummean_matches_devkit():
    from nuscenes.eval.common.utils import cummean
    for x in ([np.nan, 1.0, np.nan, 3.0], [np.nan, np.nan], [0.5, 0.25, 1.0]):
        np.testing.assert_array_equal(M.cummean(np.array(x)), cummean(np.array(x)))


# ----------------------------------------------------------------------------- a case worked by hand
def hand_case():
    """3 cars at x = 10, 20, 30 m (ego at the origin) and 4 car predictions.

    a: score 0.9, 0.3 m off GT 10 | b: score 0.8 at x = 45, 15 m from GT 30 (always FP)
    c: score 0.7, 0.7 m off GT 20 | d: score 0.6, 1.5 m off GT 30
    """
    gt = M.EvalBoxes(("s",), [0, 0, 0], [[10, 0, 0], [20, 0, 0], [30, 0, 0]], np.tile([2.0, 4, 1.5], (3, 1)),
                     yaw_to_quat(np.zeros(3)), [0, 0, 0], np.zeros((3, 2)), [PARKED] * 3, [-1.0] * 3, [10] * 3)
    pred = M.EvalBoxes(("s",), [0] * 4, [[10.3, 0, 0], [45, 0, 0], [20.7, 0, 0], [31.5, 0, 0]],
                       np.tile([2.0, 4, 1.5], (4, 1)), yaw_to_quat(np.zeros(4)), [0] * 4, np.zeros((4, 2)),
                       [PARKED] * 4, [0.9, 0.8, 0.7, 0.6])
    return gt, M.RackBoxes.empty(), pred, np.zeros((1, 3))


def hand_precision(r: float, th: float) -> float:
    """Interpolated precision at recall r, worked out by hand (rec / prec after each prediction a, b, c, d).

    0.5 m: TP F F F -> rec 1/3 x4, prec 1, 1/2, 1/3, 1/4: precision 1 up to recall 1/3, 0 after (right=0).
    1 m:   TP F TP F -> rec 1/3 1/3 2/3 2/3, prec 1 1/2 2/3 1/2: 1 until 1/3, then the line from (1/3, 1/2)
           to (2/3, 2/3) (np.interp takes the last of equal recalls on the left), 0 after 2/3.
    2, 4 m: TP F TP TP -> rec 1/3 1/3 2/3 1, prec 1 1/2 2/3 3/4: as 1 m up to 2/3, then (2/3, 2/3) to (1, 3/4).
    """
    if r < 1 / 3:
        return 1.0
    if th == 0.5:
        return 0.0
    if r < 2 / 3:
        return 0.5 + (r - 1 / 3) * 0.5
    return 0.0 if th == 1.0 else 2 / 3 + (r - 2 / 3) * 0.25


def hand_ate(r: float) -> float:
    """Translation error at recall r for 2 m, by hand.

    Matches a, c, d have errors 0.3, 0.7, 1.5 -> cummean 0.3, 0.5, 5/6 at confidences 0.9, 0.7, 0.6.
    Confidence at recall r: 0.9 below 1/3, 0.8 - 0.3 (r - 1/3) up to 2/3, 0.7 - 0.3 (r - 2/3) after.
    Error at confidence c: 0.5 - (c - 0.7) on [0.7, 0.9], 5/6 - (c - 0.6) / 0.3 on [0.6, 0.7].
    """
    if r < 1 / 3:
        return 0.3
    if r < 2 / 3:
        return 0.4 + 0.3 * (r - 1 / 3)
    return 0.5 + (r - 2 / 3)


def test_hand_made_case_exact_numbers():
    ours, data = M.score_detections(*hand_case(), CFG)
    grid = [k / 100 for k in range(11, 101)]                  # recalls above min_recall = 0.1
    for th in CFG.dist_ths:
        ap = sum(max(hand_precision(r, th) - 0.1, 0) for r in grid) / 90 / 0.9
        assert ours.label_aps["car"][th] == pytest.approx(ap, abs=1e-12)
    # 0.5 m: 23 recall points at precision 1 -> 23/90. 1 m: (23*0.9 + 33*(0.4 + 1/12)) / 81 = 36.65 / 81.
    assert ours.label_aps["car"][0.5] == pytest.approx(23 / 90, abs=1e-12)
    assert ours.label_aps["car"][1.0] == pytest.approx(36.65 / 81, abs=1e-12)
    assert ours.label_aps["car"][2.0] == pytest.approx(57.3475 / 81, abs=1e-12)
    # ATE: (23*0.3 + 33*0.45 + 34*(0.5 + 0.835 - 2/3)) / 90 = 44.47333.. / 90.
    assert ours.label_tp_errors["car"]["trans_err"] == pytest.approx(sum(map(hand_ate, grid)) / 90, abs=1e-12)
    assert ours.label_tp_errors["car"]["trans_err"] == pytest.approx((6.9 + 14.85 + 34 * (1.335 - 2 / 3)) / 90)
    assert all(ours.label_tp_errors["car"][m] == 0 for m in ("scale_err", "orient_err", "vel_err", "attr_err"))
    assert ours.mean_ap == pytest.approx((23 / 90 + 36.65 / 81 + 2 * 57.3475 / 81) / 4 / 10, abs=1e-12)
    assert data[("car", 2.0)].max_recall_ind == 100
    assert_parity(*hand_case())


# ----------------------------------------------------------------------------- submission files
def small_submission():
    pred = random_case(8, n_samples=5, crowd=30)[2]
    return pred, submission_dict(pred)


def write_json(tmp_path, data, name="results_nusc.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_submission_round_trip_and_devkit_reads_it(tmp_path):
    pred, _ = small_submission()
    grouped = pred.select(np.argsort(M.devkit_order(pred.sample)))
    write_submission(tmp_path / "results_nusc.json", grouped)
    back, meta = load_submission(tmp_path / "results_nusc.json", pred.sample_tokens)
    assert meta["use_camera"] is True
    for col in ("sample", "translation", "size", "rotation", "velocity", "label", "attribute", "score"):
        np.testing.assert_array_equal(getattr(back, col), getattr(grouped, col))
    dk, _ = dk_loaders.load_prediction(str(tmp_path / "results_nusc.json"), 500, DetectionBox)
    assert [b.detection_score for b in dk.all] == back.score.tolist()
    assert set(dk.sample_tokens) == set(pred.sample_tokens)


def test_metrics_summary_has_the_devkits_keys(tmp_path):
    ours, data = M.score_detections(*hand_case(), CFG)
    theirs, _ = devkit_evaluate(*hand_case())
    write_metrics(tmp_path, ours, data)
    summary = json.loads((tmp_path / "metrics_summary.json").read_text())
    expected = json.loads(json.dumps(theirs.serialize()))
    assert list(summary) == list(expected) + ["meta"]
    assert summary["label_aps"]["car"].keys() == expected["label_aps"]["car"].keys()
    assert M.DetectionMetrics.from_dict(summary).nd_score == pytest.approx(ours.nd_score, abs=1e-15)
    details = json.loads((tmp_path / "metrics_details.json").read_text())
    assert "car:2.0" in details and len(details) == 40


def _mutate(results, token, i, field, value):
    results[token][i][field] = value


@pytest.mark.parametrize("case,message", [
    ("missing_sample", "missing"),
    ("extra_sample", "not in the evaluated split"),
    ("too_many", "at most 500"),
    ("unknown_class", "'detection_name'"),
    ("unknown_attribute", "'attribute_name'"),
    ("short_translation", "'translation' must be a list of 3"),
    ("string_rotation", "'rotation' must be a list of 4"),
    ("nan_size", "'size' is NaN"),
    ("nan_score", "'detection_score' is NaN"),
    ("missing_velocity", "missing field 'velocity'"),
    ("wrong_token", "'sample_token'"),
    ("zero_size", "'size' must be > 0"),
])
def test_submission_loader_errors(tmp_path, case, message):
    pred, data = small_submission()
    results = data["results"]
    token = next(t for t, boxes in results.items() if boxes)
    if case == "missing_sample":
        del results[token]
    elif case == "extra_sample":
        results["not-a-sample"] = []
        token = "not-a-sample"
    elif case == "too_many":
        results[token] = results[token] * (501 // len(results[token]) + 1)
    else:
        field, value = {"unknown_class": ("detection_name", "cat"), "unknown_attribute": ("attribute_name", "x"),
                        "short_translation": ("translation", [1.0, 2.0]), "string_rotation": ("rotation", "up"),
                        "nan_size": ("size", [1.0, float("nan"), 1.0]), "nan_score": ("detection_score", float("nan")),
                        "missing_velocity": ("velocity", None), "wrong_token": ("sample_token", "other"),
                        "zero_size": ("size", [1.0, 0.0, 1.0])}[case]
        _mutate(results, token, -1, field, value)
        if case == "missing_velocity":
            del results[token][-1]["velocity"]
    path = write_json(tmp_path, data)
    with pytest.raises(StageError, match=message) as err:
        load_submission(path, pred.sample_tokens)
    text = str(err.value)
    assert str(path) in text and token in text and "\n" not in text


def test_submission_loader_file_errors_and_nan_velocity(tmp_path):
    pred, data = small_submission()
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(StageError, match="not valid JSON"):
        load_submission(bad, pred.sample_tokens)
    with pytest.raises(StageError, match="'results'"):
        load_submission(write_json(tmp_path, {"meta": {}}), pred.sample_tokens)
    with pytest.raises(StageError, match="'meta'"):
        load_submission(write_json(tmp_path, {"results": data["results"]}), pred.sample_tokens)
    token = next(t for t, boxes in data["results"].items() if boxes)
    data["results"][token][0]["velocity"] = [float("nan"), float("nan")]
    boxes, _ = load_submission(write_json(tmp_path, data), pred.sample_tokens)
    assert np.isnan(boxes.velocity).sum() >= 2


def test_empty_split_round_trips_and_scores_zero(tmp_path):
    empty = M.EvalBoxes.empty(("a", "b"))
    write_submission(tmp_path / "results_nusc.json", empty)
    back, _ = load_submission(tmp_path / "results_nusc.json", ("a", "b"))
    assert len(back) == 0
    metrics, _ = M.score_detections(empty, M.RackBoxes.empty(), back, np.zeros((2, 3)), CFG)
    assert metrics.mean_ap == 0 and metrics.nd_score == 0 and metrics.tp_errors["trans_err"] == 1
