"""BEV-space augmentation shared by both phases: one 4x4 ``M`` (BEV frame -> augmented BEV frame).

``M = F @ S @ R``: rotate by ``rot`` about +z, scale by ``scale`` (x, y and z), then flip (``flip_x``: x -> -x,
``flip_y``: y -> -y). The same matrix is used three ways, so images, cached maps and boxes stay consistent:

- phase 1 (images): ``cam2bev_aug = M @ cam2bev`` before lift-splat;
- phase 2 (cached BEV volumes): :func:`augment_bev` resamples ``... x C x H x W`` maps so that the feature at
  BEV point ``p`` moves to ``M p`` (bilinear, zeros outside, in the :class:`~pipelines.core.geometry.BevGrid` layout);
- GT boxes: :func:`augment_boxes` moves centres, headings, sizes and velocities.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F

from pipelines.core.geometry import BevGrid, rot_z


def bev_augment_matrix(flip_x: bool, flip_y: bool, rot: float, scale: float) -> np.ndarray:
    """Augmentation ``[4, 4]`` mapping BEV-frame points to the augmented BEV frame (``rot`` in radians)."""
    flip = np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0])
    m = np.eye(4)
    m[:3, :3] = flip @ (scale * np.eye(3)) @ rot_z(np.float64(rot))
    return m


def random_bev_augment(rng: np.random.Generator, rot_range: tuple[float, float] = (-np.pi / 8, np.pi / 8),
                       scale_range: tuple[float, float] = (0.95, 1.05), flip_x_prob: float = 0.5,
                       flip_y_prob: float = 0.5) -> np.ndarray:
    """A random :func:`bev_augment_matrix` ``[4, 4]``; defaults are BEVDepth's (+-22.5 deg, 0.95-1.05, 0.5/0.5)."""
    return bev_augment_matrix(bool(rng.random() < flip_x_prob), bool(rng.random() < flip_y_prob),
                              float(rng.uniform(*rot_range)), float(rng.uniform(*scale_range)))


def augment_boxes(boxes: Mapping[str, np.ndarray], m: np.ndarray) -> dict[str, np.ndarray]:
    """BEV-frame boxes through ``m`` ``[4, 4]``; other keys (label, ...) are passed through.

    ``center [N, 3]`` -> ``m @ center``; ``yaw [N]`` -> heading of ``m``'s xy part applied to (cos, sin);
    ``size [N, 3]`` (w, l, h) -> w, l scaled by the xy scale, h by ``|m[2, 2]|``; ``velocity [N, 2]`` -> the xy
    part times velocity (NaN stays NaN).
    """
    m = np.asarray(m, dtype=np.float64)
    a = m[:2, :2]
    out = dict(boxes)
    center = np.asarray(boxes["center"], dtype=np.float64)
    out["center"] = center @ m[:3, :3].T + m[:3, 3]
    yaw = np.asarray(boxes["yaw"], dtype=np.float64)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1) @ a.T  # N x 2
    out["yaw"] = np.arctan2(heading[:, 1], heading[:, 0])
    xy_scale = np.sqrt(abs(np.linalg.det(a)))
    out["size"] = np.asarray(boxes["size"], dtype=np.float64) * np.array([xy_scale, xy_scale, abs(m[2, 2])])
    out["velocity"] = np.asarray(boxes["velocity"], dtype=np.float64) @ a.T
    return out


def bev_sampling_theta(m: np.ndarray, grid: BevGrid) -> np.ndarray:
    """``affine_grid`` matrices ``[..., 2, 3]``: output normalised coords -> input normalised coords for ``m``.

    An output cell at BEV point ``q`` samples the input at ``m^-1 q`` (xy part of ``m``; z is collapsed).
    Normalised coords are ``g = (x - centre) / half_extent`` per axis (``align_corners=False`` == BevGrid).
    """
    m = np.asarray(m, dtype=np.float64)
    a = np.linalg.inv(m[..., :2, :2])  # ... x 2 x 2, input = a @ q + b
    b = -np.einsum("...ij,...j->...i", a, m[..., :2, 3])
    half = np.array([(grid.x_max - grid.x_min) / 2, (grid.y_max - grid.y_min) / 2])
    centre = np.array([(grid.x_max + grid.x_min) / 2, (grid.y_max + grid.y_min) / 2])
    lin = a * half[None, :] / half[:, None]
    trans = (np.einsum("...ij,j->...i", a, centre) + b - centre) / half
    return np.concatenate([lin, trans[..., None]], -1)


def augment_bev(volume: torch.Tensor, m: np.ndarray | torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """Resample BEV maps by the augmentation ``m`` (bilinear, zero padding).

    ``volume``: ``B x ... x C x H x W`` with ``m`` ``[B, 4, 4]`` (one matrix per sample), or any
    ``... x H x W`` with a single ``m`` ``[4, 4]``. Returns the same shape: the feature at BEV point ``p``
    ends up at ``m p``.
    """
    m = np.asarray(m.detach().cpu() if isinstance(m, torch.Tensor) else m, dtype=np.float64)
    per_sample = m.ndim == 3
    shape = volume.shape
    h, w = shape[-2:]
    dtype = volume.dtype if volume.dtype in (torch.float32, torch.float64) else torch.float32  # e.g. fp16 caches
    flat = volume.reshape(shape[0] if per_sample else 1, -1, h, w).to(dtype)  # B' x (...C) x H x W
    theta = torch.as_tensor(bev_sampling_theta(m.reshape(-1, 4, 4), grid), dtype=dtype,
                            device=volume.device)  # B' x 2 x 3
    coords = F.affine_grid(theta, list(flat.shape), align_corners=False)  # B' x H x W x 2
    out = F.grid_sample(flat, coords, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(shape).to(volume.dtype)
