"""The graph forms :mod:`pipelines.inference.graphs` exports give the torch path's values: each op against the one
the torch runtime runs (its oracle), then the whole frame graph against the streaming detector, in torch."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipelines.core.geometry import BevGrid, make_transform
from pipelines.core.transforms import curr2prev_transforms
from pipelines.core.vocabulary import CAMERA_LAYOUT
from pipelines.data.reader import IngestReader
from pipelines.data.rig import rig_inputs
from pipelines.inference.graphs import FrameGraph, FusionGraph, gaussian_topk_static, plan_inputs, task_maps
from pipelines.inference.onnx_runtime import stereo_inputs
from pipelines.inference.streaming import build_detector, read_frame
from pipelines.model.splat import depth_bin_centres, feature_pixels, pixel_rays, plan_splat, splat, splat_scatter
from pipelines.model.stereo import (
    dense_stereo_correlation,
    gaussian_topk,
    grid_matrix,
    log_damping,
    stereo_correlation,
)

CAMERAS = sum(CAMERA_LAYOUT, ())


def rig(image_size: tuple[int, int], n: int) -> tuple[torch.Tensor, ...]:
    return tuple(torch.tensor(a, dtype=torch.float32)[None] for a in rig_inputs(image_size, CAMERAS[:n]))


def test_dense_stereo_correlation_equals_the_packed_one():
    torch.manual_seed(0)
    size, (h, w), n = (64, 176), (16, 44), 3
    k, s2e, aug = rig(size, n)
    turn = [np.cos(0.35), 0.0, 0.0, np.sin(0.35)]  # 40 degrees to the left
    moved = torch.tensor(make_transform([0.0, -1.5, 0.0], turn), dtype=torch.float64)[None, None]
    eye = torch.eye(4, dtype=torch.float64).expand(1, n, 4, 4)
    c2p = curr2prev_transforms(eye, s2e, moved.expand(1, n, 4, 4), s2e)  # the rig turned: some points unseen
    curr, prev = torch.randn(1, n, 8, h, w), torch.randn(1, n, 8, h, w)
    depth = depth_bin_centres(2.0, 58.0, 0.5)[torch.randint(0, 112, (1, n, 5, h, w))]
    packed = stereo_correlation(curr, prev, depth, k, aug, prev_intrinsics=k, prev_img_aug=aug, curr2prev=c2p,
                                image_size=size, groups=4)
    rays = pixel_rays(feature_pixels(size, (h, w)), k, aug)
    dense = dense_stereo_correlation(curr, prev, depth, rays, grid_matrix(size) @ aug @ k, c2p, groups=4)
    seen = (packed != 0).float().mean()
    assert 0.2 < seen < 0.95  # both seen and unseen samples
    assert dense.shape == packed.shape and torch.allclose(dense, packed, atol=1e-6)


def test_gaussian_topk_static_picks_the_same_bins():
    torch.manual_seed(1)
    lp = torch.randn(2, 40, 3, 5).log_softmax(1)
    static = gaussian_topk_static(lp, log_damping(40, 2.0, lp.device).float(), 7)
    assert torch.equal(static, gaussian_topk(lp, 7, 2.0, dim=1))


def test_splat_scatter_equals_the_sparse_splat():
    torch.manual_seed(2)
    grid, size, feat = BevGrid(), (64, 176), (4, 11)
    k, s2e, aug = rig(size, 3)
    depths = depth_bin_centres(2.0, 58.0, 1.0)
    plan = plan_splat(s2e, k, aug, image_size=size, feat_size=feat, depths=depths, grid=grid, z_range=(-5.0, 3.0))
    depth, context = torch.randn(1, 3, 56, *feat).softmax(2), torch.randn(1, 3, 8, *feat)
    idx = {name: torch.from_numpy(a) for name, a in plan_inputs(plan).items()}
    got = splat_scatter(depth, context, *idx.values(), bev_shape=plan.bev_shape)
    want = splat(depth, context, plan)
    assert got.abs().sum() > 0 and torch.allclose(got, want, atol=1e-5)


@pytest.fixture(scope="module")
def torch_detector(tiny_pipeline):
    return build_detector(tiny_pipeline.encoder, tiny_pipeline.fusion, torch.device("cpu"))


def test_frame_graph_gives_the_streaming_maps(tiny_pipeline, torch_detector):
    """Two keyframes of a scene (the first matches itself, the second its predecessor): the frame graph in torch
    gives the streaming detector's BEV maps and matching features."""
    d = torch_detector
    graph = FrameGraph(d.encoder, d.lifter.layers, d.grid)
    reader = IngestReader(tiny_pipeline.ingest)
    h, w = d.data.image_size
    match_shape = [1, len(CAMERAS), tiny_pipeline.cfg.model.stereo_channels, h // 4, w // 4]
    prev, prev_match = None, None
    for row in (0, 1):
        frame = read_frame(reader, row, d.data, d.device)
        s = frame.sample
        feed = {k: getattr(frame, k) for k in ("images", "intrinsics", "sensor2ego", "ida")}
        plan = d.lifter.plan(s["cam2bev"], s["cam_intrinsic"], frame.ida.numpy()[0])
        feed.update({k: torch.from_numpy(v) for k, v in plan_inputs(plan).items()})
        extra = stereo_inputs(frame, None if prev is None else (prev_match.numpy(), prev),
                              image_size=d.lifter.image_size, match_shape=match_shape)
        feed.update({k: torch.from_numpy(v) for k, v in extra.items()})
        with torch.no_grad():
            bev, match = graph(*(feed[name] for name in graph.input_names))
            context, depth = d.encode(frame)
            want = d.lift(context, depth, frame)
        assert torch.allclose(bev[0], want, atol=1e-4), (row, (bev[0] - want).abs().max())
        assert torch.allclose(match, d.prev[0], atol=1e-6)
        prev, prev_match = frame, match


def test_fusion_graph_outputs_are_the_head_maps(torch_detector):
    d = torch_detector
    graph = FusionGraph(d.fusion)
    volume, ages = torch.randn(1, d.frames + 1, 16, *d.grid.shape), torch.tensor([[0.0, 0.5, 1.0]])
    with torch.no_grad():
        out = dict(zip(graph.output_names, graph(volume, ages)))
        want = d.fusion({"volume": volume, "ages": ages})
    maps = task_maps(out, len(want))
    assert [sorted(m) for m in maps] == [sorted(m) for m in want]
    assert all(torch.equal(maps[i][k], want[i][k]) for i in range(len(want)) for k in want[i])
