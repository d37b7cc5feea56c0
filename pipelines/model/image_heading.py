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
target is what the image shows, a function of the pixels alone. The outline uses the true inverse of
``cam2bev`` (the BEV augmentation scales it). Barriers and traffic cones
have no front and are left out.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from pipelines.core.distributed import mean_denominator
from pipelines.core.geometry import CORNER_SIGNS
from pipelines.core.precision import at_least_float32, full_precision
from pipelines.core.vocabulary import CLASS_INDEX
from pipelines.model.head import _concat_boxes

NO_FRONT = (CLASS_INDEX["barrier"], CLASS_INDEX["traffic_cone"])
MIN_DEPTH = 0.1  # metres: a box is clipped at this plane ahead of the camera (what lies nearer is not seen)
# The 12 edges of a box as corner pairs (the corner order of pipelines.core.geometry.box_corners).
EDGES = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


class ImageHeading(nn.Module):
    """A 1x1 conv: context ``B x N x C x h x w`` -> (sin, cos) of the yaw relative to the ray ``B x N x 2 x h x w``."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, 2, 1)

    def forward(self, context: Tensor) -> Tensor:
        return self.conv(context.flatten(0, 1)).unflatten(0, tuple(context.shape[:2]))


def box_corners_t(center: Tensor, size_wlh: Tensor, yaw: Tensor) -> Tensor:
    """Torch twin of :func:`pipelines.core.geometry.box_corners`: ``[M, 3], [M, 3], [M]`` -> ``[M, 8, 3]``."""
    half = torch.stack([size_wlh[:, 1], size_wlh[:, 0], size_wlh[:, 2]], -1)[:, None] / 2  # M x 1 x 3 (l, w, h)
    local = torch.as_tensor(CORNER_SIGNS, dtype=center.dtype, device=center.device) * half  # M x 8 x 3
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    x, y = c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]
    return torch.stack([x, y, local[..., 2]], -1) + center[:, None]


def project_boxes(corners: Tensor, bev2cam: Tensor, proj: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Corners ``M x 8 x 3`` (BEV) seen by each box's sample's cameras (``bev2cam M x N x 4 x 4``, ``proj = ida @ K``
    ``M x N x 3 x 3``) -> outline (u0, v0, u1, v1) ``M x N x 4`` in network pixels of the part at least
    ``MIN_DEPTH`` ahead (the box clipped at that plane), the camera's distance to the centre ``M x N``, and
    whether any part is ahead ``M x N``."""
    cam = torch.einsum("mnij,mkj->mnki", bev2cam[..., :3, :3], corners) + bev2cam[:, :, None, :3, 3]  # M x N x 8 x 3
    points, ok = _clip_near(cam)  # M x N x 20 x 3, M x N x 20
    uvw = torch.einsum("mnij,mnkj->mnki", proj, points)
    uv = uvw[..., :2] / uvw[..., 2:].clamp_min(MIN_DEPTH)
    lo = torch.where(ok[..., None], uv, torch.inf).amin(2)
    hi = torch.where(ok[..., None], uv, -torch.inf).amax(2)
    return torch.cat([lo, hi], -1), cam.mean(2).norm(dim=-1), ok.any(2)


def _clip_near(cam: Tensor) -> tuple[Tensor, Tensor]:
    """The corners ``M x N x 8 x 3`` (camera frame) and where each of the 12 edges crosses ``z = MIN_DEPTH``:
    points ``M x N x 20 x 3`` and which are on the box's clipped part (at least ``MIN_DEPTH`` ahead) ``M x N x 20``."""
    a, b = cam[..., EDGES[:, 0], :], cam[..., EDGES[:, 1], :]  # M x N x 12 x 3
    za, zb = a[..., 2], b[..., 2]
    t = ((MIN_DEPTH - za) / torch.where(zb == za, 1.0, zb - za)).clamp(0, 1)
    cross = a + t[..., None] * (b - a)
    crosses = (za - MIN_DEPTH) * (zb - MIN_DEPTH) < 0
    return torch.cat([cam, cross], -2), torch.cat([cam[..., 2] >= MIN_DEPTH, crosses], -1)


def cell_centres(feat_hw: tuple[int, int], stride: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """Network-pixel centres (pixel centres at integers) of the stride cells: u ``[w]``, v ``[h]``."""
    centre = lambda n: torch.arange(n, dtype=like.dtype, device=like.device) * stride + (stride - 1) / 2  # noqa: E731
    return centre(feat_hw[1]), centre(feat_hw[0])


def ray_relative_yaw(yaw: Tensor, center: Tensor, origins: Tensor) -> Tensor:
    """Yaw ``[M]`` of boxes at ``center [M, 3]`` relative to the ray from each camera ``origins M x N x 2``
    (``M x N``, radians)."""
    d = center[:, None, :2] - origins
    return yaw[:, None] - torch.atan2(d[..., 1], d[..., 0])


def mirrored(ida: Tensor, cam2bev: Tensor) -> Tensor:
    """-1 where a camera's image is a mirror image of what its BEV frame says (an image flip, ``ida`` ``B x N x 3 x 3``,
    or a BEV flip, ``cam2bev`` ``B x N x 4 x 4``, but not both), else 1: ``B x N``."""
    det = torch.linalg.det(ida.double()[..., :2, :2]) * torch.linalg.det(cam2bev.double()[..., :3, :3])
    return torch.where(det < 0, -1.0, 1.0).double()


def image_heading_targets(boxes: Sequence[Mapping], cam2bev: Tensor, intrinsics: Tensor, ida: Tensor, *,
                          feat_hw: tuple[int, int], stride: int) -> tuple[Tensor, Tensor]:
    """Per stride cell, (sin, cos) of the relative yaw of the nearest box whose outline holds its centre.

    boxes: ``B`` per-sample BEV-frame mappings; cam2bev ``B x N x 4 x 4``, intrinsics and ida ``B x N x 3 x 3``.
    Returns target ``B x N x 2 x h x w`` (float32) and mask ``B x N x h x w`` (a box there).
    """
    b, n = cam2bev.shape[:2]
    flat = _concat_boxes(boxes, cam2bev.device)
    keep = ~torch.isin(flat["label"], torch.tensor(NO_FRONT, device=cam2bev.device))
    flat = {k: v[keep] for k, v in flat.items()}
    c2b = cam2bev.double()[flat["sample"]]  # M x N x 4 x 4
    proj = (ida.double() @ intrinsics.double())[flat["sample"]]
    outline, depth, ahead = project_boxes(box_corners_t(flat["center"], flat["size"], flat["yaw"]),
                                          torch.linalg.inv(c2b), proj)
    u, v = cell_centres(feat_hw, stride, depth)
    inside = ((u >= outline[..., 0, None]) & (u <= outline[..., 2, None]))[:, :, None, :] \
        & ((v >= outline[..., 1, None]) & (v <= outline[..., 3, None]))[:, :, :, None]  # M x N x h x w
    inside &= ahead[..., None, None]
    rel = ray_relative_yaw(flat["yaw"], flat["center"], c2b[..., :2, 3])  # M x N
    sin = torch.sin(rel) * mirrored(ida, cam2bev)[flat["sample"]]
    return _nearest(inside, depth, torch.stack([sin, torch.cos(rel)], -1), flat["sample"], batch=b)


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
