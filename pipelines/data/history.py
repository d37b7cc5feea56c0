"""The long-term history (docs/DESIGN.md section 4.4): which earlier keyframe fills each slot, its age, the BEV -> BEV
warp that carries its map into the current frame, and the ``[T+1, C, H, W]`` volume assembled from those maps.

One definition, used by ``sfcli costvolume`` (both layouts), the history store's reader
(:mod:`pipelines.data.history_store`) and ``sfcli detect``, so the three give the same volumes bit for bit.

- Slot ``j`` (0..T) of row ``r`` in a scene starting at row ``s`` shows row ``max(r - j, s)``: at a scene start the
  missing slots repeat the scene's first frame (the reference behaviour); scenes never mix.
- Its age is ``(t_r - t_slot) / 1e6`` seconds from the real timestamps (so a dropped keyframe shows its true age).
- Its warp is ``bev_prev <- bev_curr = inv(ego2global_prev) @ ego2global_curr`` (LIDAR_TOP poses), applied to the
  z = 0 plane by bilinear sampling (zeros outside, align_corners=False).
- Maps enter the volume rounded to float16 (as stored), are warped in float32 and the volume is float16.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pipelines.core.geometry import BevGrid, invert_transform


# ----------------------------------------------------------------------------- the slots
def scene_first_rows(scene_start: np.ndarray) -> np.ndarray:
    """Row of each row's scene start ``[N]`` (int64) from the start-of-scene flags ``[N]``."""
    rows = np.arange(len(scene_start), dtype=np.int64)
    return np.maximum.accumulate(np.where(scene_start, rows, 0))


def history_slots(scene_start: np.ndarray, frames: int) -> np.ndarray:
    """Ingest row shown in each slot ``[N, T+1]``: slot ``j`` of row ``r`` is ``max(r - j, scene start)``."""
    rows = np.arange(len(scene_start), dtype=np.int64)
    return np.maximum(rows[:, None] - np.arange(frames + 1), scene_first_rows(scene_start)[:, None])


def history_counts(scene_start: np.ndarray, frames: int) -> np.ndarray:
    """Real history frames per row ``[N]`` (int32): ``min(r - scene start, T)``."""
    rows = np.arange(len(scene_start), dtype=np.int64)
    return np.minimum(rows - scene_first_rows(scene_start), frames).astype(np.int32)


def slot_ages(timestamp: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Age of every slot in seconds ``[N, T+1]`` (float32) from timestamps ``[N]`` (us) and slots ``[N, T+1]``."""
    t = np.asarray(timestamp, dtype=np.int64)
    return ((t[slots[:, :1]] - t[slots]) / 1e6).astype(np.float32)


def prev_from_curr(ego2global_prev: np.ndarray, ego2global_curr: np.ndarray) -> np.ndarray:
    """``bev_prev <- bev_curr`` ``[..., 4, 4]`` = ``inv(ego2global_prev) @ ego2global_curr`` (LIDAR_TOP poses)."""
    return invert_transform(ego2global_prev) @ np.asarray(ego2global_curr, dtype=np.float64)


def slot_transforms(ego2global: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """``bev_slot <- bev_row`` of slots 1..T ``[N, T, 4, 4]`` (float64) from LIDAR_TOP poses ``[N, 4, 4]`` and slots
    ``[N, T+1]`` (rows into ``ego2global``); slot 0 is the row itself (identity, not stored)."""
    ego = np.asarray(ego2global, dtype=np.float64)
    return prev_from_curr(ego[slots[:, 1:]], ego[slots[:, :1]])


# ----------------------------------------------------------------------------- warping
def normalised_from_metres(grid: BevGrid) -> np.ndarray:
    """``3 x 3`` map from BEV metres (x, y, 1) to grid_sample coordinates (align_corners=False).

    ``gx = 2 u / W - 1`` with ``u = (x - x_min) / cell`` (:class:`BevGrid`), likewise ``gy`` from y and H.
    """
    sx, sy = 2.0 / (grid.nx * grid.cell), 2.0 / (grid.ny * grid.cell)
    return np.array([[sx, 0.0, -sx * grid.x_min - 1.0], [0.0, sy, -sy * grid.y_min - 1.0], [0.0, 0.0, 1.0]])


def sampling_affine(bev_prev_from_curr: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Per map ``[B, 2, 3]``: current-frame grid coordinates -> previous-frame grid coordinates.

    The 4x4 transforms ``[B, 4, 4]`` act on the z = 0 plane of the (z-collapsed) BEV map.
    """
    m = np.asarray(bev_prev_from_curr, dtype=np.float64)
    planar = np.zeros(m.shape[:-2] + (3, 3))
    planar[..., :2, :2], planar[..., :2, 2], planar[..., 2, 2] = m[..., :2, :2], m[..., :2, 3], 1.0
    norm = normalised_from_metres(grid)
    return (norm @ planar @ np.linalg.inv(norm))[..., :2, :]


def warp_bev(maps: Tensor, bev_prev_from_curr: np.ndarray | Tensor, grid: BevGrid) -> Tensor:
    """Resample previous-frame maps ``[B, C, H, W]`` into the current BEV frame -> ``[B, C, H, W]``.

    ``bev_prev_from_curr`` ``[B, 4, 4]`` maps current BEV-frame points to the previous frame; every output cell
    centre is carried there and the previous map is sampled bilinearly (zeros outside, align_corners=False).
    """
    m = bev_prev_from_curr.detach().cpu().double().numpy() if isinstance(bev_prev_from_curr, Tensor) \
        else bev_prev_from_curr
    return resample(maps, torch.as_tensor(sampling_affine(m, grid), dtype=maps.dtype, device=maps.device))


def resample(maps: Tensor, theta: Tensor) -> Tensor:
    """Maps ``[B, C, H, W]`` sampled through ``theta [B, 2, 3]`` (output grid coordinates -> input ones; bilinear,
    zeros outside, align_corners=False) -> ``[B, C, H, W]``. Also the warp inside the exported fusion graph."""
    coords = affine_coords(theta, maps.shape[-2:])  # B x H x W x 2 (gx, gy)
    return F.grid_sample(maps, coords, mode="bilinear", padding_mode="zeros", align_corners=False)


def affine_coords(theta: Tensor, size: tuple[int, int]) -> Tensor:
    """``F.affine_grid(theta, align_corners=False)`` as one matmul of the cell-centre grid ``[H W, 3]`` with
    ``theta [B, 2, 3]`` -> ``[B, H, W, 2]`` (the same values; exported, a MatMul where affine_grid's own
    decomposition is a broadcast product and a slow ReduceSum)."""
    h, w = size
    xs = torch.linspace(-1, 1, w, dtype=theta.dtype, device=theta.device) * ((w - 1) / w)
    ys = torch.linspace(-1, 1, h, dtype=theta.dtype, device=theta.device) * ((h - 1) / h)
    base = torch.stack([xs.expand(h, w), ys[:, None].expand(h, w), torch.ones(h, w, dtype=theta.dtype,
                                                                             device=theta.device)], -1)
    return (base.reshape(1, h * w, 3) @ theta.transpose(1, 2)).view(-1, h, w, 2)


# ----------------------------------------------------------------------------- volumes
def assemble_slots(maps: Sequence[Tensor], history: int, frames: int, transforms: np.ndarray,
                   grid: BevGrid) -> Tensor:
    """One sample's volume ``[T+1, C, H, W]`` float16 from its slot maps.

    ``maps``: the current map then the previous ones (slots 0..n, n = ``max(history, 1)``, each ``[C, H, W]``, any
    float dtype; rounded to float16 first), ``transforms`` ``[>= n, 4, 4]`` bev_slot <- bev_curr of slots 1..n.
    Each previous map is warped once (:func:`warp_slots`); slots past the real history repeat slot n.
    """
    current = maps[0].to(torch.float16)
    out = current.new_empty((frames + 1, *current.shape))  # (T+1) x C x H x W
    out[0] = current
    if frames:
        n = max(history, 1)
        warp_slots(out[1:], maps[1:n + 1], transforms[:n], grid)
    return out


def warp_slots(out: Tensor, maps: Sequence[Tensor], warps: np.ndarray, grid: BevGrid) -> Tensor:
    """Fill ``out`` ``[T, C, H, W]`` with ``maps`` (n <= T of them, ``[C, H, W]`` each, rounded to float16 first),
    map ``j`` warped once by ``warps[j]`` (slot <- the output frame, :func:`warp_bev` in float32, one map at a
    time: the working set stays in cache, 1.6x faster than one batched call at 80 x 128 x 128); the slots past n
    repeat the last. Returns ``out`` (its dtype: float16 rounds the warped maps as the stores hold them)."""
    for j, m in enumerate(maps):
        out[j] = warp_bev(m.to(torch.float16).float()[None], warps[j:j + 1], grid)[0]
    out[len(maps):] = out[len(maps) - 1]
    return out


def assemble_volume(ring: Sequence[Tensor], history: int, frames: int, transforms: np.ndarray,
                    grid: BevGrid) -> Tensor:
    """One sample's ``[T+1, C, H, W]`` float16 from a ring of the scene's latest maps (oldest .. current,
    ``[C, H, W]`` each): slot ``j`` is ``ring[-1 - min(j, history)]`` warped by ``transforms[j - 1]`` (``[T, 4, 4]``
    bev_prev <- bev_curr); see :func:`assemble_slots`."""
    n = max(history, 1) if frames else 0
    return assemble_slots([ring[-1 - min(j, history)] for j in range(n + 1)], history, frames, transforms, grid)
