"""The fusion graph's CenterPoint maps -> boxes, in numpy (the manifest's ``host.computes.decode``): per task the
sigmoid heatmap (3 x 3 peaks with ``max_pool``), the ``topk`` best (class, cell) scores, score > threshold, rotated
BEV-IoU NMS on Scale-NMS rectangles or circle NMS, at most ``post_max_size``; the tasks merged, the ``max_boxes``
best kept. Then the boxes in the global frame, as a nuScenes submission's records.

The same rules as sfcli's ``evaluation.decode`` (its torch form); ``tests/runtime`` checks the two agree.
"""
from __future__ import annotations

import dataclasses

import numpy as np

CODE_MAPS = (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))  # the 10 regression channels, in order


@dataclasses.dataclass(frozen=True)
class DecodeSettings:
    """The manifest's ``runtime.decode`` (sfcli's ``[decode]``) and the class names of each task."""

    tasks: tuple[tuple[str, ...], ...]
    classes: tuple[str, ...]
    max_pool: bool
    score_threshold: float
    topk: int
    post_max_size: int
    max_boxes: int
    nms_iou: tuple[float, ...]
    circle_radius: tuple[float, ...]
    nms_scale: tuple[tuple[float, ...], ...]


# ----------------------------------------------------------------------------- peaks
def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic of float32 logits (a very negative logit's exp overflows to inf: its probability is 0)."""
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x.astype(np.float32)))


def max_pool3(prob: np.ndarray) -> np.ndarray:
    """3 x 3 max (stride 1, edges padded with -inf) of ``[K, H, W]``."""
    pad = np.pad(prob, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    h, w = prob.shape[1:]
    return np.max([pad[:, i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=0)


def task_boxes(maps: dict[str, np.ndarray], grid, task: tuple[str, ...], classes: tuple[str, ...], k: int,
               max_pool: bool) -> dict[str, np.ndarray]:
    """One task's maps (``[1, n, H, W]`` each) -> its ``k`` best peaks as boxes (float64; ``task_class`` its class
    within the task)."""
    prob = sigmoid(maps["heatmap"][0])  # K x H x W
    if max_pool:
        prob = prob * (max_pool3(prob) == prob)
    n_cls, h, w = prob.shape
    flat = prob.reshape(-1)
    k = min(k, flat.size)
    top = np.argpartition(-flat, k - 1)[:k] if k < flat.size else np.arange(flat.size)
    top = top[np.argsort(-flat[top], kind="stable")]
    cls, cell = top // (h * w), top % (h * w)
    code = np.concatenate([maps[name][0] for name, _ in CODE_MAPS]).reshape(10, -1)[:, cell].T.astype(np.float64)
    u, v = (cell % w) + code[:, 0], (cell // w) + code[:, 1]
    labels = np.array([classes.index(c) for c in task])
    return {"center": np.stack([u * grid.cell + grid.x_min, v * grid.cell + grid.y_min, code[:, 2]], -1),
            "size": np.exp(code[:, 3:6]), "yaw": np.arctan2(code[:, 6], code[:, 7]), "velocity": code[:, 8:10],
            "label": labels[cls], "score": flat[top].astype(np.float64), "task_class": cls}


# ----------------------------------------------------------------------------- rotated IoU
def corners(rect: np.ndarray) -> np.ndarray:
    """BEV rectangles ``[P, 5]`` (x, y, w, l, yaw) -> corners ``[P, 4, 2]``, counter-clockwise."""
    hl, hw = rect[:, 3] / 2, rect[:, 2] / 2
    local = np.stack([np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1),
                      np.stack([hl, -hw], -1)], 1)  # P x 4 x 2
    c, s = np.cos(rect[:, 4])[:, None], np.sin(rect[:, 4])[:, None]
    return np.stack([local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c], -1) \
        + rect[:, None, :2]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def clip(poly: np.ndarray, count: np.ndarray, a: np.ndarray, b: np.ndarray, cap: int) -> tuple[np.ndarray, np.ndarray]:
    """One Sutherland-Hodgman step: the part of each polygon ``[P, S, 2]`` (``count`` valid vertices) left of the
    line ``a -> b`` (``[P, 2]``) -> ``[P, cap, 2]`` and counts."""
    p, slots, _ = poly.shape
    i = np.arange(slots)[None]
    valid, nxt = i < count[:, None], np.where(i + 1 < count[:, None], i + 1, 0)
    e = np.take_along_axis(poly, nxt[..., None], 1)
    edge = (b - a)[:, None]
    ds, de = cross(edge, poly - a[:, None]), cross(edge, e - a[:, None])
    crossing = (ds >= 0) != (de >= 0)
    t = ds / np.where(crossing, ds - de, 1.0)
    cand = np.stack([poly + t[..., None] * (e - poly), e], 2).reshape(p, 2 * slots, 2)
    emit = np.stack([valid & crossing, valid & (de >= 0)], 2).reshape(p, 2 * slots)
    order = np.argsort(~emit, axis=1, kind="stable")[:, :cap]
    return np.take_along_axis(cand, order[..., None], 1), np.minimum(emit.sum(1), cap)


def rotated_iou(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """IoU ``[P]`` of rectangle pairs ``[P, 5]`` x ``[P, 5]``: a clipped by b's four edges (relative to a's centre)."""
    origin = ra[:, None, :2]
    poly, edges = corners(ra) - origin, corners(rb) - origin
    count = np.full(len(ra), 4)
    for k in range(4):
        poly, count = clip(poly, count, edges[:, k], edges[:, (k + 1) % 4], min(2 * poly.shape[1], 16))
    i = np.arange(poly.shape[1])[None]
    nxt = np.where(i + 1 < count[:, None], i + 1, 0)
    area = np.where(i < count[:, None], cross(poly, np.take_along_axis(poly, nxt[..., None], 1)), 0).sum(1) / 2
    inter = np.maximum(area, 0)
    union = ra[:, 2] * ra[:, 3] + rb[:, 2] * rb[:, 3] - inter
    return np.minimum(inter / np.maximum(union, 1e-12), 1.0)


# ----------------------------------------------------------------------------- NMS
def greedy_keep(suppress: np.ndarray) -> np.ndarray:
    """Greedy NMS on score-sorted boxes from ``suppress [N, N]`` (i would remove j; i < j used) -> keep ``[N]``."""
    keep = np.ones(len(suppress), bool)
    for i in np.flatnonzero(suppress.any(1)):
        if keep[i]:
            keep[i + 1:] &= ~suppress[i, i + 1:]
    return keep


def near_pairs(xy: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``i < j`` of points ``[N, 2]`` closer than ``reach[i] + reach[j]``: candidates from a sweep along x
    (within ``reach[i] + max(reach)``), then the exact distance."""
    if len(xy) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    by_x = np.argsort(xy[:, 0], kind="stable")
    x = xy[by_x, 0]
    lo = np.searchsorted(x, x - reach[by_x] - reach.max(), "left")
    hi = np.searchsorted(x, x + reach[by_x] + reach.max(), "right")
    counts = hi - lo
    a = np.repeat(np.arange(len(x)), counts)
    b = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(lo, counts)
    i, j = by_x[a], by_x[b]
    d = xy[i] - xy[j]
    keep = (i < j) & (np.einsum("pk,pk->p", d, d) < np.square(reach[i] + reach[j]))
    return i[keep], j[keep]


def rotated_nms(rect: np.ndarray, scores: np.ndarray, iou: float, max_keep: int) -> np.ndarray:
    """Indices (best first) kept by greedy rotated-IoU NMS (remove IoU > ``iou``); IoU only where the rectangles'
    circumscribed circles meet and their areas are close enough for it to exceed ``iou``."""
    order = np.argsort(-scores, kind="stable")
    r = rect[order]
    i, j = near_pairs(r[:, :2], np.hypot(r[:, 2], r[:, 3]) / 2)
    area = r[:, 2] * r[:, 3]
    could = np.minimum(area[i], area[j]) > iou * np.maximum(area[i], area[j])  # IoU <= min / max area
    i, j = i[could], j[could]
    suppress = np.zeros((len(r), len(r)), bool)
    suppress[i, j] = rotated_iou(r[i], r[j]) > iou
    return order[greedy_keep(suppress)][:max_keep]


def circle_nms(centres: np.ndarray, scores: np.ndarray, radius: float, max_keep: int) -> np.ndarray:
    """Indices (best first) kept by greedy circle NMS on BEV centres ``[N, 2]`` (remove distance <= radius)."""
    order = np.argsort(-scores, kind="stable")
    c = centres[order]
    d2 = np.square(c[:, None, 0] - c[None, :, 0]) + np.square(c[:, None, 1] - c[None, :, 1])
    return order[greedy_keep(np.triu(d2 <= radius * radius, 1))][:max_keep]


def task_nms(boxes: dict[str, np.ndarray], s: DecodeSettings, task: int) -> dict[str, np.ndarray]:
    """Threshold, then circle NMS (a task with a radius) or rotated NMS on Scale-NMS rectangles."""
    boxes = {k: v[boxes["score"] > s.score_threshold] for k, v in boxes.items()}
    if s.circle_radius[task] > 0:
        keep = circle_nms(boxes["center"][:, :2], boxes["score"], s.circle_radius[task], s.post_max_size)
    else:
        factor = np.asarray(s.nms_scale[task], np.float64)[boxes["task_class"]]
        rect = np.concatenate([boxes["center"][:, :2], boxes["size"][:, :2] * factor[:, None],
                               boxes["yaw"][:, None]], -1)
        keep = rotated_nms(rect, boxes["score"], s.nms_iou[task], s.post_max_size)
    return {k: v[keep] for k, v in boxes.items()}


def decode(maps: list[dict[str, np.ndarray]], grid, s: DecodeSettings) -> dict[str, np.ndarray]:
    """Per-task map dicts (batch 1) -> the frame's BEV-frame boxes, best first: ``center [M, 3]``, ``size [M, 3]``
    (w, l, h), ``yaw [M]``, ``velocity [M, 2]``, ``label [M]`` (class index), ``score [M]``."""
    kept = [task_nms(task_boxes(m, grid, t, s.classes, s.topk, s.max_pool), s, i)
            for i, (m, t) in enumerate(zip(maps, s.tasks))]
    merged = {k: np.concatenate([d[k] for d in kept]) for k in kept[0] if k != "task_class"}
    best = np.argsort(-merged["score"], kind="stable")[:s.max_boxes]
    return {k: v[best] for k, v in merged.items()}


# ----------------------------------------------------------------------------- the submission's records
def quaternions(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[M, 3, 3]`` -> unit quaternions ``[M, 4]`` (w, x, y, z), w >= 0 (Shepperd's method)."""
    d0, d1, d2 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    four = np.stack([1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2], -1)
    k = np.argmax(four, -1)
    s = 2.0 * np.sqrt(np.maximum(four[np.arange(len(r)), k], 1e-12))
    wx, wy, wz = r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]
    xy, xz, yz = r[:, 0, 1] + r[:, 1, 0], r[:, 0, 2] + r[:, 2, 0], r[:, 1, 2] + r[:, 2, 1]
    sols = np.stack([np.stack(c, -1) for c in ((s / 4, wx / s, wy / s, wz / s), (wx / s, s / 4, xy / s, xz / s),
                                                (wy / s, xy / s, s / 4, yz / s), (wz / s, xz / s, yz / s, s / 4))], 1)
    q = sols[np.arange(len(r)), k]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@dataclasses.dataclass(frozen=True)
class Attributes:
    """A detection's attribute from its class and speed (the manifest's ``runtime.attributes``)."""

    moving_speed: float
    standing: dict[str, str]
    moving: dict[str, str]

    def of(self, name: str, speed: float) -> str:
        return (self.moving if speed > self.moving_speed else self.standing)[name]


def submission_records(boxes: dict[str, np.ndarray], ego2global: np.ndarray, token: str, classes: tuple[str, ...],
                       attributes: Attributes) -> list[dict]:
    """BEV-frame boxes of one sample -> its nuScenes submission records (global frame)."""
    e2g = np.asarray(ego2global, np.float64)
    yaw, vel = boxes["yaw"].astype(np.float64), boxes["velocity"].astype(np.float64)
    c, s, o = np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)
    rot_z = np.stack([c, -s, o, s, c, o, o, o, o + 1], -1).reshape(-1, 3, 3)
    centre = boxes["center"].astype(np.float64) @ e2g[:3, :3].T + e2g[:3, 3]
    quat = quaternions(e2g[:3, :3] @ rot_z)
    gvel = (np.concatenate([vel, o[:, None]], -1) @ e2g[:3, :3].T)[:, :2]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    return [{"sample_token": token, "translation": centre[i].tolist(), "size": boxes["size"][i].tolist(),
             "rotation": quat[i].tolist(), "velocity": gvel[i].tolist(),
             "detection_name": classes[int(boxes["label"][i])], "detection_score": float(boxes["score"][i]),
             "attribute_name": attributes.of(classes[int(boxes["label"][i])], float(speed[i]))}
            for i in range(len(yaw))]
