"""What the host computes around the graphs, in numpy (the manifest's ``host.computes``): the test-time image
transform, the splat plan, the stereo inputs and the BEV warp's sampling affines.

Each mirrors the sfcli function it stands in for, in the same dtypes (float32 where the torch path computes in
float32, float64 for poses), so the graphs see the torch runtime's inputs; ``tests/runtime`` checks each against
that function.
"""
from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

F32, F64 = np.float32, np.float64
MIN_OPTICAL_Z = -1.0  # an "unseen" previous camera: every point lands behind it (z = -1 < the stereo's MIN_Z)


@dataclasses.dataclass(frozen=True)
class ImageSettings:
    """The network image: ``size`` (H, W), the test-time resize offset and bottom crop, the normalisation."""

    size: tuple[int, int]
    test_resize: float
    crop_bottom: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def ida(self, image_hw: np.ndarray) -> np.ndarray:
        """Original pixel -> network pixel per camera ``[N, 3, 3]`` (float64): the centred test-time resize-crop."""
        h_out, w_out = self.size
        out = []
        for h0, w0 in np.asarray(image_hw):
            scale = w_out / w0 + self.test_resize
            x0, y0 = (w0 * scale - w_out) / 2, h0 * scale * (1 - self.crop_bottom) - h_out
            out.append([[scale, 0, 0.5 * scale - 0.5 - x0], [0, scale, 0.5 * scale - 0.5 - y0], [0, 0, 1]])
        return np.asarray(out, F64)

    def network_image(self, rgb: np.ndarray, ida: np.ndarray) -> np.ndarray:
        """RGB uint8 ``H0 x W0 x 3`` warped by ``ida [3, 3]`` and normalised -> ``3 x H x W`` float32."""
        h, w = self.size
        img = cv2.warpAffine(rgb, ida[:2], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return ((img.astype(F32) - np.asarray(self.mean, F32)) / np.asarray(self.std, F32)).transpose(2, 0, 1)


def feature_pixels(image_size: tuple[int, int], feat_size: tuple[int, int]) -> np.ndarray:
    """Image-pixel centres ``[h * w, 2]`` (u, v; row-major, float32) of a feature map of ``feat_size``."""
    (img_h, img_w), (h, w) = image_size, feat_size
    u = (np.arange(w, dtype=F32) + F32(0.5)) * F32(img_w / w) - F32(0.5)
    v = (np.arange(h, dtype=F32) + F32(0.5)) * F32(img_h / h) - F32(0.5)
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return np.stack([uu, vv], -1).reshape(-1, 2)


def pixel_rays(uv: np.ndarray, intrinsics: np.ndarray, ida: np.ndarray) -> np.ndarray:
    """Pixels ``[P, 2]`` -> camera rays with z = 1 ``[N, P, 3]`` (float32): ``K^-1 A^-1 [u, v, 1]``, the inverse
    in float64 (intrinsics and ida ``[N, 3, 3]``, float32 as the graph takes them)."""
    homog = np.concatenate([uv, np.ones_like(uv[:, :1])], -1)  # P x 3
    back = np.linalg.inv(ida.astype(F64) @ intrinsics.astype(F64)).astype(F32)  # N x 3 x 3
    return np.einsum("nij,pj->npi", back, homog)


def depth_bins(depth_min: float, depth_max: float, step: float) -> np.ndarray:
    """Depth bin centres ``[D]`` (float32 metres)."""
    n = int(round((depth_max - depth_min) / step))
    return F32(depth_min) + (np.arange(n, dtype=F32) + F32(0.5)) * F32(step)


@dataclasses.dataclass(frozen=True)
class Grid:
    """The BEV grid (x across columns, y across rows, metres): the manifest's ``grid``."""

    x_min: float
    y_min: float
    cell: float
    nx: int
    ny: int

    @classmethod
    def of(cls, spec: dict) -> Grid:
        """From the manifest's ``grid`` (x_min, x_max, y_min, y_max, cell)."""
        cell = float(spec["cell"])
        return cls(float(spec["x_min"]), float(spec["y_min"]), cell, int(round((spec["x_max"] - spec["x_min"]) / cell)),
                   int(round((spec["y_max"] - spec["y_min"]) / cell)))


@dataclasses.dataclass(frozen=True)
class SplatPlan:
    """Kept frustum points sorted by (cell, pixel), grouped in pairs (points of one pixel in one cell)."""

    point_depth: np.ndarray   # [P] flat index into depth probs [1, N, D, h, w]
    point_pair: np.ndarray    # [P] the point's (cell, pixel) pair, non-decreasing
    pair_cell: np.ndarray     # [U] cell of each pair, non-decreasing
    pair_pixel: np.ndarray    # [U] pixel of each pair, flat into [1, N, h, w]
    cells: int

    @functools.cached_property
    def inputs(self) -> dict[str, np.ndarray]:
        """The frame graph's plan inputs (int64): point_depth, pair_end (each pair's end among the sorted points),
        pair_pixel and cell_ptr (each cell's first pair, ``[cells + 1]``); built once per plan (plans are cached)."""
        ends = np.cumsum(np.bincount(self.point_pair, minlength=len(self.pair_cell)))
        ptr = np.searchsorted(self.pair_cell, np.arange(self.cells + 1))
        return {"point_depth": self.point_depth, "pair_end": ends.astype(np.int64), "pair_pixel": self.pair_pixel,
                "cell_ptr": ptr.astype(np.int64)}

    def without_cameras(self, cameras: list[int], pixels_per_camera: int) -> SplatPlan:
        """The plan with every point of ``cameras`` left out (they add nothing to the BEV map)."""
        keep_pair = ~np.isin(self.pair_pixel // pixels_per_camera, cameras)
        keep = keep_pair[self.point_pair]
        renumber = np.cumsum(keep_pair) - 1
        return SplatPlan(self.point_depth[keep], renumber[self.point_pair[keep]], self.pair_cell[keep_pair],
                         self.pair_pixel[keep_pair], self.cells)


def plan_splat(cam2bev: np.ndarray, intrinsics: np.ndarray, ida: np.ndarray, *, image_size: tuple[int, int],
               feat_size: tuple[int, int], depths: np.ndarray, grid: Grid, z_range: tuple[float, float]) -> SplatPlan:
    """The splat plan of one frame from cam2bev ``[N, 4, 4]``, intrinsics and ida ``[N, 3, 3]`` (all float32)."""
    rays = pixel_rays(feature_pixels(image_size, feat_size), intrinsics, ida)  # N x P x 3
    rot, trans = cam2bev[:, :3, :3], cam2bev[:, :3, 3]
    pts = depths[None, :, None, None] * np.einsum("nij,npj->npi", rot, rays)[:, None] + trans[:, None, None]
    col = np.floor((pts[..., 0] - F32(grid.x_min)) / F32(grid.cell)).astype(np.int64)  # N x D x P
    row = np.floor((pts[..., 1] - F32(grid.y_min)) / F32(grid.cell)).astype(np.int64)
    z = pts[..., 2]
    kept = (col >= 0) & (col < grid.nx) & (row >= 0) & (row < grid.ny) & (z >= z_range[0]) & (z < z_range[1])
    n, d, p = kept.shape
    point_depth = np.flatnonzero(kept)
    camera, pixel = point_depth // (d * p), point_depth % p
    key = (row * grid.nx + col).reshape(-1)[point_depth] * (n * p) + camera * p + pixel
    order = np.argsort(key, kind="stable")
    pair_key, point_pair = np.unique(key[order], return_inverse=True)
    return SplatPlan(point_depth[order], point_pair.astype(np.int64), pair_key // (n * p), pair_key % (n * p),
                     grid.ny * grid.nx)


class PlanCache:
    """The last ``size`` plans, keyed exactly on the geometry's bytes (a plan changes with the calibration only)."""

    def __init__(self, size: int = 4) -> None:
        self.size, self.plans, self.hits, self.misses = size, {}, 0, 0

    def get(self, arrays: tuple[np.ndarray, ...], build) -> SplatPlan:
        key = tuple(a.tobytes() for a in arrays)
        if key in self.plans:
            self.hits += 1
            self.plans[key] = self.plans.pop(key)
            return self.plans[key]
        self.misses += 1
        if len(self.plans) >= self.size:
            self.plans.pop(next(iter(self.plans)))
        self.plans[key] = build()
        return self.plans[key]


# ----------------------------------------------------------------------------- stereo
def grid_matrix(image_size: tuple[int, int]) -> np.ndarray:
    """Pixels -> ``grid_sample`` coordinates (align_corners=False), ``3 x 3`` float32."""
    h, w = image_size
    return np.array([[2 / w, 0, 1 / w - 1], [0, 2 / h, 1 / h - 1], [0, 0, 1]], F32)


def curr2prev(cam_ego2global_curr: np.ndarray, sensor2ego_curr: np.ndarray, cam_ego2global_prev: np.ndarray,
              sensor2ego_prev: np.ndarray) -> np.ndarray:
    """``cam_curr n -> cam_prev m`` ``[N, M, 4, 4]`` (float64 products, float32 out) from per-camera poses."""
    curr2global = cam_ego2global_curr.astype(F64) @ sensor2ego_curr.astype(F64)  # N x 4 x 4
    global2prev = np.linalg.inv(cam_ego2global_prev.astype(F64) @ sensor2ego_prev.astype(F64))  # M x 4 x 4
    return (global2prev[None] @ curr2global[:, None]).astype(F32)


def stereo_columns(rays: np.ndarray, c2p: np.ndarray, prev_proj: np.ndarray, depth_range: tuple[float, float], *,
                   width: int, min_z: float = 0.1, slack: float = 1e-4) -> dict[str, np.ndarray]:
    """The (camera pair, pixel column) entries stereo samples: each column of a current camera in which some pixel's
    ray, between the first and last hypothesis depth, lands in a previous camera's image in front of it
    (:func:`seen_pixels`), so every sample a previous camera sees lies in a listed column.

    rays ``[N, P, 3]`` (z = 1, P = h x ``width``), c2p ``[N, M, 4, 4]``, prev_proj ``[M, 3, 3]`` -> the frame
    graph's stereo entries: pair_curr, pair_prev ``[Q]`` (int64), pair_curr2prev ``[Q, 4, 4]`` (float32),
    column_pair, column_x ``[L]`` (int64, by pair then column) and column_slots ``[N x width, J]`` (int64: the
    entries of each current column, padded with L; J >= 2). Q and L are at least 2 (the graph's dynamic axes
    start there): fewer are topped up with pairs that see nothing and entries no column sums.
    """
    seen = seen_pixels(rays, c2p, prev_proj, depth_range, min_z=min_z, slack=slack)  # N x M x P
    n, m, p = seen.shape
    columns = seen.reshape(n, m, p // width, width).any(2)  # N x M x width
    curr, prev = np.nonzero(columns.any(-1))
    column_pair, column_x = np.nonzero(columns[curr, prev])
    target = curr[column_pair] * width + column_x  # each entry's current column
    blind = max(0, 2 - len(curr))
    transforms = np.concatenate([c2p[curr, prev], np.repeat(unseen_cameras(c2p[:1, :1], [0])[0], blind, 0)])
    curr, prev = np.append(curr, np.zeros(blind, np.int64)), np.append(prev, np.zeros(blind, np.int64))
    spare = np.zeros(max(0, 2 - len(column_pair)), np.int64)  # entries of pair 0's column 0 that no slot lists
    column_pair, column_x = np.append(column_pair, spare), np.append(column_x, spare)
    return {"pair_curr": curr.astype(np.int64), "pair_prev": prev.astype(np.int64),
            "pair_curr2prev": np.ascontiguousarray(transforms, F32), "column_pair": column_pair.astype(np.int64),
            "column_x": column_x.astype(np.int64),
            "column_slots": slots_by_target(target, n * width, fill=len(column_pair))}


def seen_pixels(rays: np.ndarray, c2p: np.ndarray, prev_proj: np.ndarray, depth_range: tuple[float, float], *,
                min_z: float, slack: float) -> np.ndarray:
    """Whether each pixel's ray ``X = d ray``, ``d`` between the depth bounds, meets each previous camera's view
    ``[N, M, P]``: with ``q = prev_proj (R X + t)``, ``q_z >= min_z`` and ``|q_x|, |q_y| <= q_z`` (inside its
    image in ``grid_sample`` coordinates). Each of the five bounds is a plane in X, ``a d + b >= 0`` along the ray,
    loosened by ``slack`` metres along its normal (float32 rounding in the graph stays inside)."""
    n, m = c2p.shape[:2]
    lin = prev_proj[None].astype(F64) @ c2p[..., :3, :3]  # N x M x 3 x 3: q = lin X + off
    off = (prev_proj[None].astype(F64) @ c2p[..., :3, 3:])[..., 0]  # N x M x 3
    rows = np.array([[0, 0, 1], [1, 0, 1], [-1, 0, 1], [0, 1, 1], [0, -1, 1]], F64)  # bound c: rows[c] . q >= floor
    normal = rows @ lin  # N x M x 5 x 3
    b = off @ rows.T - np.array([min_z, 0, 0, 0, 0]) + slack * np.linalg.norm(normal, axis=-1)  # N x M x 5
    a = normal.reshape(n, m * 5, 3) @ rays.astype(F64).transpose(0, 2, 1)  # N x (M 5) x P
    a = a.reshape(n, m, 5, -1).astype(F32)
    a[a == 0] = F32(1e-30)  # a bound parallel to the ray: all of it or none (by the sign of b)
    root = (-b[..., None] / a).astype(F32)  # N x M x 5 x P: where the ray crosses each plane
    lo = np.full(root.shape[:2] + root.shape[3:], depth_range[0], F32)  # N x M x P
    hi = np.full_like(lo, depth_range[1])
    for c in range(5):
        np.maximum(lo, root[:, :, c], out=lo, where=a[:, :, c] > 0)
        np.minimum(hi, root[:, :, c], out=hi, where=a[:, :, c] < 0)
    return lo <= hi


def slots_by_target(target: np.ndarray, targets: int, *, fill: int) -> np.ndarray:
    """Entry indices grouped by target: ``target [L]`` (each entry's, ``< targets``) -> ``[targets, J]``, each row the
    entries of that target in order, padded with ``fill`` (``J >= 2``, the widest row)."""
    order = np.argsort(target, kind="stable")
    counts = np.bincount(target, minlength=targets)
    rank = np.arange(len(target)) - np.repeat(np.cumsum(counts) - counts, counts)
    slots = np.full((targets, max(2, int(counts.max(initial=0)))), fill, np.int64)
    slots[target[order], rank] = order
    return slots


def unseen_cameras(c2p: np.ndarray, cameras: list[int]) -> np.ndarray:
    """``c2p [N, M, 4, 4]`` with previous ``cameras`` made unseen: every point lands behind them, so their
    correlation is masked out (their images were not read)."""
    out = c2p.copy()
    out[:, cameras] = 0.0
    out[:, cameras, 2, 3], out[:, cameras, 3, 3] = MIN_OPTICAL_Z, 1.0
    return out


# ----------------------------------------------------------------------------- the BEV warp
def sampling_affines(bev_prev_from_curr: np.ndarray, grid: Grid) -> np.ndarray:
    """``[T, 4, 4]`` bev_slot <- bev_curr -> ``[T, 2, 3]`` float32 ``affine_grid`` thetas (align_corners=False)."""
    sx, sy = 2.0 / (grid.nx * grid.cell), 2.0 / (grid.ny * grid.cell)
    norm = np.array([[sx, 0.0, -sx * grid.x_min - 1.0], [0.0, sy, -sy * grid.y_min - 1.0], [0.0, 0.0, 1.0]])
    planar = np.zeros(bev_prev_from_curr.shape[:-2] + (3, 3))
    planar[..., :2, :2], planar[..., :2, 2] = bev_prev_from_curr[..., :2, :2], bev_prev_from_curr[..., :2, 3]
    planar[..., 2, 2] = 1.0
    return (norm @ planar @ np.linalg.inv(norm))[..., :2, :].astype(F32)


def invert_rigid(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``[..., 4, 4]`` (float64)."""
    r = np.swapaxes(m[..., :3, :3], -1, -2)
    out = np.zeros_like(m, dtype=F64)
    out[..., :3, :3], out[..., 3, 3] = r, 1.0
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", r, m[..., :3, 3])
    return out
