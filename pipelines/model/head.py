"""The CenterPoint head, its training targets and its losses (docs/DESIGN.md section 3).

One head class serves both phases: ``in_ch`` is whatever feeds it (the BEV encoder's output in the full model).

Boxes are given in the BEV frame as a mapping of arrays (numpy or torch), the layout ``ingest.zarr`` stores:
``center [M, 3]`` (x, y, z, metres), ``size [M, 3]`` (w, l, h), ``yaw [M]`` (heading of the length axis about +z),
``velocity [M, 2]`` (vx, vy in m/s; NaN = unknown, masked out of the loss), ``label [M]`` (DETECTION_CLASSES index).

Per object the regression code (:data:`CODE_NAMES`) is: sub-cell centre offset (du, dv) in cells, z, log w,
log l, log h, sin yaw, cos yaw, vx, vy -- the head's ``reg (2), height (1), dim (3), rot (2), vel (2)`` maps, in
that order. Heatmaps are drawn on the :class:`~pipelines.core.geometry.BevGrid`: an object lands in the cell containing
its centre, ``u = (x - x_min) / cell`` (column), ``v = (y - y_min) / cell`` (row), offset = ``(u, v) - floor``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from pipelines.core.distributed import mean_denominator
from pipelines.core.geometry import BevGrid
from pipelines.core.precision import at_least_float32, full_precision
from pipelines.core.vocabulary import CLASS_INDEX, DETECTION_CLASSES, TASK_GROUPS
from pipelines.model.layers import conv_bn_relu

HEADS: tuple[tuple[str, int], ...] = (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))
CODE_NAMES: tuple[str, ...] = ("du", "dv", "z", "log_w", "log_l", "log_h", "sin", "cos", "vx", "vy")
CODE_SIZE = len(CODE_NAMES)
HEATMAP_BIAS = -2.19  # sigmoid(-2.19) ~ 0.1, CenterNet's prior


# ----------------------------------------------------------------------------- network
def _branch(in_ch: int, head_ch: int, out_ch: int) -> nn.Sequential:
    """3x3 conv-BN-ReLU then a 3x3 conv with bias to ``out_ch`` (CenterPoint's separate head, 2 convs)."""
    return nn.Sequential(conv_bn_relu(in_ch, head_ch), nn.Conv2d(head_ch, out_ch, 3, padding=1, bias=True))


class TaskHead(nn.Module):
    """One task group's maps: heatmap (one channel per class of the group) + the regression heads."""

    def __init__(self, in_ch: int, num_classes: int, head_ch: int = 64, heatmap_bias: float = HEATMAP_BIAS):
        super().__init__()
        outs = (("heatmap", num_classes),) + HEADS
        self.branches = nn.ModuleDict({name: _branch(in_ch, head_ch, n) for name, n in outs})
        nn.init.constant_(self.branches["heatmap"][-1].bias, heatmap_bias)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """``B x in_ch x H x W`` -> {heatmap ``B x K x H x W`` logits, reg/height/dim/rot/vel ``B x n x H x W``}."""
        return {name: branch(x) for name, branch in self.branches.items()}


class CenterPointHead(nn.Module):
    """Shared 3x3 conv then one :class:`TaskHead` per task group."""

    def __init__(self, in_ch: int, tasks: Sequence[Sequence[str]] = TASK_GROUPS, share_ch: int = 64,
                 head_ch: int = 64, heatmap_bias: float = HEATMAP_BIAS):
        super().__init__()
        self.tasks = tuple(tuple(t) for t in tasks)
        self.shared = conv_bn_relu(in_ch, share_ch)
        self.task_heads = nn.ModuleList(TaskHead(share_ch, len(t), head_ch, heatmap_bias) for t in self.tasks)

    def forward(self, bev: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        """``B x in_ch x H x W`` -> per task {heatmap ``B x K_t x H x W``, reg ``B x 2``, height ``B x 1``,
        dim ``B x 3``, rot ``B x 2``, vel ``B x 2`` (each ``x H x W``)}."""
        x = self.shared(bev)  # B x share_ch x H x W
        return [head(x) for head in self.task_heads]


# ----------------------------------------------------------------------------- targets
def gaussian_radius(length: torch.Tensor, width: torch.Tensor, min_overlap: float = 0.1) -> torch.Tensor:
    """CenterNet's gaussian radius (cells) ``[N]`` for box footprints ``[N]`` x ``[N]`` (cells).

    The smallest of the three corner-displacement radii (both corners inside, both outside, one of each) that
    keep IoU >= ``min_overlap``, as used by CornerNet / CenterNet / CenterPoint (symmetric in length, width).
    """
    s, p = length + width, length * width
    r1 = (s + torch.sqrt(s ** 2 - 4 * p * (1 - min_overlap) / (1 + min_overlap))) / 2
    r2 = (2 * s + torch.sqrt(4 * s ** 2 - 16 * (1 - min_overlap) * p)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * s, (min_overlap - 1) * p
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def draw_gaussians(shape: tuple[int, int, int, int], sample: torch.Tensor, cls: torch.Tensor, row: torch.Tensor,
                   col: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Max-combine CenterNet gaussians of all objects at once -> heatmap ``B x K x H x W`` (float32).

    Object ``n`` (``[N]`` integer tensors) draws ``exp(-(dx^2 + dy^2) / (2 sigma^2))``, ``sigma = (2 r + 1) / 6``,
    over the ``(2 r + 1)^2`` window centred on its cell (row, col) of map (sample, cls); values below float32 eps
    are dropped, as in CenterNet. One scatter-max over a shared ``(2 R + 1)^2`` stencil (``R`` = largest radius).
    """
    b, k, h, w = shape
    heat = torch.zeros(b * k * h * w, dtype=torch.float32, device=row.device)
    if row.numel() == 0:
        return heat.view(b, k, h, w)
    r_max = int(radius.max())
    d = torch.arange(-r_max, r_max + 1, device=row.device)
    dy, dx = (t.reshape(-1) for t in torch.meshgrid(d, d, indexing="ij"))  # S each
    sigma = (2 * radius.float() + 1) / 6  # N
    g = torch.exp(-(dx ** 2 + dy ** 2).float()[None] / (2 * sigma[:, None] ** 2))  # N x S
    rr, cc = row[:, None] + dy[None], col[:, None] + dx[None]  # N x S
    ok = (dx.abs()[None] <= radius[:, None]) & (dy.abs()[None] <= radius[:, None]) & \
        (g >= torch.finfo(torch.float32).eps) & (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    index = ((sample[:, None] * k + cls[:, None]) * h + rr) * w + cc  # N x S
    heat.scatter_reduce_(0, index[ok], g[ok], reduce="amax")
    return heat.view(b, k, h, w)


def _field(box: Mapping, key: str, width: int | None, device: torch.device | str | None) -> torch.Tensor:
    """One field of one sample's boxes as float64 ``[M]`` or ``[M, width]``."""
    value = box[key] if isinstance(box[key], torch.Tensor) else torch.as_tensor(np.asarray(box[key]))
    return value.to(device=device, dtype=torch.float64).reshape((-1,) if width is None else (-1, width))


def concat_boxes(boxes: Sequence[Mapping], device: torch.device | str | None) -> dict[str, torch.Tensor]:
    """Per-sample box mappings -> one flat set of float64 tensors ``[N, ...]`` plus ``sample [N]`` (long)."""
    widths = {"center": 3, "size": 3, "yaw": None, "velocity": 2, "label": None}
    empty = {k: torch.zeros((0,) if w is None else (0, w), dtype=torch.float64, device=device)
             for k, w in widths.items()}
    out = {k: torch.cat([empty[k]] + [_field(b, k, w, device) for b in boxes]) for k, w in widths.items()}
    out["label"] = out["label"].long()
    counts = torch.tensor([len(_field(b, "yaw", None, device)) for b in boxes], dtype=torch.long, device=device)
    out["sample"] = torch.repeat_interleave(torch.arange(len(boxes), device=device), counts)
    return out


def encode_boxes(flat: Mapping[str, torch.Tensor], grid: BevGrid) -> dict[str, torch.Tensor]:
    """Flat boxes -> cell (row, col ``[N]``), inside-grid mask ``[N]``, code ``[N, 10]``, velocity-known ``[N]``."""
    u = (flat["center"][:, 0] - grid.x_min) / grid.cell
    v = (flat["center"][:, 1] - grid.y_min) / grid.cell
    col, row = torch.floor(u), torch.floor(v)
    inside = (col >= 0) & (col < grid.nx) & (row >= 0) & (row < grid.ny)
    vel_ok = torch.isfinite(flat["velocity"]).all(-1)
    yaw = flat["yaw"]
    code = torch.cat([torch.stack([u - col, v - row, flat["center"][:, 2]], -1),
                      torch.log(flat["size"].clamp_min(1e-6)),
                      torch.stack([torch.sin(yaw), torch.cos(yaw)], -1),
                      torch.where(vel_ok[:, None], flat["velocity"], 0.0)], -1)  # N x 10
    return {"row": row.long(), "col": col.long(), "inside": inside, "code": code, "vel_ok": vel_ok}


def _rank_in_sample(sample: torch.Tensor) -> torch.Tensor:
    """Position of each element among those of the same sample ``[N]`` (``sample`` non-decreasing)."""
    first = torch.searchsorted(sample, sample, right=False)
    return torch.arange(len(sample), device=sample.device) - first


def build_targets(boxes: Sequence[Mapping], grid: BevGrid, tasks: Sequence[Sequence[str]] = TASK_GROUPS,
                  gaussian_overlap: float = 0.1, min_radius: int = 2, max_objs: int = 500,
                  device: torch.device | str | None = None) -> list[dict[str, torch.Tensor]]:
    """CenterPoint targets for a batch of ``B`` samples' BEV-frame boxes (see module docstring).

    Returns per task: ``heatmap B x K x H x W`` (1.0 at each object's cell, gaussians around), ``ind B x O``
    (flat cell index ``row * W + col``), ``mask B x O`` (slot used), ``target B x O x 10`` (code) and
    ``weight B x O x 10`` (mask, with the velocity channels zeroed where the velocity is NaN); ``O = max_objs``.
    Objects outside the grid, with w or l <= 0, or beyond ``max_objs`` per sample and task are left out.
    The gaussian radius is :func:`gaussian_radius` of the (l, w) footprint in cells, floored, at least
    ``min_radius``.
    """
    flat = concat_boxes(boxes, device)
    enc = encode_boxes(flat, grid)
    radius = gaussian_radius(flat["size"][:, 1] / grid.cell, flat["size"][:, 0] / grid.cell, gaussian_overlap)
    radius = torch.floor(radius).long().clamp_min(min_radius)
    usable = enc["inside"] & (flat["size"][:, 0] > 0) & (flat["size"][:, 1] > 0)
    return [_task_targets(flat, enc, radius, usable, task=task, batch=len(boxes), grid=grid,
                          max_objs=max_objs) for task in tasks]


def _task_objects(flat: Mapping[str, torch.Tensor], usable: torch.Tensor, task: Sequence[str],
                  max_objs: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Objects of one task: flat indices ``[n]``, class within the task ``[n]``, slot within the sample ``[n]``."""
    dev, label = flat["label"].device, flat["label"]
    lookup = torch.full((len(DETECTION_CLASSES),), -1, dtype=torch.long, device=dev)
    lookup[[CLASS_INDEX[c] for c in task]] = torch.arange(len(task), device=dev)
    known = (label >= 0) & (label < len(DETECTION_CLASSES))
    cls = torch.where(known, lookup[label.clamp(0, len(DETECTION_CLASSES) - 1)], -1)
    sel = torch.nonzero(usable & (cls >= 0)).squeeze(1)
    slot = _rank_in_sample(flat["sample"][sel])
    sel, slot = sel[slot < max_objs], slot[slot < max_objs]
    return sel, cls[sel], slot


def _task_targets(flat: Mapping[str, torch.Tensor], enc: Mapping[str, torch.Tensor], radius: torch.Tensor,
                  usable: torch.Tensor, *, task: Sequence[str], batch: int, grid: BevGrid,
                  max_objs: int) -> dict[str, torch.Tensor]:
    """Targets of one task group from the encoded flat boxes (see :func:`build_targets`)."""
    sel, cls, slot = _task_objects(flat, usable, task, max_objs)
    b, row, col = flat["sample"][sel], enc["row"][sel], enc["col"][sel]
    h, w = grid.shape
    dev = row.device
    out = {"heatmap": draw_gaussians((batch, len(task), h, w), b, cls, row, col, radius[sel]),  # B x K x H x W
           "ind": torch.zeros(batch, max_objs, dtype=torch.long, device=dev),
           "mask": torch.zeros(batch, max_objs, dtype=torch.bool, device=dev),
           "target": torch.zeros(batch, max_objs, CODE_SIZE, device=dev),
           "weight": torch.zeros(batch, max_objs, CODE_SIZE, device=dev)}
    out["ind"][b, slot] = row * w + col
    out["mask"][b, slot] = True
    out["target"][b, slot] = enc["code"][sel].to(out["target"].dtype)
    out["weight"][b, slot] = torch.cat([torch.ones(len(sel), 8, device=dev),
                                        enc["vel_ok"][sel, None].to(out["weight"].dtype).expand(-1, 2)], 1)
    return out


# ----------------------------------------------------------------------------- losses
def clip_sigmoid(logits: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """Sigmoid clamped to ``[eps, 1 - eps]`` (CenterPoint), any shape."""
    return torch.sigmoid(logits).clamp(eps, 1 - eps)


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0,
                        gamma: float = 4.0) -> torch.Tensor:
    """CenterNet focal loss on ``B x K x H x W`` heatmap logits vs gaussian targets, / max(#(target == 1), 1).

    Under several ranks the count is the whole batch's (:func:`pipelines.core.distributed.mean_denominator`).
    """
    p = clip_sigmoid(at_least_float32(logits))
    pos = target.eq(1).float()
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    neg_loss = -torch.log(1 - p) * p ** alpha * (1 - target) ** gamma
    return (pos_loss + neg_loss).sum() / mean_denominator(pos.sum(), minimum=1.0)


def gather_code(pred: Mapping[str, torch.Tensor], ind: torch.Tensor) -> torch.Tensor:
    """Regression maps of one task at flat cells ``ind B x O`` -> ``B x O x 10`` in :data:`CODE_NAMES` order."""
    maps = torch.cat([pred[name] for name, _ in HEADS], dim=1)  # B x 10 x H x W
    flat = maps.flatten(2)  # B x 10 x HW
    return torch.gather(flat, 2, ind[:, None, :].expand(-1, flat.shape[1], -1)).transpose(1, 2)


def code_weights(vel_weight: float = 1.0) -> tuple[float, ...]:
    """Per-channel L1 weights: 1 for offset, z, dims and rotation; ``vel_weight`` for vx, vy."""
    return (1.0,) * 8 + (vel_weight, vel_weight)


@full_precision
def centerpoint_loss(preds: Sequence[Mapping[str, torch.Tensor]], targets: Sequence[Mapping[str, torch.Tensor]],
                     vel_weight: float = 1.0, reg_weight: float = 0.25) -> dict[str, torch.Tensor]:
    """Heatmap focal loss + ``reg_weight`` x L1 (per-channel :func:`code_weights`, / number of objects).

    ``vel_weight``: 0.2 for the single-frame phase 1, 1.0 for phase 2 (history gives velocity).
    Returns ``total`` (sum over tasks of heatmap + reg_weight * bbox), the sums ``heatmap`` and ``bbox``
    (unweighted L1), and per task ``task{i}.heatmap`` / ``task{i}.bbox``.
    """
    out: dict[str, torch.Tensor] = {}
    for i, (pred, tgt) in enumerate(zip(preds, targets)):
        out[f"task{i}.heatmap"] = gaussian_focal_loss(pred["heatmap"], tgt["heatmap"])
        cw = torch.tensor(code_weights(vel_weight), device=tgt["weight"].device)
        l1 = (at_least_float32(gather_code(pred, tgt["ind"])) - tgt["target"]).abs() * tgt["weight"] * cw
        out[f"task{i}.bbox"] = l1.sum() / mean_denominator(tgt["mask"].sum(), eps=1e-4)
    out["heatmap"] = sum(out[f"task{i}.heatmap"] for i in range(len(preds)))
    out["bbox"] = sum(out[f"task{i}.bbox"] for i in range(len(preds)))
    out["total"] = out["heatmap"] + reg_weight * out["bbox"]
    return out
