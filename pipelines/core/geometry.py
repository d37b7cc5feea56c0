"""Frames, rotations, boxes and the BEV grid: the one place these conventions live.

Conventions (docs/DESIGN.md section 2):
- quaternions are ``[w, x, y, z]`` (nuScenes order), rotations are active (``R @ p``);
- a 4x4 transform named ``a2b`` maps homogeneous points in frame ``a`` to frame ``b``;
- box ``size`` is ``[width, length, height]``, length along the heading (local x);
- the BEV frame of a sample is the ego frame at its LIDAR_TOP keyframe (x forward, y left, z up);
- BEV tensors are laid out ``[..., H, W]`` with rows along y and columns along x (see :class:`BevGrid`).

All functions are numpy and broadcast over leading dimensions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# ----------------------------------------------------------------------------- rotations
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[..., 4]`` (w, x, y, z) -> rotation matrix ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix ``[..., 3, 3]`` -> unit quaternion ``[..., 4]`` (w, x, y, z) with w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    m = r.reshape(-1, 3, 3)
    d0, d1, d2 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    # Shepperd: solve through the largest of 4w^2, 4x^2, 4y^2, 4z^2 for numerical stability.
    four_sq = np.stack([1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2], -1)
    k = np.argmax(four_sq, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(four_sq[np.arange(len(m)), k], 1e-12))  # 4 * |largest component|
    wx, wy, wz = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    xy, xz, yz = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    sols = np.stack([
        np.stack([s / 4, wx / s, wy / s, wz / s], -1),
        np.stack([wx / s, s / 4, xy / s, xz / s], -1),
        np.stack([wy / s, xy / s, s / 4, yz / s], -1),
        np.stack([wz / s, xz / s, yz / s, s / 4], -1),
    ], 1)  # M x 4 candidates x 4
    q = sols[np.arange(len(m)), k]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(r.shape[:-2] + (4,))


def yaw_to_quat(yaw: np.ndarray) -> np.ndarray:
    """Heading about +z ``[...]`` (radians) -> quaternion ``[..., 4]``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), z, z, np.sin(yaw / 2)], axis=-1)


def quat_to_yaw(q: np.ndarray) -> np.ndarray:
    """Quaternion ``[..., 4]`` -> heading ``[...]`` of the rotated x axis in the xy plane, in (-pi, pi].

    Same as nuscenes-devkit's ``quaternion_yaw`` (used by its AOE metric).
    """
    return yaw_of_matrix(quat_to_matrix(q))


def yaw_of_matrix(r: np.ndarray) -> np.ndarray:
    """Heading of the local x axis of rotation ``[..., 3, 3]`` projected on the xy plane -> ``[...]``."""
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def rot_z(yaw: np.ndarray) -> np.ndarray:
    """Rotation about +z ``[...]`` -> ``[..., 3, 3]``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s, o, i = np.cos(yaw), np.sin(yaw), np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([c, -s, o, s, c, o, o, o, i], -1).reshape(yaw.shape + (3, 3))


# ----------------------------------------------------------------------------- transforms
def make_transform(translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Translation ``[..., 3]`` and quaternion ``[..., 4]`` (or matrix ``[..., 3, 3]``) -> ``[..., 4, 4]``."""
    t = np.asarray(translation, dtype=np.float64)
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape[-1] == 4:
        r = quat_to_matrix(r)
    out = np.zeros(t.shape[:-1] + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def invert_transform(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``[..., 4, 4]``."""
    m = np.asarray(m, dtype=np.float64)
    r = np.swapaxes(m[..., :3, :3], -1, -2)
    out = np.zeros_like(m)
    out[..., :3, :3] = r
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", r, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply_transform(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``[4, 4]`` (or ``[..., 4, 4]`` broadcast against points) to points ``[..., 3]``."""
    m = np.asarray(m, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return np.einsum("...ij,...j->...i", m[..., :3, :3], p) + m[..., :3, 3]


def cam2bev(ego2global_lidar: np.ndarray, ego2global_cam: np.ndarray, sensor2ego_cam: np.ndarray) -> np.ndarray:
    """Camera -> BEV frame ``[..., 4, 4]``: ``inv(ego2global[lidar]) @ ego2global[cam] @ sensor2ego[cam]``."""
    return invert_transform(ego2global_lidar) @ ego2global_cam @ sensor2ego_cam


def scale_intrinsic(intrinsic: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics ``[3, 3]`` for an image resized by (sx, sy), pixel-centre convention."""
    k = np.array(intrinsic, dtype=np.float64)
    k[0, 0] *= sx
    k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    k[1, 1] *= sy
    k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return k


# ----------------------------------------------------------------------------- boxes
# Corner order follows nuscenes-devkit ``Box.corners``: first four face forward (+x local),
# then the back four; within each face: top-left, top-right, bottom-right, bottom-left seen from outside.
CORNER_SIGNS = np.array([
    [1, 1, 1], [1, -1, 1], [1, -1, -1], [1, 1, -1],
    [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [-1, 1, -1],
], dtype=np.float64)


def box_corners(center: np.ndarray, size_wlh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Boxes (centre ``[..., 3]``, size ``[..., 3]`` as w, l, h, heading ``[...]``) -> corners ``[..., 8, 3]``."""
    size = np.asarray(size_wlh, dtype=np.float64)
    half = np.stack([size[..., 1], size[..., 0], size[..., 2]], -1)[..., None, :] / 2  # l, w, h
    local = CORNER_SIGNS * half
    return np.einsum("...ij,...kj->...ki", rot_z(yaw), local) + np.asarray(center, dtype=np.float64)[..., None, :]


# The 12 edges of a box as pairs of corner indices of box_corners (corners differing in one sign), each from its
# corner of lower (x, y, z) sign code to the other.
_SIGN_CODE = ((CORNER_SIGNS > 0) * [4, 2, 1]).sum(1)          # 8: corner index -> sign code
BOX_EDGES = np.array([[int(np.flatnonzero(_SIGN_CODE == a)[0]), int(np.flatnonzero(_SIGN_CODE == b)[0])]
                      for a, b in [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5],
                                   [2, 6], [3, 7]]])


def clip_to_near(corners_cam: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """Box corners in a camera frame ``[..., 8, 3]`` -> those corners and each edge's crossing of the plane
    ``z = near`` ``[..., 20, 3]``, and which of the 20 bound the part of the box at least ``near`` ahead ``[..., 20]``
    (their projections' hull bounds every pixel the box covers)."""
    a, b = corners_cam[..., BOX_EDGES[:, 0], :], corners_cam[..., BOX_EDGES[:, 1], :]  # ... x 12 x 3
    za, zb = a[..., 2] - near, b[..., 2] - near
    cross = za * zb < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(cross, za / (za - zb), 0.0)
    clip = a + f[..., None] * (b - a)
    return np.concatenate([corners_cam, clip], -2), np.concatenate([corners_cam[..., 2] >= near, cross], -1)


def points_in_boxes(points: np.ndarray, center: np.ndarray, size_wlh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Points ``[P, 3]`` inside boxes (``[B, 3]``, ``[B, 3]``, ``[B]``) -> mask ``[B, P]`` (surface inclusive)."""
    center, size = np.asarray(center, dtype=np.float64), np.asarray(size_wlh, dtype=np.float64)
    rotation = rot_z(np.asarray(yaw, dtype=np.float64))[:, None]                      # B x 1 x 3 x 3
    return in_boxes(np.asarray(points, dtype=np.float64)[None], center[:, None], size[:, None], rotation)


def in_boxes(points: np.ndarray, center: np.ndarray, size_wlh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Points ``[..., 3]`` inside boxes of centre ``[..., 3]``, size ``[..., 3]`` (w, l, h) and rotation (box ->
    world) ``[..., 3, 3]``, all broadcast against each other -> ``[...]`` (surface inclusive; any rotation)."""
    p = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    local = np.einsum("...ij,...j->...i", np.swapaxes(rotation, -1, -2), p)            # world -> box
    size = np.asarray(size_wlh, dtype=np.float64)
    half = np.stack([size[..., 1], size[..., 0], size[..., 2]], -1) / 2
    return np.all(np.abs(local) <= half, axis=-1)


# ----------------------------------------------------------------------------- BEV grid
@dataclass(frozen=True)
class BevGrid:
    """The one BEV index <-> metre map (docs/DESIGN.md section 2).

    A BEV tensor is ``[..., H, W]`` with ``H = ny`` rows along +y and ``W = nx`` columns along +x.
    Continuous cell coordinates: ``u = (x - x_min) / cell`` (column), ``v = (y - y_min) / cell`` (row);
    cell ``(row i, col j)`` covers ``[j, j+1) x [i, i+1)`` and its centre is at ``(j + 0.5, i + 0.5)``.
    This is exactly ``grid_sample``'s ``align_corners=False`` convention:
    normalised ``gx = 2 u / W - 1``, ``gy = 2 v / H - 1``.
    """

    x_min: float = -51.2
    x_max: float = 51.2
    y_min: float = -51.2
    y_max: float = 51.2
    cell: float = 0.8

    @property
    def nx(self) -> int:
        return int(round((self.x_max - self.x_min) / self.cell))

    @property
    def ny(self) -> int:
        return int(round((self.y_max - self.y_min) / self.cell))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) = (ny, nx)."""
        return self.ny, self.nx

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        """Metres ``[..., 2]`` (x, y) -> continuous cell coordinates ``[..., 2]`` (u = column, v = row)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.x_min) / self.cell, (xy[..., 1] - self.y_min) / self.cell], -1)

    def to_metres(self, uv: np.ndarray) -> np.ndarray:
        """Continuous cell coordinates ``[..., 2]`` (u, v) -> metres ``[..., 2]`` (x, y)."""
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([uv[..., 0] * self.cell + self.x_min, uv[..., 1] * self.cell + self.y_min], -1)

    def centres(self) -> np.ndarray:
        """Metric centres of all cells ``[H, W, 2]`` (x, y)."""
        j, i = np.meshgrid(np.arange(self.nx) + 0.5, np.arange(self.ny) + 0.5)
        return self.to_metres(np.stack([j, i], -1))
