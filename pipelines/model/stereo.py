"""Short-term temporal stereo at stride 4 against the previous keyframe's cameras (docs/DESIGN.md section 3).

The reference's order of operations (Divadi/SOLOFusion's ``view_transformer_solofusion.py``):
1. hypotheses at stride 16: Gaussian-spaced top-k bins of the mono depth distribution,
   :func:`gaussian_topk`, sorted; or k uniformly spaced bins (k = D: every bin), :func:`uniform_hypotheses`;
   their depths nearest-upsampled to stride 4 (:func:`upsample_nearest`);
2. warp: back-project at each hypothesis' bin centre with the current camera (undoing its image aug),
   move into every previous camera with ``cam_curr -> cam_prev`` (``[B, N, M, 4, 4]``), project
   (applying that camera's image aug): :func:`warp_to_prev` (:func:`pixel_rays` for the first step);
3. group-wise correlation with bilinearly sampled previous matching features, averaged over the
   previous cameras that see the point (zero where none): :func:`stereo_correlation`;
4. a pointwise cost net (1x1x1 convs G -> 16 -> 8 -> 1) -> one score per hypothesis and stride-4 pixel,
   average-pooled to stride 16, then linearly interpolated onto all D bins (zero outside the hypotheses'
   span) and added to the mono logits.

A scene's first frame matches against itself: pass the current frame as previous with
:func:`pipelines.core.transforms.curr2prev_transforms` of identical ego poses (:func:`self_curr2prev`).
Pixel, image-aug and depth-bin conventions are those of :mod:`pipelines.model.splat`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipelines.core.precision import at_least_float32, full_precision
from pipelines.core.transforms import curr2prev_transforms
from pipelines.model.backbone import StereoNeck
from pipelines.model.layers import conv_bn_relu
from pipelines.model.splat import feature_pixels, pixel_rays

MIN_Z = 0.1  # metres: projections closer than this to the previous camera count as unseen
LOG_FLOOR = -1e4  # log-probability floor: log(0) stays comparable, picked bins go to -inf


# ----------------------------------------------------------------------------- hypotheses
def gaussian_topk(log_probs: Tensor, k: int = 7, sigma: float = 2.0, dim: int = -3) -> Tensor:
    """Gaussian-spaced top-k bins (paper appendix): ``[..., D, ...]`` log-probs -> ``[..., k, ...]`` int64 indices.

    Repeat k times: pick ``d_l = argmax``, then ``P(d) *= 1 - exp(-(d - d_l)^2 / (2 sigma^2))``
    (``= 1 - N(d; d_l, sigma) sigma sqrt(2 pi)``), in log space; d in bin units. Indices in pick order
    (the first is the argmax), all distinct (a picked bin goes to -inf); requires ``k <= D``.
    """
    n_bins = log_probs.shape[dim]
    if not 1 <= k <= n_bins:
        raise ValueError(f"gaussian_topk: k = {k} must be in [1, {n_bins}]")
    lp = log_probs.detach().movedim(dim, -1).to(torch.promote_types(log_probs.dtype, torch.float32))
    lp = lp.clamp(min=LOG_FLOOR).contiguous()  # ... x D, a fresh tensor updated in place
    damping = log_damping(n_bins, sigma, lp.device).to(lp.dtype)  # D x D, row = picked bin
    rows = torch.empty_like(lp).view(-1, n_bins)  # reused: no fresh allocation per pick
    picks = []
    for _ in range(k):
        pick = lp.max(-1).indices  # first maximum, like argmax (and faster on CPU)
        lp.add_(torch.index_select(damping, 0, pick.view(-1), out=rows).view_as(lp))
        picks.append(pick)
    return torch.stack(picks, -1).movedim(-1, dim)


def log_damping(n_bins: int, sigma: float, device: torch.device) -> Tensor:
    """``[p, d] = log(1 - exp(-(d - p)^2 / (2 sigma^2)))`` floored at LOG_FLOOR, -inf on the diagonal ``[D, D]``."""
    d = torch.arange(n_bins, device=device, dtype=torch.float64)
    gauss = torch.exp(-(d[None] - d[:, None]) ** 2 / (2 * sigma ** 2))
    table = torch.log1p(-gauss).clamp(min=LOG_FLOOR)
    return table.fill_diagonal_(-math.inf)


def uniform_hypotheses(n_bins: int, k: int, device: torch.device | None = None) -> Tensor:
    """k bins spread evenly over ``[0, n_bins - 1]`` ``[k]`` (k = n_bins: every bin); the ablation's sampling."""
    return torch.linspace(0, n_bins - 1, k, device=device).round().long()


def hypotheses_to_bins(idx: Tensor, scores: Tensor, n_bins: int) -> Tensor:
    """Scores at sorted distinct bins ``[..., k, h, w]`` -> linear interpolation on all bins ``[..., D, h, w]``.

    Bins below the first or above the last hypothesis get 0. Built from
    second differences: the piecewise-linear curve's kinks (and its jumps at both ends of the span) are
    scattered into D slots and integrated twice with cumsum, bins innermost, so the cost is a few passes
    over D, not k x D. The result is a bins-innermost (channels-last) view. Needs k >= 2.
    """
    h, s = idx.movedim(-3, -1), scores.movedim(-3, -1)  # ... x h x w x k
    first, last = s[..., :1], s[..., -1:]
    slopes = s.diff(dim=-1) / h.diff(dim=-1).to(s.dtype)  # ... x (k-1)
    increments = torch.cat([first, slopes], -1)  # first differences right after each knot
    pos = torch.cat([h[..., :1], h[..., :-1] + 1, h[..., -1:] + 1, h[..., -1:] + 2], -1)
    val = torch.cat([first, increments.diff(dim=-1), -(last + slopes[..., -1:]), last], -1)
    val = val * (pos < n_bins)  # kinks past the last bin change nothing inside
    kinks = s.new_zeros(*s.shape[:-1], n_bins).scatter_add_(-1, pos.clamp(max=n_bins - 1), val)
    curve = kinks.cumsum_(-1).cumsum_(-1)
    beyond = torch.arange(n_bins, device=idx.device) > h[..., -1:]  # exact zeros past the span (no rounding drift)
    return curve.masked_fill_(beyond, 0).movedim(-1, -3)


# ----------------------------------------------------------------------------- geometry
def self_curr2prev(sensor2ego: Tensor) -> Tensor:
    """First frame of a scene: the current rig as its own previous frame (no motion) ``[B, N, N, 4, 4]``."""
    eye = torch.eye(4, dtype=torch.float64, device=sensor2ego.device).expand_as(sensor2ego)
    return curr2prev_transforms(eye, sensor2ego, eye, sensor2ego)


def unseen_cameras(curr2prev: Tensor, cameras: Sequence[int]) -> Tensor:
    """``curr2prev [B, N, M, 4, 4]`` with the previous ``cameras`` made unseen: every point lands 1 m behind them
    (z < MIN_Z), so their correlation is masked out (a camera whose image was not read)."""
    if not cameras:
        return curr2prev
    out = curr2prev.clone()
    out[:, :, list(cameras)] = 0.0
    out[:, :, list(cameras), 2, 3], out[:, :, list(cameras), 3, 3] = -1.0, 1.0
    return out


def warp_to_prev(rays: Tensor, depth: Tensor, curr2prev: Tensor, prev_proj: Tensor) -> tuple[Tensor, Tensor]:
    """Current pixels at hypothesis depths -> image coordinates in previous cameras.

    rays ``[..., P, 3]`` (:func:`pixel_rays`), depth ``[..., k, P]`` (metres), curr2prev ``[..., 4, 4]``,
    prev_proj ``[..., 3, 3]`` the previous camera's ``img_aug @ intrinsics`` (pixels of its augmented image;
    prefix :func:`grid_matrix` for ``grid_sample`` coordinates); leading dims broadcast (e.g. ``B, N, 1``
    against ``B, N, M``) -> coordinates ``[..., k, P, 2]`` and previous-camera depth ``[..., k, P]``.
    """
    mat = prev_proj @ curr2prev[..., :3, :3]
    off = (prev_proj @ curr2prev[..., :3, 3:])[..., None, :, 0]  # ... x 1 x 3
    dirs = rays @ mat.transpose(-1, -2)  # ... x P x 3
    q = depth[..., None] * dirs[..., None, :, :] + off[..., None, :, :]  # ... x k x P x 3
    z = q[..., 2]
    return q[..., :2] / z.clamp(min=MIN_Z)[..., None], z


def grid_matrix(image_size: tuple[int, int], device: torch.device | None = None) -> Tensor:
    """Pixels -> ``grid_sample`` coordinates (align_corners=False) as a 3 x 3 affine: ``g = (2 u + 1) / W - 1``."""
    img_h, img_w = image_size
    return torch.tensor([[2 / img_w, 0, 1 / img_w - 1], [0, 2 / img_h, 1 / img_h - 1], [0, 0, 1]], device=device)


@full_precision
def stereo_correlation(curr: Tensor, prev: Tensor, depth: Tensor, intrinsics: Tensor, img_aug: Tensor,
                       *, prev_intrinsics: Tensor, prev_img_aug: Tensor, curr2prev: Tensor,
                       image_size: tuple[int, int], groups: int = 8) -> Tensor:
    """Group-wise correlation of current features with warped previous ones ``[B, N, G, k, h, w]``.

    curr ``[B, N, C, h, w]`` and prev ``[B, M, C, h, w]`` matching features (any stride, same for both),
    depth ``[B, N, k, h, w]`` hypothesis depths (metres), camera tensors ``[B, N|M, 3, 3]``, curr2prev
    ``[B, N, M, 4, 4]``. Correlation of a group = sum over its channels of the product (the reference's); averaged
    over the previous cameras in whose image (and in front of which) the point lies, 0 where there is none.
    Only the (point, previous camera) samples that land inside that camera's image are sampled.
    """
    b, n, c, h, w = curr.shape
    k, p = depth.shape[2], h * w
    rays = pixel_rays(feature_pixels(image_size, (h, w), curr.device), intrinsics, img_aug)  # B x N x P x 3
    prev_proj = grid_matrix(image_size, curr.device) @ prev_img_aug @ prev_intrinsics  # B x M x 3 x 3
    cur = curr.reshape(b, n, c, p).transpose(1, 2).reshape(b, c, n * p)  # B x C x (N P)
    total = curr.new_zeros(b * n * k * p, groups)
    count = curr.new_zeros(b * n * k * p)
    for j in range(prev.shape[1]):  # previous cameras: one vectorised warp + sample + correlation each
        grid, z = warp_to_prev(rays, depth.reshape(b, n, k, p), curr2prev[:, :, j], prev_proj[:, j, None])
        seen = ((grid.abs().amax(-1) <= 1) & (z > MIN_Z)).reshape(b, n * k * p)
        rows, points, slots = _pack(seen)  # the seen samples, packed per batch element
        if rows.numel() == 0:
            continue
        packed = torch.zeros(b, int(slots.max()) + 1, dtype=torch.long, device=curr.device)
        packed[rows, slots] = points  # B x S flat (n, k, p) of each slot; padding slots repeat point 0
        g = grid.reshape(b, n * k * p, 2).gather(1, packed[..., None].expand(-1, -1, 2))  # B x S x 2
        sampled = F.grid_sample(prev[:, j], g[:, None], align_corners=False)[:, :, 0]  # B x C x S
        pix = (packed // (k * p)) * p + packed % p  # flat (n, p) of each slot
        mine = cur.gather(2, pix[:, None].expand(-1, c, -1))  # B x C x S
        corr = (sampled * mine).view(b, groups, c // groups, -1).sum(2)  # B x G x S
        flat = rows * (n * k * p) + points
        total.index_add_(0, flat, corr[rows, :, slots])
        count.index_add_(0, flat, torch.ones_like(flat, dtype=curr.dtype))
    corr = total / count.clamp(min=1)[:, None]  # (B N k P) x G
    return corr.view(b, n, k, h, w, groups).permute(0, 1, 5, 2, 3, 4)


def column_stereo_correlation(curr: Tensor, prev: Tensor, depth: Tensor, rays: Tensor, prev_proj: Tensor,
                              pair_curr: Tensor, pair_prev: Tensor, pair_curr2prev: Tensor, column_pair: Tensor,
                              column_x: Tensor, column_slots: Tensor, *, groups: int = 8) -> Tensor:
    """:func:`stereo_correlation` for batch 1 over a list of (camera pair, pixel column) entries, every sample of
    an entry's column taken and the unseen ones masked out: static ranks and dynamic lengths, the form
    ``sfcli export`` writes. It equals :func:`stereo_correlation` when the entries hold every column in which a
    previous camera can see one of a current camera's points (the host lists them,
    :func:`sfcli_runtime.geometry.stereo_columns`).

    curr ``[1, N, C, h, w]``, prev ``[1, M, C, h, w]``, depth ``[1, N, k, h, w]`` metres, rays ``[1, N, h*w, 3]``
    (:func:`pixel_rays` of the current cameras at this stride), prev_proj ``[1, M, 3, 3]`` (:func:`grid_matrix`
    @ img_aug @ intrinsics of the previous cameras); the pairs: pair_curr / pair_prev ``[Q]`` (int64) and
    pair_curr2prev ``[Q, 4, 4]`` (cam_curr -> cam_prev); the entries: column_pair, column_x ``[L]`` (int64, the
    pair and the column ``0 <= x < w``) and column_slots ``[N*w, J]`` (int64: the entries of current column
    ``n * w + x``, padded with L) -> ``[1, N, G, k, h, w]``. The sums per current column gather the entries
    (no scatter-add).
    """
    _, n, c, h, w = curr.shape
    k = depth.shape[2]
    at = pair_curr.index_select(0, column_pair) * w + column_x  # L: flat (camera, column) of each entry
    source = pair_prev.index_select(0, column_pair)  # L: each entry's previous camera
    ray = take_columns(rays.view(1, n, h, w, 3).movedim(-1, 2), at)  # L x 3 x h
    grid, z = warp_to_prev(ray.transpose(1, 2), take_columns(depth, at), pair_curr2prev.index_select(0, column_pair),
                           prev_proj[0].index_select(0, source))  # L x k x h (x 2)
    seen = ((grid.abs().amax(-1) <= 1) & (z > MIN_Z)).to(curr.dtype)  # L x k x h
    sampled = sample_stacked(prev[0], grid, source)  # C x L x k x h
    mine = take_columns(curr, at).transpose(0, 1)  # C x L x h
    corr = (sampled.view(groups, c // groups, -1, k, h) * mine.reshape(groups, c // groups, -1, 1, h)).sum(1)
    rows = torch.cat([(corr * seen).transpose(0, 1).flatten(1), seen.flatten(1)], 1)  # L x (G k h + k h)
    rows = torch.cat([rows, rows.new_zeros(1, rows.shape[1])])  # entry L: the slots' padding
    total, count = rows[column_slots].sum(1).split([groups * k * h, k * h], 1)  # (N w) x ...
    corr = total.view(n, w, groups, k, h) / count.view(n, w, 1, k, h).clamp(min=1)
    return corr.permute(0, 2, 3, 4, 1)[None]


def take_columns(t: Tensor, at: Tensor) -> Tensor:
    """Columns ``at [L]`` (flat ``camera * w + x``) of ``t [1, N, ..., h, w]`` -> ``[L, ..., h]``."""
    return t[0].movedim(-1, 1).flatten(0, 1).index_select(0, at)


def sample_stacked(prev: Tensor, grid: Tensor, camera: Tensor) -> Tensor:
    """Bilinear samples (zeros outside) of the previous cameras' maps ``[M, C, h, w]`` at ``grid [L, ..., 2]``
    (each row's in ``grid_sample`` coordinates of its ``camera [L]``) -> ``[C, L, ...]``: one ``grid_sample`` over
    the maps stacked one above the other with a zero row under each. A sample inside its camera's image, or up to
    one row outside it, reads only that camera's rows and zeros; one further out may read a neighbour's rows, so
    callers mask the samples outside the image (as :func:`column_stereo_correlation` does)."""
    m, c, h, w = prev.shape
    tall = F.pad(prev, (0, 0, 0, 1)).transpose(0, 1).reshape(1, c, m * (h + 1), w)  # 1 x C x M(h+1) x w
    shift = (2 * (h + 1) * camera).to(grid.dtype).view(-1, *[1] * (grid.dim() - 2))  # L x 1 ...: camera row offsets
    y = ((grid[..., 1] + 1) * h + shift) / (m * (h + 1)) - 1  # the rows in the stack's grid coordinates
    g = torch.stack([grid[..., 0], y], -1).reshape(1, 1, -1, 2)
    return F.grid_sample(tall, g, align_corners=False).view(c, *grid.shape[:-1])


def _pack(mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """True entries of ``mask [B, L]`` -> (row, column, slot within its row) ``[S]`` each, row-major."""
    rows, cols = torch.nonzero(mask, as_tuple=True)
    counts = torch.bincount(rows, minlength=mask.shape[0])
    starts = counts.cumsum(0) - counts
    return rows, cols, torch.arange(rows.numel(), device=mask.device) - starts[rows]


# ----------------------------------------------------------------------------- modules
class PrevFrame(NamedTuple):
    """What stereo needs of the previous keyframe (M cameras)."""

    match: Tensor | None   # B x M x C x H/4 x W/4 matching features (StereoNeck output); None: the frame's own
    intrinsics: Tensor     # B x M x 3 x 3
    img_aug: Tensor        # B x M x 3 x 3
    curr2prev: Tensor      # B x N x M x 4 x 4, cam_curr n -> cam_prev m


class CostHead(nn.Module):
    """The reference's pointwise cost net: 1x1x1 conv-BN-ReLU layers over the correlation volume
    ``[M, G, k, h, w]`` -> one score per hypothesis ``[M, k, h, w]`` (``widths`` the hidden layers, e.g. 16, 8).

    A 1x1x1 conv does not look at neighbours, so the volume runs as a 2D map ``[M, G, k h, w]`` (the same maths,
    and the fast 2D kernels).
    """

    def __init__(self, groups: int = 8, widths: tuple[int, ...] = (16, 8)):
        super().__init__()
        chans = (groups, *widths)
        layers = [conv_bn_relu(chans[i], chans[i + 1], kernel=1) for i in range(len(widths))]
        self.net = nn.Sequential(*layers, nn.Conv2d(chans[-1], 1, 1))

    def forward(self, corr: Tensor) -> Tensor:
        m, g, k, h, w = corr.shape
        return self.net(corr.reshape(m, g, k * h, w)).view(m, k, h, w)


def upsample_nearest(x: Tensor, size: tuple[int, int]) -> Tensor:
    """``[..., h, w]`` -> ``[..., H, W]`` by repeating each cell over its ``H/h x W/w`` block (integer factors)."""
    (h, w), (big_h, big_w) = x.shape[-2:], size
    if big_h % h or big_w % w:
        raise ValueError(f"stereo: stride-4 size {size} is not a whole multiple of the stride-16 size {(h, w)}")
    return x.repeat_interleave(big_h // h, -2).repeat_interleave(big_w // w, -1)


class TemporalStereo(nn.Module):
    """Matching features, hypotheses, correlation, cost net and fusion into the mono depth logits."""

    def __init__(self, in_channels: tuple[int, ...], depths: Tensor, *, channels: int = 64, groups: int = 8,
                 k: int = 7, sigma: float = 2.0, uniform: bool = False, head_widths: tuple[int, ...] = (16, 8)):
        super().__init__()
        if channels % groups or not 2 <= k <= depths.numel():
            raise ValueError(f"stereo: need channels % groups == 0 and 2 <= k <= D, got {channels}, {groups}, {k}")
        self.neck = StereoNeck(in_channels, channels)
        self.head = CostHead(groups, tuple(head_widths))
        self.register_buffer("depths", at_least_float32(depths), persistent=False)
        self.groups, self.k, self.sigma, self.uniform = groups, k, sigma, uniform

    def features(self, feats: list[Tensor]) -> Tensor:
        """Backbone levels (strides 4, 8, 16, 32) ``[M, ...]`` -> matching features ``[M, C, H/4, W/4]``."""
        return self.neck(feats)

    @torch.no_grad()
    def hypotheses(self, mono_logits: Tensor) -> Tensor:
        """Mono logits ``[B, N, D, h16, w16]`` -> ascending hypothesis bins ``[B, N, k, h16, w16]``."""
        b, n, d, h, w = mono_logits.shape
        if self.uniform:
            idx = uniform_hypotheses(d, self.k, mono_logits.device).view(1, 1, -1, 1, 1)
            return idx.expand(b, n, self.k, h, w)
        log_probs = mono_logits.float().log_softmax(2)
        return gaussian_topk(log_probs, self.k, self.sigma, dim=2).sort(dim=2).values

    def fuse(self, mono_logits: Tensor, idx: Tensor, scores: Tensor) -> Tensor:
        """Scores per hypothesis at stride 4 ``[B, N, k, h4, w4]`` -> pooled to stride 16, interpolated onto the
        D bins between hypotheses ``idx [B, N, k, h16, w16]`` and added to ``mono_logits [B, N, D, h16, w16]``."""
        b, n, d, h16, w16 = mono_logits.shape
        h4, w4 = scores.shape[-2:]
        pooled = F.avg_pool2d(scores.flatten(0, 1), (h4 // h16, w4 // w16)).view(b, n, self.k, h16, w16)
        return mono_logits + hypotheses_to_bins(idx, pooled, d)

    def forward(self, mono_logits: Tensor, curr: Tensor, intrinsics: Tensor, img_aug: Tensor, prev: PrevFrame,
                image_size: tuple[int, int]) -> Tensor:
        """Stereo-refined depth logits ``[B, N, D, h16, w16]``.

        mono_logits ``[B, N, D, h16, w16]``, curr matching features ``[B, N, C, h4, w4]``, current cameras
        ``[B, N, 3, 3]``, image_size (H, W) of the augmented images.
        """
        idx = self.hypotheses(mono_logits)  # B x N x k x h16 x w16
        depth = upsample_nearest(self.depths[idx], curr.shape[-2:])  # B x N x k x h4 x w4
        corr = stereo_correlation(curr, prev.match, depth, intrinsics, img_aug,
                                  prev_intrinsics=prev.intrinsics, prev_img_aug=prev.img_aug, curr2prev=prev.curr2prev,
                                  image_size=image_size, groups=self.groups)  # B x N x G x k x h4 x w4
        scores = self.head(corr.flatten(0, 1)).view_as(depth)  # B x N x k x h4 x w4
        return self.fuse(mono_logits, idx, scores)
