"""The image-space heading target (``[train_encoder] image_heading_weight``; README "Heading", issue 20 item 6).

The image context tells a car's front from its back (a linear probe reads it two times in three), but what
reaches the head after the splat does not (README "Heading": the cue sits in a few pixels of a car's end, a small
part of each BEV cell's sum). This auxiliary loss trains the context to say it at every pixel of the object: a
1x1 conv reads (sin, cos) of the object's yaw relative to the camera's ray to it (0: its back shows, pi: its
front; :func:`pipelines.evaluation.heading.relative_yaw`) from the context, supervised at each stride-16 cell whose
centre falls in a box's projected outline (the box clipped at the camera's near plane; the nearest box, by
centre distance, where outlines overlap). A linear readout of every
pixel of the object survives a sum over them, so the cue can reach the BEV map. It pairs with ``[model]
heading_frame = "ray"``, whose head regresses the same relative yaw.

An image flip (``ida`` with a negative determinant) mirrors what the camera shows, and a BEV flip (``cam2bev``
with one) mirrors the frame the boxes are given in; either changes the sign of the relative yaw's sine, so the
target is what the image shows, a function of the pixels alone. The outline is the box clipped at the near plane
(:func:`pipelines.core.geometry.clip_to_near`, the renderer's), through the true inverse of ``cam2bev`` (the BEV
augmentation scales it). Barriers and traffic cones
have no front and are left out.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from pipelines.core.distributed import mean_denominator
from pipelines.core.geometry import box_corners, clip_to_near
from pipelines.core.precision import at_least_float32, full_precision
from pipelines.core.vocabulary import CLASS_INDEX
from pipelines.model.head import concat_boxes
from pipelines.model.splat import feature_pixels

NO_FRONT = (CLASS_INDEX["barrier"], CLASS_INDEX["traffic_cone"])
MIN_DEPTH = 0.1  # metres: a box is clipped at this plane ahead of the camera (what lies nearer is not seen)


class ImageHeading(nn.Module):
    """A 1x1 conv: context ``B x N x C x h x w`` -> (sin, cos) of the yaw relative to the ray ``B x N x 2 x h x w``."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, 2, 1)

    def forward(self, context: Tensor) -> Tensor:
        return self.conv(context.flatten(0, 1)).unflatten(0, tuple(context.shape[:2]))


def box_outlines(center: np.ndarray, size_wlh: np.ndarray, yaw: np.ndarray, cam2bev: np.ndarray,
                 proj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes ``[M, 3], [M, 3], [M]`` (BEV) seen by their sample's cameras (``cam2bev M x N x 4 x 4``, ``proj = ida @
    K`` ``M x N x 3 x 3``) -> outline (u0, v0, u1, v1) ``M x N x 4`` in network pixels of the part at least
    ``MIN_DEPTH`` ahead (empty, +inf / -inf, where none is), and the camera's distance to the centre ``M x N``."""
    bev2cam = np.linalg.inv(cam2bev)  # the BEV augmentation scales: not a rigid transform
    corners = box_corners(center, size_wlh, yaw)  # M x 8 x 3
    cam = np.einsum("mnij,mkj->mnki", bev2cam[..., :3, :3], corners) + bev2cam[:, :, None, :3, 3]  # M x N x 8 x 3
    points, ok = clip_to_near(cam, MIN_DEPTH)  # M x N x 20 x 3, M x N x 20
    uvw = np.einsum("mnij,mnkj->mnki", proj, points)
    uv = uvw[..., :2] / np.maximum(uvw[..., 2:], MIN_DEPTH)
    lo, hi = np.where(ok[..., None], uv, np.inf).min(2), np.where(ok[..., None], uv, -np.inf).max(2)
    return np.concatenate([lo, hi], -1), np.linalg.norm(cam.mean(2), axis=-1)


def covered_cells(outline: Tensor, feat_hw: tuple[int, int], stride: int) -> Tensor:
    """Which stride cells' centres (:func:`pipelines.model.splat.feature_pixels`) each outline ``M x N x 4`` holds:
    ``M x N x h x w``."""
    h, w = feat_hw
    uv = feature_pixels((h * stride, w * stride), feat_hw, outline.device).to(outline.dtype).reshape(h, w, 2)
    u, v = uv[0, :, 0], uv[:, 0, 1]
    in_u = (u >= outline[..., 0, None]) & (u <= outline[..., 2, None])  # M x N x w
    in_v = (v >= outline[..., 1, None]) & (v <= outline[..., 3, None])  # M x N x h
    return in_v[..., :, None] & in_u[..., None, :]


def ray_relative_yaw(yaw: np.ndarray, center: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """Yaw ``[M]`` of boxes at ``center [M, 3]`` relative to the ray from each camera ``origins M x N x 2``
    (``M x N``, radians)."""
    d = center[:, None, :2] - origins
    return yaw[:, None] - np.arctan2(d[..., 1], d[..., 0])


def mirrored(ida: np.ndarray, cam2bev: np.ndarray) -> np.ndarray:
    """-1 where a camera's image is a mirror image of what its BEV frame says (an image flip, ``ida [..., 3, 3]``,
    or a BEV flip, ``cam2bev [..., 4, 4]``, but not both), else 1: ``[...]``."""
    return np.where(np.linalg.det(ida[..., :2, :2]) * np.linalg.det(cam2bev[..., :3, :3]) < 0, -1.0, 1.0)


def image_heading_targets(boxes: Sequence[Mapping], cam2bev: Tensor, intrinsics: Tensor, ida: Tensor, *,
                          feat_hw: tuple[int, int], stride: int) -> tuple[Tensor, Tensor]:
    """Per stride cell, (sin, cos) of the relative yaw of the nearest box whose outline holds its centre.

    boxes: ``B`` per-sample BEV-frame mappings; cam2bev ``B x N x 4 x 4``, intrinsics and ida ``B x N x 3 x 3``.
    The boxes' geometry is computed on the host (``M x N`` outlines), the cells on ``cam2bev``'s device.
    Returns target ``B x N x 2 x h x w`` (float32) and mask ``B x N x h x w`` (a box there).
    """
    host = lambda t: t.detach().double().cpu().numpy()  # noqa: E731
    flat = {k: v.numpy() for k, v in concat_boxes(boxes, "cpu").items()}
    flat = {k: v[~np.isin(flat["label"], NO_FRONT)] for k, v in flat.items()}
    c2b, ia = host(cam2bev), host(ida)
    outline, dist = box_outlines(flat["center"], flat["size"], flat["yaw"], c2b[flat["sample"]],
                                 (ia @ host(intrinsics))[flat["sample"]])
    rel = ray_relative_yaw(flat["yaw"], flat["center"], c2b[flat["sample"], :, :2, 3])  # M x N
    code = np.stack([np.sin(rel) * mirrored(ia, c2b)[flat["sample"]], np.cos(rel)], -1)  # M x N x 2
    dev = lambda a: torch.as_tensor(a, device=cam2bev.device)  # noqa: E731
    return _nearest(covered_cells(dev(outline), feat_hw, stride), dev(dist), dev(code), dev(flat["sample"]),
                    batch=cam2bev.shape[0])


def _nearest(inside: Tensor, depth: Tensor, code: Tensor, sample: Tensor, *, batch: int) -> tuple[Tensor, Tensor]:
    """Per sample and cell, the code ``M x N x 2`` of the nearest box covering it (``inside M x N x h x w``,
    ``depth M x N``, ``sample [M]``) -> target ``B x N x 2 x h x w`` float32, mask ``B x N x h x w``."""
    m, n, h, w = inside.shape
    if m == 0:
        return code.new_zeros((batch, n, 2, h, w)).float(), inside.new_zeros((batch, n, h, w))
    mine = sample[:, None] == torch.arange(batch, device=sample.device)  # M x B
    dist = torch.where(inside[:, None] & mine[:, :, None, None, None], depth.float()[:, None, :, None, None],
                       torch.inf)  # M x B x N x h x w
    best, idx = dist.min(0)  # B x N x h x w
    mask = torch.isfinite(best)
    target = code[idx, torch.arange(n, device=idx.device)[None, :, None, None]] * mask[..., None]  # B x N x h x w x 2
    return target.permute(0, 1, 4, 2, 3).float(), mask


@full_precision
def image_heading_loss(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """L1 of (sin, cos) ``B x N x 2 x h x w`` against the targets, summed over the pair, averaged over the masked
    cells ``B x N x h x w`` (the whole batch's, under several ranks)."""
    denominator = mean_denominator(mask.sum(), minimum=1.0)
    err = (at_least_float32(pred) - target.to(at_least_float32(pred).dtype)).abs().sum(2)  # B x N x h x w
    return (err * mask).sum() / denominator
