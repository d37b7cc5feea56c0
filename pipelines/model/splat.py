"""Lift-splat: camera pixels x depth bins -> BEV cells, summed, without materialising the frustum.

Conventions:
- images are the *augmented* images the network sees; ``img_aug`` (3 x 3, affine) maps a pixel of the
  original camera image to the augmented one (resize / crop / flip / rotate); ``intrinsics`` are the
  original camera's;
- pixel centres sit at integer coordinates; feature pixel ``j`` of a stride-``s`` map is image pixel
  ``(j + 0.5) * s - 0.5`` (the convention of :func:`pipelines.core.geometry.scale_intrinsic`);
- depth is the camera z coordinate; bin ``i`` covers ``[min + i step, min + (i + 1) step)``, centre
  ``min + (i + 0.5) step`` (:func:`depth_bin_centres`);
- BEV cells follow :class:`pipelines.core.geometry.BevGrid`: column ``floor((x - x_min) / cell)``, row
  ``floor((y - y_min) / cell)``, output ``[B, C, ny, nx]``.

The fast path (BEVPool-v2 idea) precomputes, once per camera geometry, the cell of every frustum point
(:func:`plan_splat`); per forward the depth probabilities of a pixel's bins that share a cell are summed
into one entry of a sparse (cells x pixels) matrix ``S`` and the BEV map is ``S @ context``. The
backward is explicit: ``grad_context = S^T @ grad``, ``grad_S = (grad @ context^T)`` sampled on ``S``'s
pattern. No ``points x C`` tensor is ever built. :func:`splat_naive` is the materialising oracle.
"""
from __future__ import annotations

import functools
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import torch
from torch import Tensor

from pipelines.core.geometry import BevGrid
from pipelines.core.precision import at_least_float32, full_precision


# ----------------------------------------------------------------------------- depth bins
def depth_bin_centres(depth_min: float, depth_max: float, step: float, device: torch.device | None = None) -> Tensor:
    """Centres of the depth bins ``[D]`` (metres): ``depth_min + (i + 0.5) * step``."""
    n = int(round((depth_max - depth_min) / step))
    return depth_min + (torch.arange(n, device=device, dtype=torch.float32) + 0.5) * step


def depth_bin_index(depth: Tensor, depth_min: float, depth_max: float, step: float) -> Tensor:
    """Depths ``[...]`` (metres) -> bin index ``[...]`` (int64), -1 outside ``[depth_min, depth_max)``."""
    n = int(round((depth_max - depth_min) / step))
    idx = torch.floor((depth - depth_min) / step).long()
    return torch.where((idx >= 0) & (idx < n), idx, torch.full_like(idx, -1))


# ----------------------------------------------------------------------------- lift
def feature_pixels(image_size: tuple[int, int], feat_size: tuple[int, int],
                   device: torch.device | None = None) -> Tensor:
    """Image-pixel coordinates ``[h * w, 2]`` (u, v; row-major) of a feature map's pixel centres (default dtype)."""
    (img_h, img_w), (h, w) = image_size, feat_size
    u = (torch.arange(w, device=device, dtype=torch.get_default_dtype()) + 0.5) * (img_w / w) - 0.5
    v = (torch.arange(h, device=device, dtype=torch.get_default_dtype()) + 0.5) * (img_h / h) - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], -1).reshape(-1, 2)


def pixel_rays(uv: Tensor, intrinsics: Tensor, img_aug: Tensor) -> Tensor:
    """Augmented-image pixels ``[P, 2]`` -> camera-frame rays with z = 1, ``[B, N, P, 3]``.

    ``ray = K^-1 A^-1 [u, v, 1]`` with ``K`` = intrinsics ``[B, N, 3, 3]`` and ``A`` = img_aug ``[B, N, 3, 3]``;
    a point at depth ``d`` on the pixel is ``d * ray``. Computed in float64, returned in the default dtype.
    """
    homog = torch.cat([uv, torch.ones_like(uv[:, :1])], -1)  # P x 3
    back = torch.linalg.inv(img_aug.double() @ intrinsics.double()).to(torch.get_default_dtype())  # B x N x 3 x 3
    return torch.einsum("bnij,pj->bnpi", back, homog.to(back))


def frustum_points(cam2bev: Tensor, intrinsics: Tensor, img_aug: Tensor, image_size: tuple[int, int],
                   feat_size: tuple[int, int], depths: Tensor) -> Tensor:
    """BEV-frame positions of every (camera, depth bin, feature pixel): ``[B, N, D, h, w, 3]`` metres.

    Only 3 floats per point: this is the geometry, not the C-channel frustum.
    """
    rays = pixel_rays(feature_pixels(image_size, feat_size, cam2bev.device), intrinsics, img_aug)  # B x N x P x 3
    rot, trans = cam2bev[..., :3, :3].to(rays), cam2bev[..., :3, 3].to(rays)
    rays_bev = torch.einsum("bnij,bnpj->bnpi", rot, rays)  # B x N x P x 3
    pts = depths.to(rays)[None, None, :, None, None] * rays_bev[:, :, None] + trans[:, :, None, None]  # B N D P 3
    return pts.view(*pts.shape[:3], *feat_size, 3)


def bev_cells(points: Tensor, grid: BevGrid, z_range: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """BEV-frame points ``[..., 3]`` -> flat cell ``row * nx + col`` ``[...]`` (int64) and a kept mask ``[...]``.

    Kept: inside the grid and ``z_range[0] <= z < z_range[1]``.
    """
    col = torch.floor((points[..., 0] - grid.x_min) / grid.cell).long()
    row = torch.floor((points[..., 1] - grid.y_min) / grid.cell).long()
    z = points[..., 2]
    kept = (col >= 0) & (col < grid.nx) & (row >= 0) & (row < grid.ny) & (z >= z_range[0]) & (z < z_range[1])
    return row * grid.nx + col, kept


# ----------------------------------------------------------------------------- splat plan
@dataclass(frozen=True)
class SplatPlan:
    """Precomputed frustum -> BEV ranks for one batch geometry (BEVPool-v2 "rank" tensors).

    Kept frustum points are sorted by (cell, pixel); points of one pixel that share a cell form a *pair*,
    one entry of the sparse ``cells x pixels`` matrix. The transposed layout (``pixels x cells``, for the
    backward only) is built on first use and kept.
    """

    point_depth: Tensor    # [P] flat index of each kept point into depth probs [B, N, D, h, w]
    point_pair: Tensor     # [P] index of the point's (cell, pixel) pair, non-decreasing
    crow: Tensor           # [cells + 1] CSR row pointers of S (rows = B * ny * nx cells)
    col: Tensor            # [U] pixel of each pair (flat into [B, N, h, w])
    rows: Tensor           # [U] cell of each pair (non-decreasing)
    n_cells: int
    n_pixels: int
    bev_shape: tuple[int, int, int]   # (B, ny, nx)

    @functools.cached_property
    def transposed(self) -> tuple[Tensor, Tensor, Tensor]:
        """``S^T`` in CSR: row pointers ``[pixels + 1]``, cell ``[U]`` and pair index ``[U]`` of each entry."""
        _, perm_t = torch.sort(self.col * self.n_cells + self.rows)
        return _csr_pointers(self.col[perm_t], self.n_pixels), self.rows[perm_t], perm_t


def _csr_pointers(rows: Tensor, n_rows: int) -> Tensor:
    """Sorted row ids ``[U]`` -> CSR row pointers ``[n_rows + 1]``."""
    counts = torch.bincount(rows, minlength=n_rows)
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def plan_splat(cam2bev: Tensor, intrinsics: Tensor, img_aug: Tensor, *, image_size: tuple[int, int],
               feat_size: tuple[int, int], depths: Tensor, grid: BevGrid, z_range: tuple[float, float]) -> SplatPlan:
    """Ranks for :func:`splat` from the batch geometry (cam2bev / intrinsics / img_aug ``[B, N, ...]``)."""
    pts = frustum_points(cam2bev, intrinsics, img_aug, image_size, feat_size, depths)  # B x N x D x h x w x 3
    b, n, d, h, w, _ = pts.shape
    cell, kept = bev_cells(pts, grid, z_range)
    cells_per_map, n_pixels = grid.ny * grid.nx, b * n * h * w
    point_depth = torch.nonzero(kept.reshape(-1)).squeeze(1)  # flat (b, n, d, i, j) of kept points
    camera, pix_in_cam = point_depth // (d * h * w), point_depth % (h * w)
    cell = cell.reshape(-1)[point_depth] + (camera // n) * cells_per_map
    key, order = torch.sort(cell * n_pixels + camera * (h * w) + pix_in_cam)
    pair_key, point_pair = torch.unique_consecutive(key, return_inverse=True)
    rows, cols = pair_key // n_pixels, pair_key % n_pixels
    return SplatPlan(point_depth=point_depth[order], point_pair=point_pair, crow=_csr_pointers(rows, b * cells_per_map),
                     col=cols, rows=rows, n_cells=b * cells_per_map, n_pixels=n_pixels,
                     bev_shape=(b, grid.ny, grid.nx))


def geometry_key(*arrays: Tensor, **sizes: object) -> tuple:
    """Hashable, exact key of a splat geometry: the bytes of each tensor (with its dtype, shape and device) and the
    sizes, bins and grid."""
    parts = tuple((str(a.dtype), tuple(a.shape), str(a.device), a.detach().cpu().numpy().tobytes()) for a in arrays)
    return parts + tuple(sorted((k, repr(v)) for k, v in sizes.items()))


class SplatPlanCache:
    """:func:`plan_splat`, remembered: the last ``size`` plans, keyed exactly on (cam2bev, intrinsics, image
    transform, image and feature size, depth bins, grid, z range); a plan is rebuilt only for a geometry not seen.

    ``hits`` / ``misses`` count the calls. Exact: a geometry differing in any bit gets its own plan.
    """

    def __init__(self, size: int = 4):
        self.size, self.hits, self.misses = size, 0, 0
        self._plans: OrderedDict[tuple, SplatPlan] = OrderedDict()

    def __call__(self, cam2bev: Tensor, intrinsics: Tensor, img_aug: Tensor, *, image_size: tuple[int, int],
                 feat_size: tuple[int, int], depths: Tensor, grid: BevGrid,
                 z_range: tuple[float, float]) -> SplatPlan:
        """The plan of :func:`plan_splat` for this geometry (``[B, N, ...]`` inputs), from the cache when seen."""
        key = geometry_key(cam2bev, intrinsics, img_aug, depths, image_size=tuple(image_size),
                           feat_size=tuple(feat_size), grid=grid, z_range=tuple(z_range))
        if key in self._plans:
            self.hits += 1
            self._plans.move_to_end(key)
            return self._plans[key]
        self.misses += 1
        self._plans[key] = plan_splat(cam2bev, intrinsics, img_aug, image_size=image_size, feat_size=feat_size,
                                      depths=depths, grid=grid, z_range=z_range)
        while len(self._plans) > self.size:
            self._plans.popitem(last=False)
        return self._plans[key]


# ----------------------------------------------------------------------------- splat
def _csr(crow: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, values, size=shape, check_invariants=False)


class _SparseSplat(torch.autograd.Function):
    """``bev = S(depth) @ context`` with ``S[cell, pixel] = sum of the pixel's depth probs in that cell``."""

    @staticmethod
    def forward(ctx, depth_flat: Tensor, context_flat: Tensor, plan: SplatPlan) -> Tensor:  # cells x C
        pair_vals = depth_flat.new_zeros(plan.col.numel()).index_add_(0, plan.point_pair, depth_flat[plan.point_depth])
        ctx.save_for_backward(pair_vals, context_flat)
        ctx.plan, ctx.depth_numel = plan, depth_flat.numel()
        return _csr(plan.crow, plan.col, pair_vals, (plan.n_cells, plan.n_pixels)) @ context_flat

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
        pair_vals, context_flat = ctx.saved_tensors
        plan: SplatPlan = ctx.plan
        grad_out = grad_out.contiguous()
        grad_depth = grad_context = None
        if ctx.needs_input_grad[1]:
            crow_t, col_t, perm_t = plan.transposed
            s_t = _csr(crow_t, col_t, pair_vals[perm_t], (plan.n_pixels, plan.n_cells))
            grad_context = s_t @ grad_out
        if ctx.needs_input_grad[0]:
            pattern = _csr(plan.crow, plan.col, torch.ones_like(pair_vals), (plan.n_cells, plan.n_pixels))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                grad_pairs = torch.sparse.sampled_addmm(pattern, grad_out, context_flat.t(), beta=0.0).values()
            grad_depth = grad_out.new_zeros(ctx.depth_numel)
            grad_depth[plan.point_depth] = grad_pairs[plan.point_pair]
        return grad_depth, grad_context, None


@full_precision
def splat(depth_probs: Tensor, context: Tensor, plan: SplatPlan) -> Tensor:
    """Sum-pool depth x context into BEV: depth ``[B, N, D, h, w]``, context ``[B, N, C, h, w]`` -> ``[B, C, ny, nx]``.

    Differentiable in both inputs; memory ~ (pairs + pixels x C + cells x C), never points x C.
    """
    b, ny, nx = plan.bev_shape
    c = context.shape[2]
    context_flat = at_least_float32(context).permute(0, 1, 3, 4, 2).reshape(-1, c)  # (B N h w) x C
    bev = _SparseSplat.apply(depth_probs.to(context_flat.dtype).reshape(-1), context_flat, plan)  # (B ny nx) x C
    return bev.view(b, ny, nx, c).permute(0, 3, 1, 2).contiguous()


def splat_segments(depth_probs: Tensor, context: Tensor, point_depth: Tensor, pair_end: Tensor, pair_pixel: Tensor,
                   cell_ptr: Tensor, *, bev_shape: tuple[int, int, int]) -> Tensor:
    """:func:`splat` from the plan's index tensors by segment sums (``sfcli export``'s form): the points' depth
    probabilities summed per pair and the pairs' weighted context summed per cell, each as differences of a
    float64 running sum at the segments' ends. Only gathers and cumulative sums: a graph runs it the same way on any
    number of threads (a scatter-add with repeated indices races in ONNX Runtime's parallel kernel).

    depth ``[B, N, D, h, w]``, context ``[B, N, C, h, w]``, point_depth ``[P]`` (sorted by pair), pair_end ``[U]``
    (each pair's end in that order), pair_pixel ``[U]``, cell_ptr ``[B ny nx + 1]`` (each cell's first pair; CSR)
    -> ``[B, C, ny, nx]``.
    """
    b, ny, nx = bev_shape
    c = context.shape[2]
    depth_flat = at_least_float32(depth_probs).reshape(-1)
    context_flat = at_least_float32(context).permute(0, 1, 3, 4, 2).reshape(-1, c)  # (B N h w) x C
    pair_vals = segment_sums(depth_flat[point_depth][:, None], torch.cat([pair_end.new_zeros(1), pair_end]))  # U x 1
    bev = segment_sums(pair_vals * context_flat[pair_pixel], cell_ptr)  # (B ny nx) x C
    return bev.view(b, ny, nx, c).permute(0, 3, 1, 2)


def segment_sums(values: Tensor, bounds: Tensor) -> Tensor:
    """Sums of the consecutive row segments ``[bounds[i], bounds[i + 1])`` of ``values [L, C]`` -> ``[S, C]`` (in
    ``values``' dtype; accumulated in float64, so the differences keep float32's precision)."""
    running = torch.cat([values.new_zeros(1, values.shape[1], dtype=torch.float64), values.double().cumsum(0)])
    return (running[bounds[1:]] - running[bounds[:-1]]).to(values.dtype)


def splat_naive(depth_probs: Tensor, context: Tensor, cam2bev: Tensor, intrinsics: Tensor, img_aug: Tensor,
                *, image_size: tuple[int, int], depths: Tensor, grid: BevGrid, z_range: tuple[float, float]) -> Tensor:
    """Oracle for :func:`splat`: materialise the ``B x N x D x h x w x C`` frustum and ``index_add_`` it."""
    b, n, d, h, w = depth_probs.shape
    c = context.shape[2]
    pts = frustum_points(cam2bev, intrinsics, img_aug, image_size, (h, w), depths)
    cell, kept = bev_cells(pts, grid, z_range)  # B x N x D x h x w
    cell = cell + torch.arange(b, device=cell.device).view(b, 1, 1, 1, 1) * (grid.ny * grid.nx)
    ctx = at_least_float32(context).permute(0, 1, 3, 4, 2)[:, :, None]  # B x N x 1 x h x w x C
    frustum = at_least_float32(depth_probs)[..., None] * ctx  # B N D h w C
    bev = frustum.new_zeros(b * grid.ny * grid.nx, c).index_add(0, cell[kept], frustum[kept])
    return bev.view(b, grid.ny, grid.nx, c).permute(0, 3, 1, 2).contiguous()
