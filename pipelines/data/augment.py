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
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from pipelines.core.config import DataConfig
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


@dataclass(frozen=True)
class ImageAug:
    """One image transform: resize by ``scale``, crop at ``(x0, y0)``, optional flip, rotate by ``rotate_deg``."""

    scale: float
    x0: float
    y0: float
    flip: bool
    rotate_deg: float


def sample_image_aug(orig_hw: tuple[int, int], cfg: DataConfig, train: bool, rng: np.random.Generator) -> ImageAug:
    """Random (train) or centred deterministic (test) augmentation for an image of ``orig_hw``."""
    h_out, w_out = cfg.image_size
    base = w_out / orig_hw[1]
    scale = base * (1 + rng.uniform(*cfg.resize_jitter)) if train else base + cfg.test_resize
    new_h, new_w = orig_hw[0] * scale, orig_hw[1] * scale
    y0 = new_h * (1 - cfg.crop_bottom) - h_out
    x0 = rng.uniform(0, max(new_w - w_out, 0)) if train else (new_w - w_out) / 2
    flip = bool(train and cfg.flip and rng.random() < 0.5)
    rot = float(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg)) if train else 0.0
    return ImageAug(float(scale), float(x0), float(y0), flip, rot)


def image_aug_matrix(aug: ImageAug, out_hw: tuple[int, int]) -> np.ndarray:
    """3x3 pixel transform (original -> network image) for ``aug``; pixel centres at integer coordinates."""
    h, w = out_hw
    m = np.array([[aug.scale, 0, 0.5 * aug.scale - 0.5 - aug.x0],
                  [0, aug.scale, 0.5 * aug.scale - 0.5 - aug.y0], [0, 0, 1]])
    if aug.flip:
        m = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]]) @ m
    if aug.rotate_deg:
        c = np.array([(w - 1) / 2, (h - 1) / 2])
        r = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), aug.rotate_deg, 1.0)
        m = np.vstack([r, [0, 0, 1]]) @ m
    return m


def warp_image(img: np.ndarray, ida: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Original image ``H0 x W0 x 3`` -> network image ``H x W x 3`` through ``ida``."""
    return cv2.warpAffine(img, ida[:2], (out_hw[1], out_hw[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT)
