"""The graph forms :mod:`pipelines.inference.graphs` exports give the torch path's values: each op against the one
the torch runtime runs (its oracle), then the whole frame graph, fed by the torch-free runtime's host, against the
streaming detector (a dropped camera too), and the fusion graph's warp against the torch ring, all in torch."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipelines.core.config import stored_config
from pipelines.core.contract import StageError
from pipelines.core.geometry import BevGrid, make_transform
from pipelines.core.transforms import curr2prev_transforms
from pipelines.core.vocabulary import CAMERA_LAYOUT
from pipelines.core.vocabulary import CAMERAS as VOCABULARY_CAMERAS
from pipelines.data.reader import IngestReader
from pipelines.data.rig import rig_inputs
from pipelines.inference.export import host_manifest
from pipelines.inference.graphs import (
    FrameGraph,
    FusionGraph,
    gaussian_topk_static,
)
from pipelines.inference.streaming import HistoryRing, build_detector, read_frame
from pipelines.model.checkpoints import load_encoder_checkpoint
from pipelines.model.splat import (
    depth_bin_centres,
    feature_pixels,
    pixel_rays,
    plan_splat,
    splat,
    splat_segments,
)
from pipelines.model.stereo import (
    column_stereo_correlation,
    gaussian_topk,
    grid_matrix,
    log_damping,
    sample_stacked,
    stereo_correlation,
)
from sfcli_runtime.geometry import Grid as RuntimeGrid
from sfcli_runtime.geometry import stereo_columns
from sfcli_runtime.history import HistoryRing as RuntimeRing
from sfcli_runtime.ingest import IngestSource
from sfcli_runtime.loop import Clock, Host
from sfcli_runtime.model import Settings

CAMERAS = sum(CAMERA_LAYOUT, ())


def plan_segments(plan):
    """A torch :class:`~pipelines.model.splat.SplatPlan` as :func:`splat_segments`' index tensors: point_depth,
    pair_end, pair_pixel, cell_ptr."""
    ends = torch.bincount(plan.point_pair, minlength=len(plan.col)).cumsum(0)
    return plan.point_depth, ends, plan.col, plan.crow


def rig(image_size: tuple[int, int], n: int) -> tuple[torch.Tensor, ...]:
    return tuple(torch.tensor(a, dtype=torch.float32)[None] for a in rig_inputs(image_size, CAMERAS[:n]))


def moved_rig(n: int, forward: float, turn_deg: float) -> tuple[torch.Tensor, ...]:
    """The rig's first ``n`` cameras (front row first) and ``cam_curr -> cam_prev`` after the car drove ``forward``
    metres while turning ``turn_deg`` to the left."""
    k, s2e, aug = rig((64, 176), n)
    half = np.radians(turn_deg) / 2
    moved = torch.tensor(make_transform([-forward, 0.0, 0.0], [np.cos(half), 0.0, 0.0, np.sin(half)]))[None, None]
    eye = torch.eye(4, dtype=torch.float64).expand(1, n, 4, 4)
    return k, aug, curr2prev_transforms(eye, s2e, moved.expand(1, n, 4, 4), s2e)


@pytest.mark.parametrize("n, forward, turn_deg", [(3, 1.5, 40.0), (6, 7.0, 20.0), (6, 0.0, 0.0)])
def test_column_stereo_correlation_on_the_host_s_columns_equals_the_packed_one(n, forward, turn_deg):
    """The (pair, column) entries the runtime's host lists (3 cameras turned 40 degrees: some points unseen; the
    whole rig 7 m ahead and turned 20 degrees, where near points behind are seen by front cameras; the rig against
    itself): the packed correlation's values, from fewer columns than every camera's against every other's."""
    torch.manual_seed(0)
    size, (h, w) = (64, 176), (16, 44)
    k, aug, c2p = moved_rig(n, forward, turn_deg)
    curr, prev = torch.randn(1, n, 8, h, w), torch.randn(1, n, 8, h, w)
    bins = depth_bin_centres(2.0, 58.0, 0.5)
    depth = bins[torch.randint(0, 112, (1, n, 5, h, w))]
    packed = stereo_correlation(curr, prev, depth, k, aug, prev_intrinsics=k, prev_img_aug=aug, curr2prev=c2p,
                                image_size=size, groups=4)
    rays, proj = pixel_rays(feature_pixels(size, (h, w)), k, aug), grid_matrix(size) @ aug @ k
    entries = stereo_columns(rays[0].numpy(), c2p[0].float().numpy(), proj[0].numpy(),
                             (float(bins[0]), float(bins[-1])), width=w)
    assert n <= len(entries["pair_curr"]) < n * n and len(entries["column_x"]) < 0.9 * n * n * w
    got = column_stereo_correlation(curr, prev, depth, rays, proj, *(torch.from_numpy(entries[key]) for key in (
        "pair_curr", "pair_prev", "pair_curr2prev", "column_pair", "column_x", "column_slots")), groups=4)
    # rows in the stacked maps' coordinates: 1.5e-6 px of float32 rounding, times the features' step between rows
    assert got.shape == packed.shape and torch.allclose(got, packed, atol=5e-5)
    if forward:
        assert 0.2 < (packed != 0).float().mean() < 0.95  # both seen and unseen samples


def test_stacked_sampling_reads_no_neighbour_rows():
    """Samples inside a camera's image, on its top and bottom edges and up to one row beyond them (bilinear, zeros
    outside) from the stacked maps equal each camera's own ``grid_sample``."""
    torch.manual_seed(3)
    prev = torch.randn(3, 4, 5, 7)
    grid = torch.rand(3, 2, 50, 2) * 2.4 - 1.2  # L x k x h x 2: inside and up to 1 + 1/h = 1.2 outside
    grid[:, :, :4, 1] = torch.tensor([-1.0, 1.0, -1.1, 1.1])
    camera = torch.tensor([2, 0, 1])
    ours = sample_stacked(prev, grid, camera)  # C x L x k x h
    alone = torch.stack([F.grid_sample(prev[c, None], grid[i, None], align_corners=False)[0]
                         for i, c in enumerate(camera.tolist())], 1)
    assert torch.allclose(ours, alone, atol=1e-6)


def test_gaussian_topk_static_picks_the_same_bins():
    torch.manual_seed(1)
    lp = torch.randn(2, 40, 3, 5).log_softmax(1)
    static = gaussian_topk_static(lp, log_damping(40, 2.0, lp.device).float(), 7)
    assert torch.equal(static, gaussian_topk(lp, 7, 2.0, dim=1))


def test_splat_segments_equal_the_sparse_splat():
    torch.manual_seed(2)
    grid, size, feat = BevGrid(), (64, 176), (4, 11)
    k, s2e, aug = rig(size, 3)
    depths = depth_bin_centres(2.0, 58.0, 1.0)
    plan = plan_splat(s2e, k, aug, image_size=size, feat_size=feat, depths=depths, grid=grid, z_range=(-5.0, 3.0))
    depth, context = torch.randn(1, 3, 56, *feat).softmax(2), torch.randn(1, 3, 8, *feat)
    got = splat_segments(depth, context, *plan_segments(plan), bev_shape=plan.bev_shape)
    want = splat(depth, context, plan)
    assert got.abs().sum() > 0 and torch.allclose(got, want, atol=1e-5)


@pytest.fixture(scope="module")
def torch_detector(tiny_pipeline):
    return build_detector(tiny_pipeline.encoder, tiny_pipeline.fusion, torch.device("cpu"))


@pytest.fixture(scope="module")
def host(tiny_pipeline, torch_detector) -> Host:
    """The torch-free runtime's host for the tiny pipeline's encoder (no export needed)."""
    d = torch_detector
    cfg = stored_config(load_encoder_checkpoint(tiny_pipeline.encoder)["config"])
    h, w = d.data.image_size
    return Host(Settings.of(host_manifest(d, cfg)), [1, len(CAMERAS), cfg.model.stereo_channels, h // 4, w // 4])


def test_frame_graph_on_the_runtime_host_inputs_gives_the_streaming_maps(tiny_pipeline, torch_detector, host):
    """Two keyframes of a scene (the first matches itself, the second its predecessor): the frame graph in torch, fed
    what the runtime's numpy host computes, gives the torch streaming detector's BEV maps and matching features."""
    d = torch_detector
    graph = FrameGraph(d.encoder, d.lifter.layers, d.grid)
    reader, source = IngestReader(tiny_pipeline.ingest), IngestSource(tiny_pipeline.ingest, cameras=VOCABULARY_CAMERAS)
    host.prev, d.prev = None, None
    for row in (0, 1):
        frame = source.frame(row)
        feed = host.frame_inputs(frame, Clock())
        with torch.no_grad():
            bev, match = graph(*(torch.from_numpy(feed[name]) for name in graph.input_names))
            camera = read_frame(reader, row, d.data, d.device)
            context, depth = d.encode(camera)
            want = d.lift(context, depth, camera)
        assert np.array_equal(feed["images"], camera.images.numpy()) and np.array_equal(feed["ida"], camera.ida)
        assert torch.allclose(bev[0], want, atol=1e-4), (row, (bev[0] - want).abs().max())
        assert torch.allclose(match, d.prev[0], atol=1e-6)
        host.keep(frame, feed, {"match": match.numpy()})


def test_a_dropped_camera_adds_nothing_and_both_runtimes_drop_it_alike(tiny_pipeline, torch_detector, host):
    """CAM_FRONT's image unreadable on the second keyframe: the torch runtime zeroes its depth and makes it unseen for
    stereo, the runtime's host leaves its points out of the plan; the maps agree, and differ from the full frame's."""
    d = torch_detector
    graph = FrameGraph(d.encoder, d.lifter.layers, d.grid)
    source = IngestSource(tiny_pipeline.ingest, cameras=VOCABULARY_CAMERAS)
    maps = {}
    for dropped in ((), (0,)):
        host.prev, d.prev = None, None
        for row in (0, 1, 2):
            frame = source.frame(row)
            if row == 1:
                frame.raw = [None if c in dropped else img for c, img in enumerate(frame.raw)]
            feed = host.frame_inputs(frame, Clock())
            with torch.no_grad():
                bev, match = graph(*(torch.from_numpy(feed[name]) for name in graph.input_names))
                camera = dropped_frame(tiny_pipeline, row, d, dropped if row == 1 else ())
                want = d.lift(*d.encode(camera), camera)
            assert torch.allclose(bev[0], want, atol=1e-4), (dropped, row, (bev[0] - want).abs().max())
            host.keep(frame, feed, {"match": match.numpy()})
            maps[dropped, row] = want
    assert not torch.allclose(maps[(), 1], maps[(0,), 1], atol=1e-3)  # the drop changes the frame ...
    assert not torch.allclose(maps[(), 2], maps[(0,), 2], atol=1e-6)  # ... and the next one's stereo


def dropped_frame(tiny_pipeline, row: int, d, dropped: tuple[int, ...]):
    """The torch runtime's frame of ``row`` with the ``dropped`` cameras' images unreadable (an images root whose
    files for them are truncated)."""
    reader = IngestReader(tiny_pipeline.ingest)
    if not dropped:
        return read_frame(reader, row, d.data, d.device)
    real = reader.image

    def image(path):
        if any(str(path) == str(reader.sample(row)["image_path"][c]) for c in dropped):
            raise StageError(f"{path}: missing or unreadable image")
        return real(path)

    reader.image = image
    return read_frame(reader, row, d.data, d.device, missing="skip")


def test_fusion_graph_warps_the_ring_as_the_torch_runtime_does(torch_detector):
    """Three frames of random maps and moving poses in both rings: the fusion graph on the runtime ring's slots,
    affines and ages gives the torch detector's head on the volume its ring assembles."""
    d = torch_detector
    graph = FusionGraph(d.fusion)
    g = torch.Generator().manual_seed(3)
    ours, theirs = RuntimeRing(d.frames), HistoryRing(d.frames)
    for k in range(3):
        bev = torch.randn(16, *d.grid.shape, generator=g)
        pose = make_transform([1.5 * k, 0.3 * k, 0.0], [np.cos(0.05 * k), 0.0, 0.0, np.sin(0.05 * k)])
        ours.push(bev.numpy(), pose, 500_000 * k)
        theirs.push(bev, pose, 500_000 * k)
    feed = ours.fusion_inputs(RuntimeGrid.of(dataclasses.asdict(d.grid)))
    slots = theirs.slots()
    volume, ages = theirs.volume(slots, d.grid).float(), theirs.ages(slots)
    assert np.array_equal(feed["ages"][0], ages)
    with torch.no_grad():
        out = graph(*(torch.from_numpy(feed[n]) for n in graph.input_names))
        want = d.fusion({"volume": volume[None], "ages": torch.from_numpy(ages)[None]})
    maps: list[dict] = [{} for _ in want]
    for (task, name), value in zip(graph.names, out):
        maps[task][name] = value
    assert [sorted(m) for m in maps] == [sorted(m) for m in want]
    assert all(torch.allclose(maps[i][k], want[i][k], atol=1e-5) for i in range(len(want)) for k in want[i])
