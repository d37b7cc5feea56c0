"""CenterPoint maps -> BEV boxes -> NMS -> global-frame detections (docs/DESIGN.md section 3, "Decoding").

The settings are the ``[decode]`` section (:class:`pipelines.core.config.DecodeConfig`), whose defaults are the
reference's (SOLOFusion's R50 ``test_cfg``). Per task group: sigmoid heatmap, the ``topk`` (500) best (class, cell)
scores (no 3x3 max-pool peak filter unless ``max_pool``), score > 0.1, then NMS and at most ``post_max_size`` (83)
boxes; the tasks' boxes are merged and the ``max_boxes`` (500) best kept. NMS per task: rotated BEV-IoU NMS
(remove IoU > ``nms_iou``: 0.2, and 0.5 for pedestrian / traffic cone) on rectangles whose w and l are scaled by the
class's Scale-NMS factor (``nms_scale``: car 1.0; truck, construction vehicle 0.7; bus 0.4, trailer 0.55; bicycle,
motorcycle 1.0; pedestrian 4.5, traffic cone 9.0), or, where ``circle_radius`` > 0 (barrier: 1 m), circle NMS on
the centres. A box's centre is ``(col + du, row + dv)`` cells -> metres by the
:class:`~pipelines.core.geometry.BevGrid` map (``x = u * cell + x_min``), ``z`` = height, size = ``exp(dim)``
(w, l, h), yaw = ``atan2(sin, cos)``.

Boxes here are mappings of tensors ``center [N, 3]``, ``size [N, 3]`` (w, l, h), ``yaw [N]``, ``velocity [N, 2]``,
``label [N]`` (DETECTION_CLASSES index), ``score [N]``; for NMS, BEV rectangles ``[N, 5]`` = (x, y, w, l, yaw).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from pipelines.core.config import DecodeConfig
from pipelines.core.geometry import BevGrid, apply_transform, matrix_to_quat, rot_z
from pipelines.core.precision import full_precision
from pipelines.core.vocabulary import (
    CLASS_INDEX,
    DEFAULT_ATTRIBUTE,
    DETECTION_CLASSES,
    MOVING_ATTRIBUTE,
    MOVING_SPEED,
    TASK_GROUPS,
)
from pipelines.model.head import gather_code


# ----------------------------------------------------------------------------- rotated IoU
def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """z of the 2D cross product, ``[..., 2] x [..., 2] -> [...]``."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def bev_rectangles(rect: torch.Tensor) -> torch.Tensor:
    """BEV rectangles ``[..., 5]`` (x, y, w, l, yaw) -> corners ``[..., 4, 2]``, counter-clockwise."""
    half_l, half_w = rect[..., 3:4] / 2, rect[..., 2:3] / 2
    local = torch.stack([torch.cat([half_l, half_w], -1), torch.cat([-half_l, half_w], -1),
                         torch.cat([-half_l, -half_w], -1), torch.cat([half_l, -half_w], -1)], -2)  # ... x 4 x 2
    c, s = torch.cos(rect[..., 4])[..., None], torch.sin(rect[..., 4])[..., None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return torch.stack([x, y], -1) + rect[..., None, :2]


def _next_index(count: torch.Tensor, slots: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For padded polygons with ``count [P]`` vertices: slot-valid mask and cyclic next index, ``P x slots``."""
    i = torch.arange(slots, device=count.device)[None]
    return i < count[:, None], torch.where(i + 1 < count[:, None], i + 1, 0)


def clip_polygons(poly: torch.Tensor, count: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                  cap: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One Sutherland-Hodgman step: keep the part of each polygon left of the directed line ``a -> b``.

    ``poly P x S x 2`` (first ``count [P]`` slots valid, in order), ``a, b P x 2`` -> ``P x cap x 2`` and counts.
    Every edge s -> e emits the crossing point (when s and e are on different sides) and then e (when inside);
    emitted points are compacted to the front, order kept.
    """
    p, slots, _ = poly.shape
    valid, nxt = _next_index(count, slots)
    e = torch.gather(poly, 1, nxt[..., None].expand(-1, -1, 2))  # P x S x 2
    edge = (b - a)[:, None]
    ds, de = _cross(edge, poly - a[:, None]), _cross(edge, e - a[:, None])  # P x S
    s_in, e_in = ds >= 0, de >= 0
    crossing = s_in != e_in
    t = ds / torch.where(crossing, ds - de, torch.ones_like(ds))
    cut = poly + t[..., None] * (e - poly)
    cand = torch.stack([cut, e], 2).reshape(p, 2 * slots, 2)
    emit = torch.stack([valid & crossing, valid & e_in], 2).reshape(p, 2 * slots)
    order = torch.argsort((~emit).to(torch.int8), dim=1, stable=True)[:, :cap]
    return torch.gather(cand, 1, order[..., None].expand(-1, -1, 2)), emit.sum(1).clamp_max(cap)


def polygon_area(poly: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """Shoelace area ``[P]`` of padded polygons ``P x S x 2`` with ``count [P]`` vertices (CCW positive)."""
    valid, nxt = _next_index(count, poly.shape[1])
    e = torch.gather(poly, 1, nxt[..., None].expand(-1, -1, 2))
    return torch.where(valid, _cross(poly, e), torch.zeros_like(poly[..., 0])).sum(1) / 2


def rotated_iou_pairs(rect_a: torch.Tensor, rect_b: torch.Tensor) -> torch.Tensor:
    """IoU ``[P]`` of BEV rectangle pairs ``[P, 5]`` x ``[P, 5]`` (x, y, w, l, yaw): clip a by b's four edges."""
    origin = rect_a[:, None, :2]  # work relative to a's centre for precision
    poly, clip = bev_rectangles(rect_a) - origin, bev_rectangles(rect_b) - origin  # P x 4 x 2
    count = torch.full((len(rect_a),), 4, dtype=torch.long, device=rect_a.device)
    for k in range(4):
        poly, count = clip_polygons(poly, count, clip[:, k], clip[:, (k + 1) % 4], min(2 * poly.shape[1], 16))
    inter = polygon_area(poly, count).clamp_min(0)
    union = rect_a[:, 2] * rect_a[:, 3] + rect_b[:, 2] * rect_b[:, 3] - inter
    return (inter / union.clamp_min(1e-12)).clamp_max(1.0)


def _circles_overlap(rect_a: torch.Tensor, rect_b: torch.Tensor) -> torch.Tensor:
    """``N x M`` mask of pairs whose circumscribed circles intersect (the only pairs with IoU > 0)."""
    dist = torch.cdist(rect_a[:, :2], rect_b[:, :2])
    diag_a, diag_b = torch.hypot(rect_a[:, 2], rect_a[:, 3]), torch.hypot(rect_b[:, 2], rect_b[:, 3])
    return dist < (diag_a[:, None] + diag_b[None]) / 2


# ----------------------------------------------------------------------------- NMS
def greedy_keep(suppress: torch.Tensor) -> torch.Tensor:
    """Greedy NMS on score-sorted boxes: ``suppress N x N`` (i would remove j, i < j used) -> keep mask ``[N]``.

    Solves ``keep[j] = not any(keep[i] and suppress[i, j] for i < j)`` by fixed-point iteration over whole
    vectors; after ``t`` sweeps the first ``t`` entries are final, so it ends after at most ``N + 1`` sweeps
    (in practice a few: the length of the longest suppression chain).
    """
    suppress = torch.triu(suppress, diagonal=1)
    keep = torch.ones(len(suppress), dtype=torch.bool, device=suppress.device)
    while True:
        new = ~(suppress & keep[:, None]).any(0)
        if torch.equal(new, keep):
            return keep
        keep = new


def rotated_nms(rect: torch.Tensor, scores: torch.Tensor, iou_threshold: float = 0.2,
                max_keep: int = 83) -> torch.Tensor:
    """Indices (best first) of the boxes ``[N, 5]`` kept by greedy rotated-IoU NMS (remove IoU > threshold)."""
    order = torch.argsort(scores, descending=True, stable=True)
    r = rect[order]
    i, j = torch.nonzero(torch.triu(_circles_overlap(r, r), diagonal=1), as_tuple=True)
    suppress = torch.zeros(len(r), len(r), dtype=torch.bool, device=r.device)
    suppress[i, j] = rotated_iou_pairs(r[i], r[j]) > iou_threshold
    return order[greedy_keep(suppress)][:max_keep]


def circle_nms(centres: torch.Tensor, scores: torch.Tensor, radius: float = 1.0, max_keep: int = 83) -> torch.Tensor:
    """Indices (best first) kept by greedy circle NMS on BEV centres ``[N, 2]`` (remove distance <= radius)."""
    order = torch.argsort(scores, descending=True, stable=True)
    c = centres[order]
    return order[greedy_keep(torch.cdist(c, c) <= radius)][:max_keep]


# ----------------------------------------------------------------------------- decoding
def topk_peaks(heatmap: torch.Tensor, k: int, *, max_pool: bool = False) -> tuple[torch.Tensor, torch.Tensor,
                                                                                    torch.Tensor]:
    """Heatmap logits ``B x K x H x W`` -> the ``k`` best (class, cell) scores, classes and flat cells ``B x k``;
    with ``max_pool`` only 3x3 local maxima count (CenterPoint's peak filter; the reference decodes without it)."""
    prob = torch.sigmoid(heatmap.float())
    if max_pool:
        prob = prob * (F.max_pool2d(prob, 3, stride=1, padding=1) == prob)
    _, classes, h, w = prob.shape
    score, flat = prob.flatten(1).topk(min(k, classes * h * w), dim=1)
    return score, flat // (h * w), flat % (h * w)


def decode_task(pred: Mapping[str, torch.Tensor], grid: BevGrid, task: Sequence[str], k: int = 500, *,
                max_pool: bool = False) -> dict[str, torch.Tensor]:
    """One task's maps -> its ``k`` best peaks as boxes, each field ``B x k (x n)``, float64 (label: long;
    ``task_class``: the class's index within the task)."""
    if tuple(pred["heatmap"].shape[-2:]) != grid.shape:
        raise ValueError(f"decode: heatmap is {tuple(pred['heatmap'].shape[-2:])}, the BEV grid is {grid.shape}")
    score, cls, ind = topk_peaks(pred["heatmap"], k, max_pool=max_pool)
    code = gather_code(pred, ind).double()  # B x k x 10
    w = pred["heatmap"].shape[-1]
    u, v = (ind % w).double() + code[..., 0], (ind // w).double() + code[..., 1]
    center = torch.stack([u * grid.cell + grid.x_min, v * grid.cell + grid.y_min, code[..., 2]], -1)
    labels = torch.tensor([CLASS_INDEX[c] for c in task], device=cls.device)
    return {"center": center, "size": torch.exp(code[..., 3:6]), "yaw": torch.atan2(code[..., 6], code[..., 7]),
            "velocity": code[..., 8:10], "label": labels[cls], "score": score.double(), "task_class": cls}


def _select(boxes: Mapping[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
    """Rows ``index`` of every field."""
    return {key: value[index] for key, value in boxes.items()}


def nms_rectangles(boxes: Mapping[str, torch.Tensor], scale: Sequence[float]) -> torch.Tensor:
    """BEV rectangles ``[N, 5]`` for rotated NMS, w and l multiplied by the class's Scale-NMS factor ``scale``
    (indexed by ``task_class``)."""
    factor = torch.tensor(scale, dtype=boxes["size"].dtype, device=boxes["size"].device)[boxes["task_class"]]
    return torch.cat([boxes["center"][:, :2], boxes["size"][:, :2] * factor[:, None], boxes["yaw"][:, None]], -1)


def _nms_boxes(boxes: Mapping[str, torch.Tensor], cfg: DecodeConfig, task: int) -> dict[str, torch.Tensor]:
    """One sample's, one task's boxes ``[k, ...]``: threshold, then rotated NMS (Scale-NMS rectangles) or, for a
    task with a circle radius, circle NMS."""
    boxes = _select(boxes, torch.nonzero(boxes["score"] > cfg.score_threshold).squeeze(1))
    radius = cfg.circle_radius[task]
    if radius > 0:
        keep = circle_nms(boxes["center"][:, :2], boxes["score"], radius, cfg.post_max_size)
    else:
        keep = rotated_nms(nms_rectangles(boxes, cfg.nms_scale[task]), boxes["score"], cfg.nms_iou[task],
                           cfg.post_max_size)
    return _select(boxes, keep)


@full_precision  # decoded boxes in float32 even when the head ran under bf16 autocast
def decode(preds: Sequence[Mapping[str, torch.Tensor]], grid: BevGrid, cfg: DecodeConfig = DecodeConfig(), *,
           tasks: Sequence[Sequence[str]] = TASK_GROUPS) -> list[dict[str, torch.Tensor]]:
    """Head outputs (per task dicts of ``B x n x H x W`` maps) -> per sample BEV-frame boxes, best first.

    Each sample's dict has ``center [N, 3]``, ``size [N, 3]``, ``yaw [N]``, ``velocity [N, 2]``, ``label [N]``,
    ``score [N]`` with ``N <= cfg.max_boxes``; NMS runs per sample and task (see module docstring).
    """
    if len(preds) != len(tasks):
        raise ValueError(f"decode: {len(preds)} task outputs, {len(tasks)} tasks")
    per_task = [decode_task(p, grid, t, cfg.topk, max_pool=cfg.max_pool) for p, t in zip(preds, tasks)]
    out = []
    for b in range(len(per_task[0]["score"])):
        kept = [_nms_boxes({k: v[b] for k, v in d.items()}, cfg, i) for i, d in enumerate(per_task)]
        merged = {key: torch.cat([d[key] for d in kept]) for key in kept[0] if key != "task_class"}
        best = torch.argsort(merged["score"], descending=True, stable=True)[:cfg.max_boxes]
        out.append(_select(merged, best))
    return out


# ----------------------------------------------------------------------------- global frame
def _numpy(x: np.ndarray | torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def attribute_names(labels: np.ndarray, speed: np.ndarray) -> list[str]:
    """Attribute per detection from its class ``[N]`` and speed ``[N]`` (m/s): moving above 0.2 m/s."""
    names = [DETECTION_CLASSES[int(c)] for c in labels]
    return [MOVING_ATTRIBUTE[n] if s > MOVING_SPEED else DEFAULT_ATTRIBUTE[n] for n, s in zip(names, speed)]


def global_boxes(boxes: Mapping[str, np.ndarray | torch.Tensor],
                 lidar_ego2global: np.ndarray) -> dict[str, np.ndarray]:
    """BEV-frame boxes -> global: ``translation [N, 3]``, ``size [N, 3]``, ``rotation [N, 4]`` (w, x, y, z),
    ``velocity [N, 2]`` (global xy, rotated only), ``score [N]``, ``label [N]``, ``speed [N]`` (BEV-frame)."""
    e2g = np.asarray(lidar_ego2global, dtype=np.float64)
    yaw, vel = _numpy(boxes["yaw"]).astype(np.float64), _numpy(boxes["velocity"]).astype(np.float64)
    vel3 = np.concatenate([vel, np.zeros((len(vel), 1))], -1)
    return {"translation": apply_transform(e2g, _numpy(boxes["center"])),
            "size": _numpy(boxes["size"]).astype(np.float64),
            "rotation": matrix_to_quat(e2g[:3, :3] @ rot_z(yaw)).reshape(-1, 4),
            "velocity": (vel3 @ e2g[:3, :3].T)[:, :2], "score": _numpy(boxes["score"]).astype(np.float64),
            "label": _numpy(boxes["label"]).astype(np.int64), "speed": np.hypot(vel[:, 0], vel[:, 1])}


