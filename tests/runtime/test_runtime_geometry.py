"""The runtime's numpy host against the sfcli functions it stands in for (their oracles): the test-time image
transform and network image, the splat plan (and a plan without a camera against a zeroed depth), the stereo rays
and transforms, the BEV warp's affines."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipelines.core.config import DataConfig
from pipelines.core.geometry import BevGrid, make_transform
from pipelines.core.transforms import curr2prev_transforms
from pipelines.data.history import sampling_affine
from pipelines.data.pairs import IMAGE_MEAN, IMAGE_STD, image_transforms, network_images
from pipelines.data.rig import rig_inputs
from pipelines.model.splat import depth_bin_centres, feature_pixels, pixel_rays, plan_splat, splat_segments
from sfcli_runtime import geometry as rt

GRID = BevGrid(cell=1.6)


def image_settings(cfg: DataConfig) -> rt.ImageSettings:
    return rt.ImageSettings(cfg.image_size, cfg.test_resize, cfg.crop_bottom, tuple(IMAGE_MEAN.tolist()),
                            tuple(IMAGE_STD.tolist()))


@pytest.mark.parametrize("cfg", [DataConfig(), DataConfig(image_size=(256, 704), test_resize=0.04, crop_bottom=0.1)])
def test_the_test_time_image_is_the_one_features_reads(cfg):
    hw = np.array([[900, 1600], [900, 1600], [600, 800]])
    ida = image_settings(cfg).ida(hw)
    assert np.array_equal(ida, image_transforms(hw, cfg, False, np.random.default_rng(0)))
    rgb = [np.random.default_rng(c).integers(0, 255, (*hw[c], 3), dtype=np.uint8) for c in range(3)]
    want = network_images(rgb, ida, cfg.image_size)
    assert all(np.array_equal(image_settings(cfg).network_image(rgb[c], ida[c]), want[c]) for c in range(3))


def geometry(size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """cam2bev (the rig, 1.8 m up and turned a little), intrinsics and ida, float32 as the graph takes them."""
    k, s2e, ida = rig_inputs(size)
    lift = make_transform([0.3, -0.2, 1.8], [np.cos(0.1), 0.0, 0.0, np.sin(0.1)])
    return tuple(np.asarray(a, np.float32) for a in (lift @ s2e, k, ida))


def test_the_splat_plan_is_sfcli_s_plan():
    size, feat = (128, 320), (8, 20)
    cam2bev, k, ida = geometry(size)
    depths = depth_bin_centres(2.0, 58.0, 0.5)
    assert np.array_equal(rt.depth_bins(2.0, 58.0, 0.5), depths.numpy())
    ours = rt.plan_splat(cam2bev, k, ida, image_size=size, feat_size=feat, depths=depths.numpy(),
                         grid=rt.Grid.of(dataclasses.asdict(GRID)), z_range=(-5.0, 3.0))
    theirs = plan_splat(*(torch.from_numpy(a)[None] for a in (cam2bev, k, ida)), image_size=size, feat_size=feat,
                        depths=depths, grid=GRID, z_range=(-5.0, 3.0))
    assert np.array_equal(ours.pair_cell, theirs.rows.numpy()) and np.array_equal(ours.pair_pixel, theirs.col.numpy())
    assert np.array_equal(ours.point_pair, theirs.point_pair.numpy())
    assert np.array_equal(np.sort(ours.point_depth), np.sort(theirs.point_depth.numpy()))
    assert len(ours.point_depth) > 10_000


def test_a_plan_without_a_camera_splats_as_a_zeroed_depth():
    size, feat = (128, 320), (8, 20)
    cam2bev, k, ida = geometry(size)
    plan = rt.plan_splat(cam2bev, k, ida, image_size=size, feat_size=feat, depths=rt.depth_bins(2.0, 58.0, 0.5),
                         grid=rt.Grid.of(dataclasses.asdict(GRID)), z_range=(-5.0, 3.0))
    g = torch.Generator().manual_seed(0)
    depth, context = torch.rand(1, 6, 112, *feat, generator=g), torch.randn(1, 6, 8, *feat, generator=g)
    splat = lambda d, p: splat_segments(d, context, *(torch.from_numpy(v) for v in p.inputs.values()),  # noqa: E731
                                       bev_shape=(1, GRID.ny, GRID.nx))
    zeroed = depth.clone()
    zeroed[:, [0, 4]] = 0
    without = plan.without_cameras([0, 4], feat[0] * feat[1])
    assert len(without.point_depth) < len(plan.point_depth)
    assert torch.allclose(splat(depth, without), splat(zeroed, plan), atol=1e-5)
    assert not torch.allclose(splat(depth, without), splat(depth, plan), atol=1e-3)


def test_stereo_rays_and_transforms_are_sfcli_s():
    size = (128, 320)
    _, k, ida = geometry(size)
    uv = rt.feature_pixels(size, (32, 80))
    assert np.array_equal(uv, feature_pixels(size, (32, 80)).numpy())
    want = pixel_rays(torch.from_numpy(uv), torch.from_numpy(k)[None], torch.from_numpy(ida)[None])[0]
    assert np.allclose(rt.pixel_rays(uv, k, ida), want.numpy(), rtol=0, atol=1e-7)
    _, s2e, _ = rig_inputs(size)
    e2g = [make_transform([10.0 * t, 2.0 * t, 0.0], [np.cos(0.2 * t), 0.0, 0.0, np.sin(0.2 * t)]) for t in (1, 2)]
    curr, prev = np.broadcast_to(e2g[1], (6, 4, 4)), np.broadcast_to(e2g[0], (6, 4, 4))
    ours = rt.curr2prev(curr, s2e, prev, s2e)
    theirs = curr2prev_transforms(*(torch.from_numpy(np.ascontiguousarray(a))[None] for a in (curr, s2e, prev, s2e)))
    assert np.allclose(ours, theirs[0].numpy(), rtol=0, atol=1e-6)
    unseen = rt.unseen_cameras(ours, [3])
    assert np.array_equal(unseen[:, :3], ours[:, :3]) and np.all(unseen[:, 3, 2, 3] == rt.MIN_OPTICAL_Z)


def test_the_warp_affines_are_sfcli_s():
    moves = np.stack([make_transform([1.0 * t, -0.5 * t, 0.0], [np.cos(0.1 * t), 0.0, 0.0, np.sin(0.1 * t)])
                      for t in range(1, 4)])
    ours = rt.sampling_affines(moves, rt.Grid.of(dataclasses.asdict(GRID)))
    assert ours.dtype == np.float32 and np.array_equal(ours, sampling_affine(moves, GRID).astype(np.float32))
    assert np.allclose(rt.invert_rigid(moves) @ moves, np.eye(4), atol=1e-12)


def columns_by_sampling(rays, c2p, proj, depth_range, width, *, loose=0.0, min_z=0.1):
    """Oracle for ``stereo_columns``: each pixel's ray sampled at 200 depths in range and the bins' centres,
    projected into each previous camera; the (current, previous, column) triples where a sample lands in the image
    (grown by ``loose``) in front of the camera."""
    depths = np.concatenate([np.linspace(*depth_range, 200), np.arange(depth_range[0], depth_range[1] + 1e-9, 0.5)])
    x = rays[:, :, None, :].astype(np.float64) * depths[:, None]  # N x P x D x 3
    seen = []
    for m in range(c2p.shape[1]):
        q = (x @ c2p[:, m, None, :3, :3].transpose(0, 1, 3, 2) + c2p[:, m, None, None, :3, 3]) @ proj[m].T
        z = q[..., 2]
        seen.append(((np.abs(q[..., :2]).max(-1) <= (1 + loose) * z) & (z > min_z)).any(-1))  # N x P
    seen = np.stack(seen, 1)  # N x M x P
    n, m, p = seen.shape
    return set(zip(*np.nonzero(seen.reshape(n, m, p // width, width).any(2))))


@pytest.mark.parametrize("forward, turn_deg", [(0.0, 0.0), (7.0, 20.0), (2.0, -60.0)])
def test_the_stereo_columns_are_the_columns_some_ray_sees(forward, turn_deg):
    size, width = (128, 320), 40  # stride 8: a quarter of the stride-4 pixels, the same geometry
    k, s2e, ida = rig_inputs(size)
    half = np.radians(turn_deg) / 2
    moved = make_transform([-forward, 0.0, 0.0], [np.cos(half), 0.0, 0.0, np.sin(half)])
    c2p = rt.curr2prev(np.broadcast_to(np.eye(4), (6, 4, 4)), s2e, np.broadcast_to(moved, (6, 4, 4)), s2e)
    k32, ida32 = k.astype(np.float32), ida.astype(np.float32)
    rays, proj = rt.pixel_rays(rt.feature_pixels(size, (16, width)), k32, ida32), rt.grid_matrix(size) @ ida32 @ k32
    got = rt.stereo_columns(rays, c2p, proj, (2.25, 57.75), width=width)
    curr, prev, pair, x = got["pair_curr"], got["pair_prev"], got["column_pair"], got["column_x"]
    listed = set(zip(curr[pair].tolist(), prev[pair].tolist(), x.tolist()))
    assert columns_by_sampling(rays, c2p, proj, (2.25, 57.75), width) <= listed  # every seen column is listed
    assert listed <= columns_by_sampling(rays, c2p, proj, (2.25, 57.75), width, loose=0.02)  # and only those
    assert np.array_equal(got["pair_curr2prev"], c2p[curr, prev].astype(np.float32)) and 6 <= len(curr) < 36
    assert len(listed) < 0.8 * len(curr) * width  # the columns, not the whole pairs
    slots = got["column_slots"]
    assert slots.shape[0] == 6 * width and np.array_equal(np.sort(slots[slots < len(pair)]), np.arange(len(pair)))
    rows = np.nonzero(slots < len(pair))[0]
    assert np.array_equal(rows, np.sort(curr[pair[slots[slots < len(pair)]]] * width + x[slots[slots < len(pair)]]))
    blind = rt.stereo_columns(rays, rt.unseen_cameras(c2p, list(range(6))), proj, (2.25, 57.75), width=width)
    assert len(blind["pair_curr"]) == len(blind["column_x"]) == blind["column_slots"].shape[1] == 2  # axes >= 2
    assert (blind["column_slots"] == 2).all() and (blind["pair_curr2prev"][:, 2, 3] < 0).all()  # nothing summed
    ahead = np.array([[[0.0, 0.0, 1.0]]], np.float32)  # one pixel, the first camera's axis, against itself
    one = rt.stereo_columns(ahead, np.eye(4)[None, None], proj[:1], (2.25, 57.75), width=1)
    assert len(one["pair_curr"]) == len(one["column_x"]) == 2 and one["column_slots"].tolist() == [[0, 2]]
