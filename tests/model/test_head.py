"""BEV side: per-frame layers / encoder shapes, CenterPoint targets, losses, decoding, NMS, BEV augmentation."""
import math
from collections.abc import Mapping

import numpy as np
import pytest
import torch

from conftest import wrap_angle
from oracles import cell_index
from pipelines.core import geometry as g
from pipelines.core.config import DecodeConfig
from pipelines.core.contract import StageError
from pipelines.core.vocabulary import CLASS_INDEX, DETECTION_CLASSES, TASK_GROUPS
from pipelines.data.augment import augment_bev, augment_boxes, bev_augment_matrix
from pipelines.evaluation.decode import (
    _circles_overlap,
    attribute_names,
    bev_rectangles,
    circle_nms,
    decode,
    global_boxes,
    greedy_keep,
    rotated_iou_pairs,
    rotated_nms,
)
from pipelines.model.bev import BevEncoder, FrameBevLayers
from pipelines.model.head import (
    HEADS,
    CenterPointHead,
    build_targets,
    centerpoint_loss,
    gaussian_focal_loss,
    gaussian_radius,
)

GRID = g.BevGrid()


def _boxes(centers, labels, seed=0, velocity=None):
    rng = np.random.default_rng(seed)
    n = len(centers)
    return {"center": np.asarray(centers, dtype=np.float64), "label": np.asarray(labels),
            "size": rng.uniform([0.5, 0.5, 0.8], [3.0, 12.0, 3.5], (n, 3)), "yaw": rng.uniform(-np.pi, np.pi, n),
            "velocity": rng.normal(0, 3, (n, 2)) if velocity is None else np.asarray(velocity, dtype=np.float64)}


def _random_boxes(n, seed, spread=55.0):
    rng = np.random.default_rng(seed)
    centers = np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(-1, 2, n)]
    return _boxes(centers, rng.integers(0, 10, n), seed)


# ----------------------------------------------------------------------------- shapes
def test_head_and_encoder_shapes():
    c = 8
    head = CenterPointHead(2 * c, share_ch=16, head_ch=16)
    out = head(torch.zeros(1, 2 * c, 128, 128))
    assert len(out) == 6
    for task, maps in zip(TASK_GROUPS, out):
        assert maps["heatmap"].shape == (1, len(task), 128, 128)
        assert {k: v.shape[1] for k, v in maps.items() if k != "heatmap"} == dict(HEADS)
    for task_head in head.task_heads:
        assert torch.all(task_head.branches["heatmap"][-1].bias == -2.19)
    assert FrameBevLayers(c)(torch.zeros(2, c, 32, 48)).shape == (2, c, 32, 48)
    enc = BevEncoder(2 * c, widths=(8, 16, 32), out_ch=24)
    assert enc(torch.zeros(2, 2 * c, 128, 128)).shape == (2, 24, 128, 128)
    assert enc(torch.zeros(1, 2 * c, 32, 48)).shape == (1, 24, 32, 48)
    with pytest.raises(ValueError, match="not a multiple of its strides' 8"):
        enc(torch.zeros(1, 2 * c, 30, 42))


# ----------------------------------------------------------------------------- targets
def test_peak_at_centre_cell_and_offset_target():
    box = _boxes([[10.3, -20.5, 1.2]], [CLASS_INDEX["truck"]], velocity=[[1.0, -2.0]])
    tgt = build_targets([box], GRID)[1]  # truck task
    row, col, inside = cell_index(GRID, box["center"][0, :2])
    assert inside and (row, col) == (38, 76)
    heat = tgt["heatmap"][0, 0]  # truck channel
    assert heat[row, col] == 1.0 and heat.max() == 1.0 and int(heat.argmax()) == row * 128 + col
    assert tgt["heatmap"][0, 1].max() == 0  # construction_vehicle channel empty
    assert tgt["mask"][0].sum() == 1 and tgt["ind"][0, 0] == row * 128 + col
    u, v = GRID.to_cell(box["center"][0, :2])
    expect = [u - col, v - row, 1.2, *np.log(box["size"][0]), np.sin(box["yaw"][0]), np.cos(box["yaw"][0]), 1, -2]
    np.testing.assert_allclose(tgt["target"][0, 0].numpy(), expect, atol=1e-6)
    assert tgt["weight"][0, 0].tolist() == [1.0] * 10
    assert all(t["mask"].sum() == 0 for i, t in enumerate(build_targets([box], GRID)) if i != 1)


def _radius_oracle(l, w, o):
    """Scalar CornerNet radius: the three quadratics a r^2 - b r + c = 0, taking (b + sqrt(b^2 - 4ac)) / 2."""
    def root(a, b, c):
        return (b + math.sqrt(b * b - 4 * a * c)) / 2
    return min(root(1, l + w, l * w * (1 - o) / (1 + o)), root(4, 2 * (l + w), (1 - o) * l * w),
               root(4 * o, -2 * o * (l + w), (o - 1) * l * w))


def _heatmap_oracle(boxes, grid, task, min_radius=2, overlap=0.1):
    """Per-box loop: CenterNet's draw_umich_gaussian with a slice max."""
    h, w = grid.shape
    heat = np.zeros((len(boxes), len(task), h, w), np.float32)
    for b, bx in enumerate(boxes):
        for center, size, label in zip(bx["center"], bx["size"], bx["label"]):
            name = [k for k, v in CLASS_INDEX.items() if v == label][0]
            row, col, inside = cell_index(grid, center[:2])
            if name not in task or not inside:
                continue
            r = max(min_radius, int(_radius_oracle(size[1] / grid.cell, size[0] / grid.cell, overlap)))
            sigma = (2 * r + 1) / 6
            y, x = np.ogrid[-r:r + 1, -r:r + 1]
            gauss = np.exp(-(x * x + y * y) / (2 * sigma * sigma)).astype(np.float32)
            gauss[gauss < np.finfo(np.float32).eps] = 0
            top, bottom, left, right = min(row, r), min(h - row, r + 1), min(col, r), min(w - col, r + 1)
            k = task.index(name)
            window = heat[b, k, row - top:row + bottom, col - left:col + right]
            np.maximum(window, gauss[r - top:r + bottom, r - left:r + right], out=window)
    return heat


def test_vectorised_gaussians_equal_loop_oracle():
    boxes = [_random_boxes(80, seed) for seed in range(3)]
    boxes[0]["size"][:3] = [[2.0, 30.0, 3.0], [0.3, 0.3, 1.0], [12.0, 12.0, 4.0]]  # wide radius spread
    targets = build_targets(boxes, GRID)
    for task, tgt in zip(TASK_GROUPS, targets):
        np.testing.assert_allclose(tgt["heatmap"].numpy(), _heatmap_oracle(boxes, GRID, task), atol=1e-6)
    ls, ws = np.random.default_rng(1).uniform(0.2, 40, (2, 50))
    ours = gaussian_radius(torch.tensor(ls), torch.tensor(ws), 0.1).numpy()
    np.testing.assert_allclose(ours, [_radius_oracle(a, b, 0.1) for a, b in zip(ls, ws)], rtol=1e-12)


def test_nan_velocity_masked_and_slot_limits():
    box = _boxes([[0.0, 0.0, 0.0], [20.0, 5.0, 0.0], [80.0, 0.0, 0.0], [-30, 2, 0]], [0, 0, 0, 0],
                 velocity=[[np.nan, np.nan], [1.0, 1.0], [0, 0], [0, 0]])
    tgt = build_targets([box, box], GRID, max_objs=2)[0]
    assert tgt["mask"].tolist() == [[True, True], [True, True]]  # the 80 m box is outside; the 4th over max_objs
    assert torch.isfinite(tgt["target"]).all()
    assert tgt["weight"][0, 0, 8:].tolist() == [0, 0] and tgt["weight"][0, 1, 8:].tolist() == [1, 1]
    assert tgt["weight"][0, 0, :8].tolist() == [1] * 8
    assert (tgt["heatmap"] == 1).sum() == 4


# ----------------------------------------------------------------------------- decoding
def _perfect_preds(targets, grid):
    """Logit(target heatmap) and regression maps holding each object's code at its cell."""
    h, w = grid.shape
    preds = []
    for tgt in targets:
        b = tgt["heatmap"].shape[0]
        maps = torch.zeros(b, 10, h * w)
        bi, oi = torch.nonzero(tgt["mask"], as_tuple=True)
        maps[bi, :, tgt["ind"][bi, oi]] = tgt["target"][bi, oi]
        maps = maps.view(b, 10, h, w)
        pred = {"heatmap": torch.logit(tgt["heatmap"].clamp(1e-6, 1 - 1e-6))}
        start = 0
        for name, n in HEADS:
            pred[name] = maps[:, start:start + n]
            start += n
        preds.append(pred)
    return preds


def _sort(boxes):
    order = np.lexsort((np.round(boxes["center"][:, 1], 3), np.round(boxes["center"][:, 0], 3)))
    return {k: np.asarray(v)[order] for k, v in boxes.items()}


def test_decode_inverts_targets_and_goes_global():
    rng = np.random.default_rng(4)
    xy = np.stack(np.meshgrid(np.arange(-45, 46, 15.0), np.arange(-45, 46, 15.0)), -1).reshape(-1, 2)
    xy += rng.uniform(-3, 3, xy.shape)
    boxes = _boxes(np.c_[xy, rng.uniform(-1, 2, len(xy))], rng.integers(0, 10, len(xy)), 5)
    boxes["size"][:, :2] = rng.uniform(0.4, 6.0, (len(xy), 2))
    boxes["velocity"][::3] = [0.1, 0.05]
    other = _random_boxes(1, 9, spread=10)
    peaks_only = DecodeConfig(max_pool=True)  # the perfect maps' Gaussian shoulders are not boxes here
    out = decode(_perfect_preds(build_targets([boxes, other], GRID), GRID), GRID, peaks_only)
    assert len(out) == 2 and len(out[1]["score"]) == 1
    got, want = _sort({k: v.numpy() for k, v in out[0].items()}), _sort(boxes)
    assert len(got["score"]) == len(xy) and (got["score"] > 0.99).all()
    np.testing.assert_allclose(got["center"], want["center"], atol=1e-4)
    np.testing.assert_allclose(got["size"], want["size"], rtol=1e-5)
    np.testing.assert_allclose(wrap_angle(got["yaw"] - want["yaw"]), 0, atol=1e-5)
    np.testing.assert_allclose(got["velocity"], want["velocity"], atol=1e-5)
    assert got["label"].tolist() == want["label"].tolist()
    _check_global(got, want)


def _check_global(boxes, want):
    """to_global of decoded boxes against nuscenes-devkit's Box.rotate / translate of the original ones."""
    pyquaternion = pytest.importorskip("pyquaternion")
    from nuscenes.utils.data_classes import Box

    e2g = g.make_transform([600.0, 1600.0, 0.4], g.matrix_to_quat(
        g.rot_z(np.float64(2.1)) @ g.quat_to_matrix([0.999, 0.02, -0.03, 0.0])))
    records = to_global(boxes, e2g, sample_token="tok")
    assert len(records) == len(boxes["score"]) and records[0]["sample_token"] == "tok"
    for rec, c, s, yaw, v in zip(records, want["center"], want["size"], want["yaw"], want["velocity"]):
        ref = Box(c, s, pyquaternion.Quaternion(g.yaw_to_quat(yaw)), velocity=(v[0], v[1], 0.0))
        ref.rotate(pyquaternion.Quaternion(g.matrix_to_quat(e2g[:3, :3])))
        ref.translate(e2g[:3, 3])
        np.testing.assert_allclose(rec["translation"], ref.center, atol=1e-4)
        q = np.asarray(rec["rotation"])
        assert abs(abs(q @ ref.orientation.elements) - 1) < 1e-9
        np.testing.assert_allclose(rec["velocity"], ref.velocity[:2], atol=1e-5)
        np.testing.assert_allclose(rec["size"], s, rtol=1e-5)


def test_attribute_from_speed():
    def names(label, vel):
        boxes = {"center": np.zeros((1, 3)), "size": np.ones((1, 3)), "yaw": np.zeros(1),
                 "velocity": np.array([vel]), "label": np.array([CLASS_INDEX[label]]), "score": np.ones(1)}
        rec = to_global(boxes, np.eye(4))[0]
        assert rec["detection_name"] == label
        return rec["attribute_name"]
    assert names("car", [0.1, 0.1]) == "vehicle.parked" and names("car", [0.2, 0.1]) == "vehicle.moving"
    assert names("bicycle", [0.0, 0.19]) == "cycle.without_rider" and names("bicycle", [0, 3]) == "cycle.with_rider"
    assert names("pedestrian", [0.3, 0]) == "pedestrian.moving"
    assert names("pedestrian", [0, 0]) == "pedestrian.standing"
    assert names("barrier", [2, 2]) == ""


def _random_preds(b, h, w, seed, scale=3.0):
    gen = torch.Generator().manual_seed(seed)
    return [{"heatmap": torch.randn(b, len(t), h, w, generator=gen) * scale,
             **{name: torch.randn(b, n, h, w, generator=gen) * 0.5 for name, n in HEADS}} for t in TASK_GROUPS]


NO_NMS = {"nms_iou": (2.0,) * 6, "circle_radius": (0.0,) * 6, "post_max_size": 10_000}


@pytest.mark.parametrize("max_pool", [False, True])
def test_score_threshold_and_500_cap(max_pool):
    grid = g.BevGrid(-25.6, 25.6, -25.6, 25.6, 0.8)
    preds = _random_preds(2, 64, 64, 0)
    out = decode(preds, grid, DecodeConfig(max_pool=max_pool, **NO_NMS))
    for b, res in enumerate(out):
        assert len(res["score"]) == 500 and (res["score"] > 0.1).all()
        assert (res["score"][:-1] >= res["score"][1:]).all()
        # the 500 best of every task's (<= topk) scores (only its 3x3 peaks with max_pool), all tasks pooled
        pooled = []
        for p in preds:
            prob = torch.sigmoid(p["heatmap"][b:b + 1])
            if max_pool:
                prob = prob * (torch.nn.functional.max_pool2d(prob, 3, 1, 1) == prob)
            pooled.append(prob.flatten().topk(500).values)
        best = torch.cat(pooled).sort(descending=True).values[:500]
        np.testing.assert_allclose(res["score"].numpy(), best.double().numpy(), rtol=1e-6)
    default = decode(preds, grid)
    assert all(len(r["score"]) <= 6 * 83 for r in default)
    cold = [{**p, "heatmap": torch.full_like(p["heatmap"], -2.2)} for p in preds]  # sigmoid 0.0998 < 0.1
    assert all(len(r["score"]) == 0 for r in decode(cold, grid))


def _pair_maps(task: int, cls: int, size: float, gap_cells: int = 1) -> list[dict]:
    """Maps with two boxes of task ``task``, class ``cls`` (within the task), ``size`` m square, ``gap_cells`` apart
    along x on a 0.8 m grid (scores 0.9 and 0.8), nothing else."""
    h = w = 32
    preds = []
    for i, t in enumerate(TASK_GROUPS):
        p = {"heatmap": torch.full((1, len(t), h, w), -9.0), **{n: torch.zeros(1, c, h, w) for n, c in HEADS}}
        p["dim"][:] = float(np.log(size))
        p["rot"][:, 1] = 1.0  # cos = 1: yaw 0
        if i == task:
            p["heatmap"][0, cls, 16, 16], p["heatmap"][0, cls, 16, 16 + gap_cells] = 2.197, 1.386
        preds.append(p)
    return preds


def test_scale_nms_and_per_task_iou_follow_the_reference():
    grid = g.BevGrid(-12.8, 12.8, -12.8, 12.8, 0.8)
    ped, cone = TASK_GROUPS.index(("pedestrian", "traffic_cone")), 1
    # two 0.6 m pedestrians 0.8 m apart do not overlap; scaled x4.5 (2.7 m) their IoU is 0.54 > 0.5: one is left
    unscaled = DecodeConfig(nms_scale=tuple((1.0,) * len(t) for t in TASK_GROUPS))
    assert len(decode(_pair_maps(ped, 0, 0.6), grid, unscaled)[0]["score"]) == 2
    assert len(decode(_pair_maps(ped, 0, 0.6), grid)[0]["score"]) == 1
    # traffic cones (x9.0) 2 cells apart: 5.4 m squares 1.6 m apart, IoU 0.54 > 0.5
    assert len(decode(_pair_maps(ped, cone, 0.6, gap_cells=2), grid)[0]["score"]) == 1
    # cars (x1.0) of 2 m, 0.8 m apart: IoU 0.43 > 0.2, one left; with the pedestrian task's 0.5 both would stay
    car = TASK_GROUPS.index(("car",))
    assert len(decode(_pair_maps(car, 0, 2.0), grid)[0]["score"]) == 1
    assert len(decode(_pair_maps(car, 0, 2.0), grid, DecodeConfig(nms_iou=(0.5,) * 6))[0]["score"]) == 2
    # barriers: circle NMS, 1 m: 0.8 m apart -> one; 2 cells (1.6 m) apart -> both
    barrier = TASK_GROUPS.index(("barrier",))
    assert len(decode(_pair_maps(barrier, 0, 0.5), grid)[0]["score"]) == 1
    assert len(decode(_pair_maps(barrier, 0, 0.5, gap_cells=2), grid)[0]["score"]) == 2


def test_decode_config_needs_one_value_per_task_and_class():
    with pytest.raises(StageError, match=r"\[decode\] nms_iou: one value per task group \(6\), got 2"):
        DecodeConfig(nms_iou=(0.2, 0.5))
    with pytest.raises(StageError, match=r"nms_scale: one factor per class of each task group \[1, 2, 2, 1, 2, 2\]"):
        DecodeConfig(nms_scale=((1.0,),) * 6)


# ----------------------------------------------------------------------------- IoU and NMS
def _shapely_iou(a, b):
    from shapely.geometry import Polygon

    pa, pb = Polygon(a), Polygon(b)
    inter = pa.intersection(pb).area
    return inter / (pa.area + pb.area - inter)


def test_rotated_iou_matches_shapely():
    pytest.importorskip("shapely")
    rng = np.random.default_rng(0)
    n = 400
    a = np.c_[rng.uniform(-3, 3, (n, 2)) + 40, rng.uniform(0.2, 6, (n, 2)), rng.uniform(-4, 4, n)]
    b = np.c_[rng.uniform(-3, 3, (n, 2)) + 40, rng.uniform(0.2, 6, (n, 2)), rng.uniform(-4, 4, n)]
    b[:20] = a[:20]  # identical
    b[20:40, 2:4] = a[20:40, 2:4] * 0.5  # contained, same centre
    b[20:40, :2], b[20:40, 4] = a[20:40, :2], a[20:40, 4] + rng.uniform(-0.3, 0.3, 20)
    b[40:50, 4] = a[40:50, 4] + np.pi / 2  # crossed
    b[40:50, :2] = a[40:50, :2]
    ours = rotated_iou_pairs(torch.tensor(a), torch.tensor(b)).numpy()
    # Corners through the devkit-order geometry.box_corners (top face 0, 1, 5, 4), not bev_rectangles.
    def corners(r):
        corners3d = g.box_corners(np.c_[r[:, :2], np.zeros(n)], np.c_[r[:, 2:4], np.ones(n)], r[:, 4])
        return corners3d[:, [0, 1, 5, 4], :2]
    ref = np.array([_shapely_iou(p, q) for p, q in zip(corners(a), corners(b))])
    assert 0.3 < (ref > 0).mean() < 1.0
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    np.testing.assert_allclose(ours[:20], 1.0, atol=1e-9)
    m = rotated_iou_matrix(torch.tensor(a[:30]), torch.tensor(b[:40])).numpy()
    assert m.shape == (30, 40)
    np.testing.assert_allclose(np.diag(m), ours[:30], atol=1e-12)
    pair = bev_rectangles(torch.tensor(np.stack([a[3], b[35]])))
    np.testing.assert_allclose(m[3, 35], _shapely_iou(*pair), atol=1e-5)


def test_nms_keeps_best_of_overlapping_and_all_disjoint():
    rect = torch.tensor([[0.0, 0, 2, 4, 0.1], [0.3, 0.2, 2, 4, 0.0], [10, 0, 2, 4, 0], [10, 4.5, 2, 4, 1.5]],
                        dtype=torch.float64)
    keep = rotated_nms(rect, torch.tensor([0.5, 0.9, 0.3, 0.4]), iou_threshold=0.2)
    assert keep.tolist() == [1, 3, 2]
    assert rotated_nms(rect, torch.tensor([0.5, 0.9, 0.3, 0.4]), max_keep=2).tolist() == [1, 3]
    centres = torch.tensor([[0.0, 0.0], [0.9, 0.0], [0.0, 1.1], [5, 5]])
    assert circle_nms(centres, torch.tensor([0.2, 0.8, 0.5, 0.1]), radius=1.0).tolist() == [1, 2, 3]
    assert circle_nms(centres, torch.tensor([0.9, 0.8, 0.5, 0.1]), radius=1.0).tolist() == [0, 2, 3]


def test_greedy_keep_equals_sequential_greedy():
    rng = np.random.default_rng(3)
    for _ in range(5):
        n = 120
        rect = torch.tensor(np.c_[rng.uniform(-8, 8, (n, 2)), rng.uniform(0.5, 4, (n, 2)), rng.uniform(-3, 3, n)])
        iou = rotated_iou_matrix(rect, rect).numpy()
        removed, expect = np.zeros(n, bool), []
        for i in range(n):  # boxes already in score order
            if not removed[i]:
                expect.append(i)
                removed |= iou[i] > 0.2
        assert np.flatnonzero(greedy_keep(torch.tensor(iou > 0.2)).numpy()).tolist() == expect
        assert rotated_nms(rect, torch.linspace(1, 0, n)).tolist() == expect[:83]


# ----------------------------------------------------------------------------- augmentation
@pytest.mark.parametrize("flip_x, flip_y, rot, scale, shift", [
    (True, False, 0.0, 1.0, 0), (False, True, 0.0, 1.0, 0), (False, False, 0.5, 1.0, 0),
    (False, False, 0.0, 1.05, 0), (True, True, -0.35, 0.95, 0), (True, False, 2.5, 1.02, 0),
    (False, True, 1.0, 1.0, 1)])
def test_bev_augmentation_keeps_maps_and_boxes_aligned(flip_x, flip_y, rot, scale, shift):
    m = bev_augment_matrix(flip_x, flip_y, rot, scale)
    m[:3, 3] = np.array([6.1, -3.3, 0.2]) * shift  # a general 4x4 (e.g. with a translation) works too
    box = _boxes([GRID.to_metres(np.array([80.5, 55.5]))], [0], velocity=[[1.0, 2.0]])
    box["center"] = np.c_[box["center"][:, :2], [0.7]]
    row, col, _ = cell_index(GRID, box["center"][:, :2])
    vol = torch.zeros(2, 3, 4, *GRID.shape)  # B x T x C x H x W
    vol[:, :, :, row[0], col[0]] = torch.arange(1.0, 5.0)
    aug = augment_bev(vol, np.stack([m, np.eye(4)]), GRID)
    new = augment_boxes(box, m)
    r, c, inside = cell_index(GRID, new["center"][:, :2])
    assert inside[0]
    peak = np.unravel_index(int(aug[0, 1, 2].argmax()), GRID.shape)
    assert abs(peak[0] - r[0]) <= 1 and abs(peak[1] - c[0]) <= 1
    assert torch.allclose(aug[0, :, :, peak[0], peak[1]] / aug[0, 0, 0, peak[0], peak[1]], torch.arange(1.0, 5.0))
    assert torch.equal(aug[1], vol[1])  # identity for the second sample
    # Boxes: the augmented box's corners are the transformed corners (as a set, flips reverse the order).
    before = g.apply_transform(m, g.box_corners(box["center"][0], box["size"][0], box["yaw"][0]))
    after = g.box_corners(new["center"][0], new["size"][0], new["yaw"][0])
    np.testing.assert_allclose(np.sort(after, axis=0), np.sort(before, axis=0), atol=1e-9)
    np.testing.assert_allclose(new["velocity"][0], m[:2, :2] @ [1.0, 2.0])
    assert new["label"] is box["label"]


def test_augment_bev_single_matrix_any_leading_dims():
    m = bev_augment_matrix(True, False, 0.0, 1.0)
    vol = torch.arange(2 * 128 * 128, dtype=torch.float16).reshape(2, 1, 128, 128)
    out = augment_bev(vol, m, GRID)
    assert out.dtype == torch.float16 and out.shape == vol.shape
    assert torch.equal(out, vol.flip(-1))  # x -> -x mirrors columns exactly on a symmetric grid


# ----------------------------------------------------------------------------- losses
def test_focal_loss_zero_for_perfect_and_l1_masks():
    boxes = [_random_boxes(30, 1), _random_boxes(20, 2)]
    targets = build_targets(boxes, GRID)
    hm = targets[0]["heatmap"]
    perfect = torch.where(hm == 1, 30.0, -30.0)
    assert gaussian_focal_loss(perfect, hm) < 1e-6
    assert gaussian_focal_loss(torch.zeros_like(hm), hm) > 0.1
    preds = _perfect_preds(targets, GRID)
    for p in preds:
        p["heatmap"] = torch.where(p["heatmap"] > 13, 30.0, -30.0)
    losses = centerpoint_loss(preds, targets)
    assert losses["total"] < 1e-5 and losses["bbox"] < 1e-6
    for p in preds:
        p["vel"] = p["vel"] + 1.0  # velocity off by 1 m/s everywhere
    n = sum(t["mask"].sum() for t in targets)
    assert 0 < float(centerpoint_loss(preds, targets, vel_weight=0.2)["bbox"]) < \
        float(centerpoint_loss(preds, targets, vel_weight=1.0)["bbox"])
    full = sum(float(centerpoint_loss(preds, targets, vel_weight=1.0)[f"task{i}.bbox"]) * float(t["mask"].sum())
               for i, t in enumerate(targets))
    assert abs(full - 2 * float(n)) < 1e-2  # |1| on vx and vy per object


def test_training_a_random_head_reduces_the_loss():
    torch.manual_seed(0)
    grid = g.BevGrid(-6.4, 6.4, -6.4, 6.4, 0.8)  # 16 x 16
    tasks = (("car",), ("pedestrian", "traffic_cone"))
    boxes = [_boxes([[2.0, 1.0, 0.5], [-3.0, -4.0, 0.2], [4.0, -3.5, 1.0]], [0, 5, 8], 6)]
    targets = build_targets(boxes, grid, tasks)
    head = CenterPointHead(8, tasks, share_ch=16, head_ch=16)
    feats = torch.randn(1, 8, 16, 16)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    history = []
    for _ in range(12):
        loss = centerpoint_loss(head(feats), targets)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert history[-1] < 0.5 * history[0]


# ----------------------------------------------------------------------------- oracles (test-only)

def rotated_iou_matrix(rect_a: torch.Tensor, rect_b: torch.Tensor) -> torch.Tensor:
    """IoU ``N x M`` of BEV rectangles ``[N, 5]`` and ``[M, 5]``; only circle-overlapping pairs are clipped."""
    i, j = torch.nonzero(_circles_overlap(rect_a, rect_b), as_tuple=True)
    iou = torch.zeros(len(rect_a), len(rect_b), dtype=rect_a.dtype, device=rect_a.device)
    iou[i, j] = rotated_iou_pairs(rect_a[i], rect_b[j])
    return iou


def to_global(boxes: Mapping[str, np.ndarray | torch.Tensor], lidar_ego2global: np.ndarray,
              sample_token: str | None = None) -> list[dict]:
    """BEV-frame detections -> nuScenes submission records (JSON-able dicts), ``sample_token`` added if given."""
    g = global_boxes(boxes, lidar_ego2global)
    attrs = attribute_names(g["label"], g["speed"])
    records = [{"translation": t.tolist(), "size": s.tolist(), "rotation": q.tolist(), "velocity": v.tolist(),
                "detection_name": DETECTION_CLASSES[int(c)], "detection_score": float(p), "attribute_name": a}
               for t, s, q, v, c, p, a in zip(g["translation"], g["size"], g["rotation"], g["velocity"],
                                              g["label"], g["score"], attrs)]
    if sample_token is not None:
        records = [{"sample_token": sample_token, **r} for r in records]
    return records
