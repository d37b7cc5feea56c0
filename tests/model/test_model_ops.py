"""Model building blocks: backbone, depth net, temporal stereo, lift-splat (docs/DESIGN.md section 3)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from conftest import project_points
from oracles import cell_index
from pipelines.core.config import ModelConfig
from pipelines.core.contract import StageError
from pipelines.core.geometry import (
    BevGrid,
    apply_transform,
    invert_transform,
    make_transform,
    rot_z,
)
from pipelines.core.transforms import curr2prev_transforms
from pipelines.core.vocabulary import CAMERA_LAYOUT
from pipelines.data.rig import rig_inputs
from pipelines.model.backbone import ResNet, load_backbone_weights
from pipelines.model.depthnet import DepthEncoder
from pipelines.model.splat import (
    SplatPlanCache,
    bev_cells,
    depth_bin_centres,
    depth_bin_index,
    feature_pixels,
    frustum_points,
    pixel_rays,
    plan_splat,
    splat,
    splat_naive,
)
from pipelines.model.stereo import (
    CostHead,
    PrevFrame,
    TemporalStereo,
    gaussian_topk,
    grid_matrix,
    hypotheses_to_bins,
    self_curr2prev,
    stereo_correlation,
    uniform_hypotheses,
    upsample_nearest,
    warp_to_prev,
)

CAMERAS = sum(CAMERA_LAYOUT, ())  # front row first


def rig(image_size: tuple[int, int], n: int = 6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`pipelines.data.rig.rig_inputs` of the first ``n`` cameras, float32 with a batch of one: intrinsics
    ``[1, n, 3, 3]``, sensor2ego ``[1, n, 4, 4]`` and the test-time image aug ``[1, n, 3, 3]``."""
    return tuple(torch.tensor(a, dtype=torch.float32)[None] for a in rig_inputs(image_size, CAMERAS[:n]))


# ----------------------------------------------------------------------------- whole path, paper sizes
def test_paper_config_forward_shapes():
    """ResNet-50, 256 x 704, 6 cameras, 112 bins, 80 channels, k = 7, 128 x 128 BEV: one CPU forward."""
    torch.manual_seed(0)
    cfg = ModelConfig()
    k, s2e, aug = rig((256, 704))
    enc = DepthEncoder(cfg).eval()
    with torch.no_grad():
        out = enc(torch.randn(1, 6, 3, 256, 704), k, s2e, aug)  # first frame: matches against itself
        plan = plan_splat(s2e, k, aug, image_size=(256, 704), feat_size=(16, 44), depths=enc.depths, grid=BevGrid(),
                          z_range=(cfg.z_min, cfg.z_max))
        bev = splat(out.depth_logits.softmax(2), out.context, plan)
    assert cfg.depth_bins == 112 and enc.depths.shape == (112,)
    assert out.depth_logits.shape == (1, 6, 112, 16, 44)
    assert out.context.shape == (1, 6, 80, 16, 44)
    assert out.match.shape == (1, 6, 64, 64, 176)
    assert torch.allclose(out.match.norm(dim=2), torch.ones(1), atol=1e-4)
    assert bev.shape == (1, 80, 128, 128)
    assert torch.isfinite(out.depth_logits).all() and torch.isfinite(bev).all()


def test_encoder_stereo_small_backward():
    """Tiny config, real previous frame with motion: stereo changes the logits, gradients reach its head."""
    torch.manual_seed(0)
    cfg = ModelConfig(backbone_depth=18, backbone_base=8, neck_level_channels=4,
                      depth_channels=16, depth_blocks=1, context_channels=4, stereo_channels=16)
    k, s2e, aug = rig((64, 128), n=2)
    enc = DepthEncoder(cfg)
    motion = torch.tensor(make_transform([2.0, 0.1, 0.0], rot_z(0.05)), dtype=torch.float32)
    e2g_curr = motion.expand(1, 2, 4, 4)
    e2g_prev = torch.eye(4).expand(1, 2, 4, 4)
    with torch.no_grad():
        prev_match = enc.matching_features(torch.randn(1, 2, 3, 64, 128))
    prev = PrevFrame(prev_match, k, aug, curr2prev_transforms(e2g_curr, s2e, e2g_prev, s2e))
    images = torch.randn(1, 2, 3, 64, 128)
    out = enc(images, k, s2e, aug, prev)
    mono = DepthEncoder(dataclasses.replace(cfg, stereo=False))
    mono.load_state_dict(enc.state_dict(), strict=False)
    with torch.no_grad():
        mono_logits = mono(images, k, s2e, aug).depth_logits
    out.depth_logits.sum().backward()
    assert out.depth_logits.shape == (1, 2, 112, 4, 8) and out.match.shape == (1, 2, 16, 16, 32)
    assert mono.stereo is None and (out.depth_logits - mono_logits).abs().max() > 1e-3
    assert torch.allclose(out.mono_logits, mono_logits, atol=1e-5)
    assert enc.stereo.head.net[-1].weight.grad.abs().sum() > 0
    assert enc.stereo.neck.levels[0][0].weight.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- depth bins
def test_depth_bins():
    centres = depth_bin_centres(2.0, 58.0, 0.5)
    assert centres.shape == (112,) and centres[0] == 2.25 and centres[-1] == 57.75
    idx = depth_bin_index(torch.tensor([1.99, 2.0, 2.49, 2.5, 57.99, 58.0]), 2.0, 58.0, 0.5)
    assert idx.tolist() == [-1, 0, 0, 1, 111, -1]
    assert (depth_bin_index(centres, 2.0, 58.0, 0.5) == torch.arange(112)).all()


# ----------------------------------------------------------------------------- gaussian top-k
def appendix_topk(probs: np.ndarray, k: int, sigma: float) -> list[int]:
    """The appendix formula, literally: P_{l+1}(d) = P_l(d) (1 - pdf_N(d_l, sigma)(d) sigma sqrt(2 pi))."""
    p = probs.astype(np.float64).copy()
    d = np.arange(len(p), dtype=np.float64)
    picks = []
    for _ in range(k):
        dl = int(np.argmax(p))
        picks.append(dl)
        pdf = np.exp(-(d - dl) ** 2 / (2 * sigma ** 2)) / (sigma * np.sqrt(2 * np.pi))
        p = p * (1 - pdf * sigma * np.sqrt(2 * np.pi))
    return picks


@pytest.mark.parametrize("sigma", [0.7, 2.0, 5.0])
def test_gaussian_topk_matches_appendix(sigma):
    torch.manual_seed(1)
    logits = torch.randn(2, 3, 40, 5, 4, dtype=torch.float64) * 3  # B x N x D x h x w
    log_probs = logits.log_softmax(2)
    idx = gaussian_topk(log_probs, k=7, sigma=sigma, dim=2)
    assert idx.shape == (2, 3, 7, 5, 4)
    probs = log_probs.exp().numpy()
    for b, n, i, j in np.ndindex(2, 3, 5, 4):
        assert idx[b, n, :, i, j].tolist() == appendix_topk(probs[b, n, :, i, j], 7, sigma)
    assert (idx[:, :, 0] == log_probs.argmax(2)).all()
    srt = idx.sort(2).values
    assert (srt[:, :, 1:] != srt[:, :, :-1]).all()  # k distinct bins everywhere


def test_gaussian_topk_explores_and_stays_distinct():
    """A broad peak: plain top-k would take the peak's neighbours, Gaussian spacing spreads out."""
    lp = -((torch.arange(30.0) - 10.3) ** 2) / 50
    assert sorted(torch.topk(lp, 3).indices.tolist()) == [9, 10, 11]
    spread = gaussian_topk(lp, k=3, sigma=2.0, dim=0)
    assert spread[0] == 10 and (spread[1:] - 10).abs().min() >= 3
    idx = gaussian_topk(lp, k=30, sigma=2.0, dim=0)
    assert sorted(idx.tolist()) == list(range(30))
    with pytest.raises(ValueError):
        gaussian_topk(lp, k=31, dim=0)


def test_hypotheses_to_bins_interpolates():
    idx = torch.tensor([2, 5, 9]).view(3, 1, 1)
    scores = torch.tensor([1.0, 3.0, -1.0]).view(3, 1, 1)
    out = hypotheses_to_bins(idx, scores, 12).flatten()
    expect = torch.tensor([0, 0, 1, 5 / 3, 7 / 3, 3, 2, 1, 0, -1, 0, 0])
    assert torch.allclose(out, expect, atol=1e-6)
    rng = np.random.default_rng(0)
    knots = np.stack([np.sort(rng.choice(40, 5, replace=False)) for _ in range(30)])  # 30 pixels x k = 5
    values = rng.normal(size=(30, 5)) * 10
    as_map = lambda a: torch.tensor(a.T.reshape(5, 5, 6))  # noqa: E731  (k x h x w)
    out = hypotheses_to_bins(as_map(knots), as_map(values).float(), 40).reshape(40, 30).T.numpy()
    bins = np.arange(40)
    for kn, v, got in zip(knots, values, out):
        expect = np.where((bins >= kn[0]) & (bins <= kn[-1]), np.interp(bins, kn, v), 0.0)
        assert np.allclose(got, expect, atol=1e-4)
        assert (got[(bins < kn[0]) | (bins > kn[-1])] == 0).all()
    assert (uniform_hypotheses(112, 112) == torch.arange(112)).all()
    assert uniform_hypotheses(112, 7).tolist() == [0, 18, 37, 56, 74, 92, 111]


# ----------------------------------------------------------------------------- the reference's stereo order
def test_cost_head_equals_the_references_pointwise_3d_net():
    """:class:`CostHead` runs its 1x1x1 convs as 2D ones over ``k h x w``: the same as Conv3d + BatchNorm3d layers
    (the reference's ConvModules) carrying its weights, forward and backward, in training mode."""
    torch.manual_seed(0)
    head = CostHead(8, (16, 8)).train()
    convs = [m for m in head.modules() if isinstance(m, torch.nn.Conv2d)]
    oracle = torch.nn.Sequential(
        torch.nn.Conv3d(8, 16, 1, bias=False), torch.nn.BatchNorm3d(16), torch.nn.ReLU(),
        torch.nn.Conv3d(16, 8, 1, bias=False), torch.nn.BatchNorm3d(8), torch.nn.ReLU(), torch.nn.Conv3d(8, 1, 1))
    with torch.no_grad():
        for mine, ref in zip(convs, [m for m in oracle if isinstance(m, torch.nn.Conv3d)]):
            ref.weight.copy_(mine.weight[..., None])
            if mine.bias is not None:
                ref.bias.copy_(mine.bias)
    corr = torch.randn(3, 8, 7, 5, 6, requires_grad=True)
    out, ref = head(corr), oracle(corr).squeeze(1)
    assert out.shape == (3, 7, 5, 6) and torch.allclose(out, ref, atol=1e-5)
    g_out, = torch.autograd.grad(out.square().sum(), corr)
    g_ref, = torch.autograd.grad(ref.square().sum(), corr)
    assert torch.allclose(g_out, g_ref, atol=1e-5)


def test_hypotheses_are_picked_at_stride_16_and_repeated_over_each_block():
    torch.manual_seed(0)
    stereo = TemporalStereo((4, 8, 16), depth_bin_centres(2.0, 58.0, 0.5), channels=8, groups=4, k=5)
    mono = torch.randn(2, 3, 112, 4, 6)
    idx = stereo.hypotheses(mono)
    expect = gaussian_topk(mono.log_softmax(2), 5, 2.0, dim=2).sort(dim=2).values
    assert idx.shape == (2, 3, 5, 4, 6) and torch.equal(idx, expect)
    depth = upsample_nearest(stereo.depths[idx], (16, 24))
    nearest = torch.nn.functional.interpolate(stereo.depths[idx].flatten(0, 1), size=(16, 24), mode="nearest")
    assert torch.equal(depth, nearest.view(2, 3, 5, 16, 24))
    with pytest.raises(ValueError, match="whole multiple"):
        upsample_nearest(idx.float(), (15, 24))


def test_pooling_the_scores_first_equals_interpolating_every_stride_4_pixel_then_pooling():
    """With the hypotheses shared by each 4 x 4 block (the reference), pool-then-interpolate is the cheap order of
    the earlier interpolate-at-stride-4-then-pool: the same logits."""
    torch.manual_seed(1)
    stereo = TemporalStereo((4, 8, 16), depth_bin_centres(2.0, 58.0, 0.5), channels=8, groups=4, k=5)
    mono = torch.randn(1, 2, 112, 3, 5)
    idx = stereo.hypotheses(mono)  # 1 x 2 x 5 x 3 x 5
    scores = torch.randn(1, 2, 5, 12, 20)
    fused = stereo.fuse(mono, idx, scores)
    per_pixel = hypotheses_to_bins(upsample_nearest(idx, (12, 20)), scores, 112)  # 1 x 2 x D x 12 x 20
    oracle = mono + torch.nn.functional.avg_pool2d(per_pixel.flatten(0, 1), 4).view_as(mono)
    assert torch.allclose(fused, oracle, atol=1e-5)


# ----------------------------------------------------------------------------- warping
def test_curr2prev_transforms_formula():
    rng = np.random.default_rng(0)
    mats = [make_transform(rng.normal(size=3) * 10, rng.normal(size=4)) for _ in range(4)]
    e2g_c, s2e_c, e2g_p, s2e_p = (torch.tensor(m)[None, None] for m in mats)
    got = curr2prev_transforms(e2g_c, s2e_c, e2g_p, s2e_p)[0, 0, 0].double()
    expect = invert_transform(mats[2] @ mats[3]) @ mats[0] @ mats[1]
    assert np.allclose(got.numpy(), expect, atol=1e-5)
    _, s2e, _ = rig((64, 176), n=3)
    own = self_curr2prev(s2e)[0]
    assert np.allclose(own[[0, 1, 2], [0, 1, 2]].numpy(), np.eye(4), atol=1e-6)
    assert np.allclose(own[0, 1].numpy(), invert_transform(s2e[0, 1].double().numpy()) @ s2e[0, 0].double().numpy(),
                       atol=1e-5)


def test_warp_lands_on_projection_in_previous_camera():
    """Point at known depth in the current camera -> its projection in the previous one (rotation,
    translation, and rotating / flipping / cropping image augs on both sides)."""
    rng = np.random.default_rng(3)
    k_curr = np.array([[800.0, 0, 640], [0, 790, 360], [0, 0, 1]])
    k_prev = np.array([[700.0, 0, 600], [0, 710, 380], [0, 0, 1]])
    a, c = np.cos(0.1), np.sin(0.1)
    aug_curr = np.array([[0.5 * a, -0.5 * c, -20.0], [0.5 * c, 0.5 * a, -60.0], [0, 0, 1]])
    aug_prev = np.array([[-0.45, 0, 700.0], [0, 0.45, -40.0], [0, 0, 1]])  # flip + resize + crop
    curr2prev = make_transform([0.7, -0.2, -3.1], [0.98, 0.05, -0.12, 0.1])
    depths = rng.uniform(4, 40, size=(2, 5))  # per current camera: 5 points
    pix_orig = rng.uniform([100, 100], [1100, 600], size=(5, 2))
    pts = depths[..., None] * (np.linalg.inv(k_curr) @ np.c_[pix_orig, np.ones(5)].T).T  # 2 x 5 x 3
    uv_curr = pix_orig @ aug_curr[:2, :2].T + aug_curr[:2, 2]
    uv_prev_expect, z_expect = project_points(k_prev, apply_transform(curr2prev, pts))
    uv_prev_expect = uv_prev_expect @ aug_prev[:2, :2].T + aug_prev[:2, 2]

    as_t = lambda x, *lead: torch.tensor(x, dtype=torch.float32).expand(*lead, *np.shape(x))  # noqa: E731
    rays = pixel_rays(as_t(uv_curr), as_t(k_curr, 1, 2), as_t(aug_curr, 1, 2))  # 1 x 2 x 5 x 3 (two cameras)
    assert np.allclose((rays[0] * as_t(depths)[..., None]).numpy(), pts, atol=1e-3)
    uv, z = warp_to_prev(rays, as_t(depths)[None, :, None], as_t(curr2prev, 1, 2), as_t(aug_prev @ k_prev, 1))
    assert uv.shape == (1, 2, 1, 5, 2)
    assert np.allclose(uv[0, :, 0].numpy(), uv_prev_expect, atol=2e-3)
    assert np.allclose(z[0, :, 0].numpy(), z_expect, atol=1e-3)


# ----------------------------------------------------------------------------- stereo on a rendered plane
def render_plane(centre: np.ndarray, k: np.ndarray, size: tuple[int, int], plane_z: float) -> np.ndarray:
    """Camera at ``centre`` (axes of the current camera) looking at the textured plane Z = plane_z -> H x W.

    Texture: uniform noise on a 0.15 m lattice over the plane, bilinearly interpolated.
    """
    h, w = size
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    reach = plane_z - centre[2]
    gx = (centre[0] + reach * (u - k[0, 2]) / k[0, 0]) / 0.15 + 100  # lattice coordinates
    gy = (centre[1] + reach * (v - k[1, 2]) / k[1, 1]) / 0.15 + 100
    lattice = np.random.default_rng(7).uniform(-1, 1, size=(200, 200))
    x0, y0 = np.floor(gx).astype(int), np.floor(gy).astype(int)
    fx, fy = gx - x0, gy - y0
    tex = (lattice[y0, x0] * (1 - fx) * (1 - fy) + lattice[y0, x0 + 1] * fx * (1 - fy)
           + lattice[y0 + 1, x0] * (1 - fx) * fy + lattice[y0 + 1, x0 + 1] * fx * fy)
    return tex.astype(np.float32)


def patch_features(image: np.ndarray, stride: int = 4) -> torch.Tensor:
    """Stand-in for learned matching features: 5x5 patches of the stride-4 image, mean-removed, L2-normalised."""
    img = torch.tensor(image)[None, None]
    small = torch.nn.functional.avg_pool2d(img, stride)
    patches = torch.nn.functional.unfold(torch.nn.functional.pad(small, (2, 2, 2, 2), mode="replicate"), 5)
    patches = patches.view(1, 25, *small.shape[-2:])
    return torch.nn.functional.normalize(patches - patches.mean(1, keepdim=True), dim=1)


def dense_stereo_correlation(curr, prev, depth, k, aug, c2p, size, groups):
    """Oracle for ``stereo_correlation``: every (point, previous camera) sample taken, one camera and batch element
    at a time, its group-wise correlation masked where unseen, averaged over the seeing cameras."""
    b, n, c, h, w = curr.shape
    rays = pixel_rays(feature_pixels(size, (h, w)), k, aug)  # B x N x P x 3
    proj = grid_matrix(size) @ aug @ k
    out = torch.zeros(b, n, groups, depth.shape[2], h * w)
    for i in range(b):
        for a in range(n):
            total, count = 0, 0
            for j in range(prev.shape[1]):
                grid, z = warp_to_prev(rays[i, a], depth[i, a].flatten(1), c2p[i, a, j], proj[i, j])  # k x P (x 2)
                seen = ((grid.abs().amax(-1) <= 1) & (z > 0.1)).float()
                sampled = torch.nn.functional.grid_sample(prev[i, j, None], grid[None], align_corners=False)[0]
                corr = (sampled.view(groups, c // groups, *seen.shape) * curr[i, a].view(groups, c // groups, 1, -1))
                total, count = total + corr.sum(1) * seen, count + seen
            out[i, a] = total / count.clamp(min=1)
    return out.view(b, n, groups, -1, h, w)


def test_stereo_correlation_equals_the_dense_oracle_forward_and_backward():
    """Two samples, three cameras moved and turned (seen and unseen samples): the packed, feature-averaging
    correlation gives the dense one's values and gradients (current and previous features)."""
    torch.manual_seed(4)
    size, (h, w), n = (64, 176), (16, 44), 3
    k, s2e, aug = (t.expand(2, *t.shape[1:]) for t in rig(size, n))
    moved = torch.tensor(make_transform([-1.5, 0.3, 0.0], [np.cos(0.2), 0.0, 0.0, np.sin(0.2)]))
    eye = torch.eye(4, dtype=torch.float64).expand(2, n, 4, 4)
    c2p = curr2prev_transforms(eye, s2e.double(), moved.expand(2, n, 4, 4), s2e.double()).float()
    depth = depth_bin_centres(2.0, 58.0, 0.5)[torch.randint(0, 112, (2, n, 4, h, w))]
    curr, prev = torch.randn(2, n, 8, h, w, requires_grad=True), torch.randn(2, n, 8, h, w, requires_grad=True)
    ours = stereo_correlation(curr, prev, depth, k, aug, prev_intrinsics=k, prev_img_aug=aug, curr2prev=c2p,
                              image_size=size, groups=4)
    dense = dense_stereo_correlation(curr, prev, depth, k, aug, c2p, size, 4)
    assert torch.allclose(ours, dense, atol=1e-5) and 0.2 < (dense != 0).float().mean() < 0.95
    weights = torch.randn_like(dense)
    grads = torch.autograd.grad((ours * weights).sum(), (curr, prev))
    for got, want in zip(grads, torch.autograd.grad((dense * weights).sum(), (curr, prev))):
        assert torch.allclose(got, want, atol=1e-4) and want.abs().max() > 0


def test_stereo_correlation_peaks_at_true_depth_bin():
    size, plane_z = (256, 512), 6.25  # the centre of bin 8
    k = np.array([[400.0, 0, 255.5], [0, 400.0, 127.5], [0, 0, 1]])
    prev_centre = np.array([-2.0, 0.0, -1.0])  # previous camera: 2 m to the left, 1 m behind
    curr_f = patch_features(render_plane(np.zeros(3), k, size, plane_z))[None]  # 1 x 1 x 25 x 64 x 128
    prev_f = patch_features(render_plane(prev_centre, k, size, plane_z))[None]
    depths = depth_bin_centres(2.0, 58.0, 0.5)
    hyp = depths.view(1, 1, -1, 1, 1).expand(1, 1, 112, 64, 128)  # all bins
    kt = torch.tensor(k, dtype=torch.float32).expand(1, 1, 3, 3)
    eye = torch.eye(3).expand(1, 1, 3, 3)
    curr2prev = torch.tensor(make_transform(-prev_centre, [1, 0, 0, 0]), dtype=torch.float32).expand(1, 1, 1, 4, 4)
    corr = stereo_correlation(curr_f, prev_f, hyp, kt, eye, prev_intrinsics=kt, prev_img_aug=eye, curr2prev=curr2prev,
                              image_size=size, groups=5)
    corr = corr[0, 0].sum(0)  # D x h x w, summed over the 5 groups
    true_bin = int(depth_bin_index(torch.tensor(plane_z), 2.0, 58.0, 0.5))
    seen = (corr != 0).all(0)  # seen by the previous camera at every hypothesis
    assert 0.3 < seen.float().mean() < 0.95  # the right edge leaves the previous view
    assert corr.masked_fill(~seen, 0).sum((1, 2)).argmax() == true_bin
    assert (corr.argmax(0)[seen] == true_bin).float().mean() > 0.85
    assert (corr[:, :, -2:] == 0).all()  # right edge: outside the previous view at every depth


# ----------------------------------------------------------------------------- lift-splat
def test_bev_cells_and_frustum_geometry():
    grid = BevGrid()
    pts = torch.tensor(np.random.default_rng(0).uniform(-60, 60, size=(500, 3)), dtype=torch.float32)
    cell, kept = bev_cells(pts, grid, (-5.0, 3.0))
    row, col, inside = cell_index(grid, pts[:, :2].double().numpy())
    assert (kept.numpy() == (inside & (pts[:, 2].numpy() >= -5) & (pts[:, 2].numpy() < 3))).all()
    assert (cell[kept].numpy() == (row * grid.nx + col)[kept.numpy()]).all()
    k, s2e, aug = rig((64, 176), n=2)
    depths = torch.tensor([3.0, 20.0])
    pts = frustum_points(s2e, k, aug, (64, 176), (4, 11), depths)  # 1 x 2 x 2 x 4 x 11 x 3
    cam = apply_transform(invert_transform(s2e[0, 1].double().numpy()), pts[0, 1, 1].double().numpy())
    uv, z = project_points(k[0, 1].double().numpy(), cam)
    uv = uv @ aug[0, 1, :2, :2].double().numpy().T + aug[0, 1, :2, 2].double().numpy()
    assert np.allclose(z, 20.0, atol=1e-3)
    assert np.allclose(uv.reshape(-1, 2), feature_pixels((64, 176), (4, 11)).numpy(), atol=1e-2)


def test_splat_matches_naive_forward_and_backward():
    torch.manual_seed(0)
    grid, z_range = BevGrid(), (-5.0, 3.0)
    k, s2e, aug = rig((64, 176), n=3)
    k, s2e, aug = (torch.cat([t, t], 0) for t in (k, s2e, aug))  # B = 2
    s2e[1, :, :3, 3] += torch.tensor([0.7, -0.4, 0.1])
    depths = depth_bin_centres(2.0, 58.0, 1.0)  # D = 56
    depth = torch.randn(2, 3, 56, 4, 11).softmax(2).requires_grad_()
    context = torch.randn(2, 3, 8, 4, 11, requires_grad=True)
    plan = plan_splat(s2e, k, aug, image_size=(64, 176), feat_size=(4, 11), depths=depths, grid=grid, z_range=z_range)
    assert plan.col.numel() < plan.point_depth.numel() < depth.numel()  # merged pairs and dropped points
    fast = splat(depth, context, plan)
    naive = splat_naive(depth, context, s2e, k, aug, image_size=(64, 176), depths=depths, grid=grid, z_range=z_range)
    assert fast.shape == (2, 8, 128, 128)
    assert torch.allclose(fast, naive, atol=1e-5) and fast.abs().sum() > 0
    upstream = torch.randn_like(fast)
    g_fast = torch.autograd.grad(fast, (depth, context), upstream)
    g_naive = torch.autograd.grad(naive, (depth, context), upstream)
    for a, b in zip(g_fast, g_naive):
        assert torch.allclose(a, b, atol=1e-4) and a.abs().sum() > 0


def test_plan_cache_reuses_a_plan_only_for_the_same_geometry():
    grid, z_range, depths = BevGrid(), (-5.0, 3.0), depth_bin_centres(2.0, 58.0, 1.0)
    k, s2e, aug = rig((64, 176), n=3)
    cache = SplatPlanCache(size=2)
    kw = dict(image_size=(64, 176), feat_size=(4, 11), depths=depths, grid=grid, z_range=z_range)
    first = cache(s2e, k, aug, **kw)
    assert cache(s2e.clone(), k.clone(), aug.clone(), **kw) is first and (cache.hits, cache.misses) == (1, 1)
    moved = s2e.clone()
    moved[..., 0, 3] += 1e-3                                    # 1 mm: another geometry, another plan
    other = cache(moved, k, aug, **kw)
    assert other is not first and (cache.hits, cache.misses) == (1, 2)
    assert cache(s2e, k, aug, **{**kw, "z_range": (-4.0, 3.0)}) is not first     # so are other bins / ranges
    assert cache(s2e, k, aug, **kw) is not first and cache.misses == 4           # LRU of 2: the first was dropped
    fresh = plan_splat(moved, k, aug, **kw)
    for name in ("point_depth", "point_pair", "crow", "col", "rows"):
        assert torch.equal(getattr(other, name), getattr(fresh, name)), name
    depth = torch.randn(1, 3, 56, 4, 11).softmax(2).requires_grad_()
    context = torch.randn(1, 3, 8, 4, 11, requires_grad=True)
    bev = splat(depth, context, other)                       # the transposed layout is built by the backward
    torch.autograd.grad(bev.sum(), (depth, context))
    assert "transposed" in other.__dict__ and "transposed" not in fresh.__dict__


# ----------------------------------------------------------------------------- backbone weights
class NotWeights:
    """Any picklable object that is not a tensor state dict."""


def test_backbone_state_dict_names_and_weights_roundtrip(tmp_path):
    src = ResNet(50)
    state = src.state_dict()
    assert len(state) == 318 and sum(p.numel() for p in src.parameters()) == 23_508_032  # torchvision minus fc
    assert state["conv1.weight"].shape == (64, 3, 7, 7) and state["layer1.0.conv3.weight"].shape == (256, 64, 1, 1)
    assert state["layer3.0.downsample.0.weight"].shape == (1024, 512, 1, 1) and "layer4.2.bn3.running_var" in state
    assert src.channels == (256, 512, 1024, 2048)
    small = ResNet(18, base=8)
    feats = small(torch.randn(1, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [(1, 8, 16, 24), (1, 16, 8, 12), (1, 32, 4, 6), (1, 64, 2, 3)]

    with torch.no_grad():
        for t in state.values():
            if t.is_floating_point():
                t.normal_()
    path = tmp_path / "resnet50.pth"
    torch.save({**state, "fc.weight": torch.zeros(1000, 2048), "fc.bias": torch.zeros(1000)}, path)
    dst = ResNet(50)
    load_backbone_weights(dst, path)
    for key, value in dst.state_dict().items():
        assert torch.equal(value, state[key]), key

    bad = tmp_path / "object.pth"
    torch.save({"conv1.weight": NotWeights()}, bad)
    with pytest.raises(StageError, match="weights-only"):
        load_backbone_weights(ResNet(50), bad)
    partial = tmp_path / "partial.pth"
    torch.save({k: v for k, v in state.items() if not k.startswith("layer4")}, partial)
    with pytest.raises(StageError, match="missing key 'layer4"):
        load_backbone_weights(ResNet(50), partial)
    with pytest.raises(StageError, match="not found"):
        load_backbone_weights(ResNet(50), tmp_path / "absent.pth")
