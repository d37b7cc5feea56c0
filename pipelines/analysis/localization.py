"""Localization potential (SOLOFusion section 3 and appendix A): how far, in pixels of a past view, a point moves
per metre of depth error in the current view, ``|d uv_b / d d_a|``.

Frames (docs/DESIGN.md section 2): cameras are x right, y down, z forward, and depth is the camera z. A point at
depth ``d`` along pixel ``uv`` of the current camera A is ``d * ray`` with ``ray = K^-1 [u, v, 1]`` (z = 1).
``curr2past [..., 4, 4]`` maps current-camera points into a past camera B (the same camera k keyframes back, or
another camera of that past frame): ``inv(ego2global_past @ sensor2ego_past) @ ego2global_curr @
sensor2ego_curr``, as the stereo module builds it. Pixels are those of the intrinsics given.

The potential is the analytic derivative of the full projection (rotation and translation, any intrinsics): with
``a = R ray``, ``q = d a + t`` and ``w = K q``, ``d(uv)/dd = (K a)[:2] / w_z - w[:2] (K a)_z / w_z^2``. Its x part
equals the paper's closed form (eq. 3 and its time form) when B differs from A by a rotation about y and an xz
translation (the closed form of the tests' ``oracles.closed_form_potential``); the norm of both image axes is used in
general.

Everything is numpy and broadcasts over leading dimensions, so a whole grid of pixels x depths x time differences
is one call.
"""
from __future__ import annotations

import numpy as np

from pipelines.core.geometry import apply_transform, invert_transform, make_transform
from pipelines.data.history import history_counts, history_slots

PAPER_STEP = (0.05, 0.0, 3.19)   # m per 0.5 s keyframe: mean straight motion (paper, appendix), CAM_FRONT frame,
#                                  the translation of points from the current camera into the one a keyframe back
DEPTH_CHANGE = 0.5               # m: the depth granularity of the object-centre table (the paper's footnote)
CENTRE_DEPTH_BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, 60.0))   # m, the paper's bands of the object-centre table
MIN_DEPTH = 0.1                  # m: points nearer to (or behind) a camera do not project into it


# ----------------------------------------------------------------------------- projection
def pixel_rays(intrinsic: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Camera-frame rays ``[..., 3]`` with z = 1 through pixels ``uv [..., 2]`` of ``intrinsic [..., 3, 3]``."""
    uv = np.asarray(uv, dtype=np.float64)
    uv1 = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1)                      # ... x 3
    return np.einsum("...ij,...j->...i", np.linalg.inv(np.asarray(intrinsic, dtype=np.float64)), uv1)


def project(intrinsic: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``[..., 3]`` -> pixels ``[..., 2]`` and depth ``[...]`` (pixels are NaN at depth 0)."""
    w = np.einsum("...ij,...j->...i", np.asarray(intrinsic, dtype=np.float64), points)    # ... x 3
    with np.errstate(divide="ignore", invalid="ignore"):
        return w[..., :2] / w[..., 2:], np.asarray(points)[..., 2]


def inside(uv: np.ndarray, hw: np.ndarray) -> np.ndarray:
    """Pixels ``[..., 2]`` inside images of size ``hw [..., 2]`` (height, width; pixel centres at integers)."""
    hw = np.asarray(hw, dtype=np.float64)
    u, v = uv[..., 0], uv[..., 1]
    return (u >= -0.5) & (u < hw[..., 1] - 0.5) & (v >= -0.5) & (v < hw[..., 0] - 0.5)


def depth_derivative(curr2past: np.ndarray, intrinsic: np.ndarray, rays: np.ndarray,
                     depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projection into camera B of ``depth [...] * rays [..., 3]`` (camera A) and its derivative in depth.

    ``curr2past [..., 4, 4]`` maps A to B, ``intrinsic [..., 3, 3]`` is B's; all broadcast. Returns B's pixels
    ``[..., 2]``, B's depth ``[...]`` and ``d uv_b / d d_a`` ``[..., 2]`` (pixels per metre).
    """
    m, k = np.asarray(curr2past, dtype=np.float64), np.asarray(intrinsic, dtype=np.float64)
    a = np.einsum("...ij,...j->...i", m[..., :3, :3], rays)                               # ... x 3
    q = np.asarray(depth, dtype=np.float64)[..., None] * a + m[..., :3, 3]                # ... x 3
    w, dw = np.einsum("...ij,...j->...i", k, q), np.einsum("...ij,...j->...i", k, a)      # ... x 3 each
    with np.errstate(divide="ignore", invalid="ignore"):
        duv = dw[..., :2] / w[..., 2:] - w[..., :2] * dw[..., 2:] / w[..., 2:] ** 2      # ... x 2
        return w[..., :2] / w[..., 2:], q[..., 2], duv


def potential(curr2past: np.ndarray, intrinsic: np.ndarray, rays: np.ndarray, depth: np.ndarray, *,
              image_hw: np.ndarray | None = None, min_depth: float = MIN_DEPTH) -> np.ndarray:
    """Localization potential ``|d uv_b / d d_a|`` ``[...]`` in B's pixels per metre (see :func:`depth_derivative`).

    NaN where the point is nearer to B than ``min_depth`` or, given ``image_hw [..., 2]`` (B's height, width),
    projects outside B's image.
    """
    uv, z, duv = depth_derivative(curr2past, intrinsic, rays, depth)
    valid = z > min_depth
    if image_hw is not None:
        valid &= inside(uv, image_hw)
    return np.where(valid, np.linalg.norm(duv, axis=-1), np.nan)


# ----------------------------------------------------------------------------- the straight-motion model
def straight_motion(sensor2ego: np.ndarray, *, step: tuple[float, float, float] = PAPER_STEP, reference: int = 0,
                    frames: int = 16) -> np.ndarray:
    """Same-camera ``curr2past [N, T, 4, 4]`` for k = 1..T keyframes of straight motion, no rotation.

    ``step [3]`` is the per-keyframe point translation (current -> one keyframe back) in the frame of camera
    ``reference`` of ``sensor2ego [N, 4, 4]``; it is moved into the ego frame and back into each camera's own frame
    through the rig: ``inv(sensor2ego_n) @ shift(k v) @ sensor2ego_n`` with ``v = R_ref step``.
    """
    s = np.asarray(sensor2ego, dtype=np.float64)
    v = s[reference, :3, :3] @ np.asarray(step, dtype=np.float64)                          # 3
    k = np.arange(1, frames + 1, dtype=np.float64)
    shift = make_transform(k[:, None] * v, np.broadcast_to(np.eye(3), (frames, 3, 3)))   # T x 4 x 4
    return invert_transform(s)[:, None] @ shift[None] @ s[:, None]                        # N x T x 4 x 4


def camera_step(sensor2ego: np.ndarray, *, step: tuple[float, float, float] = PAPER_STEP,
                reference: int = 0) -> np.ndarray:
    """The per-keyframe translation of :func:`straight_motion` in each camera's own frame ``[N, 3]``."""
    return straight_motion(sensor2ego, step=step, reference=reference, frames=1)[:, 0, :3, 3]


def principal_row_rays(intrinsic: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """Rays ``[U, 3]`` (z = 1) through ``columns [U]`` on the principal row of ``intrinsic [3, 3]``."""
    k = np.asarray(intrinsic, dtype=np.float64)
    uv = np.stack([np.asarray(columns, dtype=np.float64), np.full(len(columns), k[1, 2])], -1)   # U x 2
    return pixel_rays(k, uv)


def grid_potential(curr2past: np.ndarray, intrinsic: np.ndarray, image_hw: tuple[int, int], columns: np.ndarray,
                   depths: np.ndarray) -> np.ndarray:
    """Same-image potential ``[T, D, U]`` of one camera over ``depths [D]`` x principal-row ``columns [U]``.

    ``curr2past [T, 4, 4]`` (e.g. one camera of :func:`straight_motion`); NaN outside the past image.
    """
    rays = principal_row_rays(intrinsic, columns)                                          # U x 3
    m = np.asarray(curr2past)[:, None, None]                                               # T x 1 x 1 x 4 x 4
    d = np.asarray(depths, dtype=np.float64)[None, :, None]                                # 1 x D x 1
    return potential(m, intrinsic, rays[None, None], d, image_hw=np.asarray(image_hw))


def optimal_frames(pot: np.ndarray) -> np.ndarray:
    """The best time difference ``[...]`` (1-based k) of potentials ``[T, ...]``; 0 where no k projects."""
    valid = np.isfinite(pot).any(0)
    return np.where(valid, np.argmax(np.nan_to_num(pot, nan=-1.0), axis=0) + 1, 0)


def best_of(pot: np.ndarray, frames: int) -> np.ndarray:
    """The best potential ``[...]`` over k = 1..``frames`` of potentials ``[T, ...]`` (NaN where none projects)."""
    part = pot[:frames]
    return np.where(np.isfinite(part).any(0), np.nanmax(np.nan_to_num(part, nan=-np.inf), axis=0), np.nan)


def relative_increase(pot: np.ndarray) -> np.ndarray:
    """Best-of-T over k = 1 ``[...]`` of potentials ``[T, ...]``; NaN where k = 1 does not project."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return best_of(pot, len(pot)) / pot[0]


# ----------------------------------------------------------------------------- real ego motion, GT centres
def history_rows(prev: np.ndarray, frames: int) -> np.ndarray:
    """Row ``k`` keyframes back ``[N, T]`` (column k-1) for ingest rows whose ``prev [N]`` is -1 at a scene start
    and ``r - 1`` elsewhere (the ingest store's order): the slots of :func:`pipelines.data.history.history_slots`,
    -1 past the scene start instead of repeating it (scenes never mix)."""
    start = np.asarray(prev) < 0
    slots = history_slots(start, frames)[:, 1:]                                            # N x T
    return np.where(np.arange(1, frames + 1) <= history_counts(start, frames)[:, None], slots, -1)


def visible_centres(centre_bev: np.ndarray, row: np.ndarray, cam2bev: np.ndarray, intrinsic: np.ndarray,
                    image_hw: np.ndarray, *, min_depth: float = MIN_DEPTH) -> tuple[np.ndarray, np.ndarray]:
    """Which cameras see which box centres: pairs (box index ``[P]``, camera ``[P]``).

    ``centre_bev [M, 3]`` in the BEV frame of sample ``row [M]``; ``cam2bev [N, C, 4, 4]``, ``intrinsic
    [N, C, 3, 3]`` and ``image_hw [N, C, 2]`` per sample and camera. A centre counts for every camera whose image
    it projects into in front of ``min_depth``.
    """
    bev2cam = invert_transform(cam2bev[row])                                               # M x C x 4 x 4
    p = apply_transform(bev2cam, np.asarray(centre_bev, dtype=np.float64)[:, None])       # M x C x 3
    uv, z = project(intrinsic[row], p)                                                     # M x C x 2, M x C
    box, cam = np.nonzero((z > min_depth) & inside(uv, image_hw[row]))
    return box, cam


def centre_disparities(point_cam: np.ndarray, pair_row: np.ndarray, pair_cam: np.ndarray, history: np.ndarray,
                       cam2global: np.ndarray, intrinsic: np.ndarray, image_hw: np.ndarray, *,
                       change: float = DEPTH_CHANGE, min_depth: float = MIN_DEPTH) -> np.ndarray:
    """Pixel displacement ``[P, T, C]`` in each camera of each past frame k = 1..T of a ``change`` m depth change.

    ``point_cam [P, 3]`` are centres in current camera ``pair_cam [P]`` of sample ``pair_row [P]``; the two points
    ``d +- change/2`` along the current ray are moved through real camera poses ``cam2global [N, C, 4, 4]``
    (``ego2global @ sensor2ego`` of each camera) into every camera of the past frame ``history [N, T]``. 0 where
    the centre does not project into that camera (nearer than ``min_depth``, outside ``image_hw [N, C, 2]``) or
    there is no such frame.
    """
    d = point_cam[:, 2:]
    ends = point_cam[:, None] * ((d + np.array([-0.5, 0.0, 0.5]) * change) / d)[..., None]   # P x 3 x 3
    world = apply_transform(cam2global[pair_row, pair_cam][:, None], ends)                      # P x 3 x 3
    global2cam = invert_transform(cam2global)                                                   # N x C x 4 x 4
    return np.stack([past_displacement(world, history[pair_row, k], global2cam, intrinsic, image_hw,
                                       min_depth=min_depth) for k in range(history.shape[1])], 1)


def past_displacement(world: np.ndarray, past_row: np.ndarray, global2cam: np.ndarray, intrinsic: np.ndarray,
                      image_hw: np.ndarray, *, min_depth: float) -> np.ndarray:
    """Displacement ``[P, C]`` between projections of ``world [P, 3, 3]`` (near, centre, far points, global) into
    each camera of ``past_row [P]`` (-1: none, 0 displacement); see :func:`centre_disparities`."""
    r = np.maximum(past_row, 0)
    q = apply_transform(global2cam[r][:, :, None], world[:, None])                             # P x C x 3 x 3
    uv, z = project(intrinsic[r][:, :, None], q)                                               # P x C x 3 x 2
    ok = (z > min_depth).all(-1) & inside(uv[:, :, 1], image_hw[r]) & (past_row >= 0)[:, None]   # P x C
    return np.where(ok, np.linalg.norm(uv[:, :, 2] - uv[:, :, 0], axis=-1), 0.0)


def best_camera(disp: np.ndarray, pair_cam: np.ndarray, *, same_camera: bool = False) -> np.ndarray:
    """Displacements ``[P, T]`` from :func:`centre_disparities` ``[P, T, C]``: the largest over the past cameras, or
    with ``same_camera`` that of the centre's own camera ``pair_cam [P]``."""
    if same_camera:
        return np.take_along_axis(disp, np.asarray(pair_cam)[:, None, None], axis=2)[..., 0]
    return disp.max(2)


def percent_reaching(disp: np.ndarray, pixels: float) -> np.ndarray:
    """Percent ``[T]`` of centres whose best displacement over k <= K (``disp [P, T]``) reaches ``pixels``,
    for K = 1..T (NaN for no centres)."""
    if not len(disp):
        return np.full(disp.shape[1], np.nan)
    return 100.0 * (np.maximum.accumulate(disp, axis=1) >= pixels).mean(0)


def depth_band(depth: np.ndarray, bands: tuple[tuple[float, float], ...] = CENTRE_DEPTH_BANDS) -> np.ndarray:
    """Index ``[P]`` of the band ``[lo, hi)`` holding each depth ``[P]`` (-1: none)."""
    out = np.full(len(depth), -1, dtype=np.int64)
    for i, (lo, hi) in enumerate(bands):
        out[(depth >= lo) & (depth < hi)] = i
    return out
