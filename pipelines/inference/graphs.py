"""The two graphs a deployment runs (``sfcli export`` writes them to ONNX), as torch modules over the trained ones.

- :class:`FrameGraph`, once per keyframe: the six images, their calibration, the previous keyframe's matching
  features and the frame's splat plan -> the frame's BEV map after the per-frame BEV layers and this frame's
  matching features (kept by the host for the next keyframe).
- :class:`FusionGraph`, once per keyframe: the current map and the T kept maps in slot order, the affines that warp
  each into the current frame, and their ages -> the raw CenterPoint maps (decoded by the host).

They run the trained modules themselves (backbone, neck, depth net, stereo neck and cost head, BEV layers, fusion,
BEV encoder, head) and differ from :class:`~pipelines.inference.streaming.StreamingDetector`'s torch path only where a
static graph needs it: the stereo correlation samples every point of each (camera pair, pixel column) entry the
host lists, the columns of a current camera in which a previous camera can see one of its points, and masks the
unseen samples (:func:`~pipelines.model.stereo.column_stereo_correlation`), the splat is two segment sums over the
host's plan (:func:`~pipelines.model.splat.splat_segments`), and the Gaussian top-k is written without in-place
buffers. No scatter-add: ONNX Runtime's parallel one races on repeated indices, and the graphs must give one
answer on any number of threads.

What depends on the calibration only, or on frames the graphs never see, is computed by the host (the torch-free
runtime, :mod:`sfcli_runtime.loop` and :mod:`sfcli_runtime.geometry`): the splat plan (it changes only with the
calibration, so the host caches it), the stereo pixel rays ``K^-1 A^-1 [u, v, 1]`` (ONNX has no matrix inverse),
the previous cameras' projections, the camera pairs and their ``cam_curr -> cam_prev`` transforms (products of
4 x 4 poses in float64, as the torch path computes them), each pair's seen columns and the warp's affines.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from pipelines.core.geometry import BevGrid
from pipelines.data.history import resample
from pipelines.model.bev import FrameBevLayers
from pipelines.model.depthnet import DepthEncoder, camera_params
from pipelines.model.fusion import FusionDetector
from pipelines.model.splat import splat_segments
from pipelines.model.stereo import (
    LOG_FLOOR,
    TemporalStereo,
    column_stereo_correlation,
    log_damping,
    upsample_nearest,
)

PLAN_INPUTS = ("point_depth", "pair_end", "pair_pixel", "cell_ptr")
PAIR_INPUTS = ("pair_curr", "pair_prev", "pair_curr2prev", "column_pair", "column_x", "column_slots")
STEREO_INPUTS = ("stereo_rays", "prev_match", "prev_proj", *PAIR_INPUTS, "self_match")
CAMERA_INPUTS = ("images", "intrinsics", "sensor2ego", "ida")


# ----------------------------------------------------------------------------- stereo, graph form
def gaussian_topk_static(log_probs: Tensor, damping: Tensor, k: int) -> Tensor:
    """:func:`~pipelines.model.stereo.gaussian_topk` without in-place buffers: ``[M, D, h, w]`` log-probs and the
    ``[D, D]`` damping table -> ``[M, k, h, w]`` picked bins (int64), in pick order."""
    lp = log_probs.float().clamp(min=LOG_FLOOR).permute(0, 2, 3, 1)  # M x h x w x D
    picks = []
    for _ in range(k):
        pick = lp.argmax(-1)
        lp = lp + damping[pick]
        picks.append(pick)
    return torch.stack(picks, 1)


class StereoGraph(nn.Module):
    """:class:`~pipelines.model.stereo.TemporalStereo`'s forward with the host's geometry as inputs."""

    def __init__(self, stereo: TemporalStereo):
        super().__init__()
        if stereo.uniform:
            raise ValueError("export: uniform stereo hypotheses (an ablation setting) are not exported")
        self.stereo = stereo
        self.register_buffer("damping", log_damping(stereo.depths.numel(), stereo.sigma, stereo.depths.device).float())

    def hypotheses(self, mono_logits: Tensor) -> Tensor:
        """Mono logits ``[B, N, D, h16, w16]`` -> ascending hypothesis bins ``[B, N, k, h16, w16]``."""
        b, n, _, h, w = mono_logits.shape
        log_probs = mono_logits.flatten(0, 1).float().log_softmax(1)  # M x D x h16 x w16
        idx = gaussian_topk_static(log_probs, self.damping, self.stereo.k)
        return idx.sort(dim=1).values.view(b, n, self.stereo.k, h, w)

    def forward(self, mono_logits: Tensor, curr: Tensor, prev: Tensor, rays: Tensor, prev_proj: Tensor,
                *entries: Tensor) -> Tensor:
        """Stereo-refined depth logits ``[1, N, D, h16, w16]`` (see :meth:`TemporalStereo.forward`), each camera's
        columns matched in the previous cameras the host lists (``entries``: :data:`PAIR_INPUTS`,
        :func:`column_stereo_correlation`)."""
        idx = self.hypotheses(mono_logits)  # 1 x N x k x h16 x w16
        depth = upsample_nearest(self.stereo.depths[idx], curr.shape[-2:])  # 1 x N x k x h4 x w4
        corr = column_stereo_correlation(curr, prev, depth, rays, prev_proj, *entries,
                                         groups=self.stereo.groups)  # 1 x N x G x k x h4 x w4
        scores = self.stereo.head(corr.flatten(0, 1)).view_as(depth)  # B x N x k x h4 x w4
        return self.stereo.fuse(mono_logits, idx, scores)


# ----------------------------------------------------------------------------- the graphs
class FrameGraph(nn.Module):
    """Per-keyframe graph: encoder (+ stereo) -> float16-rounded depth and context -> splat -> BEV layers.

    Rounds context and depth probabilities to float16 where ``features.zarr`` stores them, as the torch path does.
    Inputs are :data:`CAMERA_INPUTS`, then :data:`STEREO_INPUTS` (only with stereo), then :data:`PLAN_INPUTS`;
    outputs ``bev [1, C, ny, nx]`` and, with stereo, ``match [1, N, C_match, H/4, W/4]``.
    """

    def __init__(self, encoder: DepthEncoder, layers: FrameBevLayers, grid: BevGrid):
        super().__init__()
        self.encoder, self.layers, self.grid = encoder.eval(), layers.eval(), grid
        self.stereo = StereoGraph(encoder.stereo) if encoder.stereo is not None else None

    @property
    def input_names(self) -> tuple[str, ...]:
        return CAMERA_INPUTS + (STEREO_INPUTS if self.stereo is not None else ()) + PLAN_INPUTS

    @property
    def output_names(self) -> tuple[str, ...]:
        return ("bev", "match") if self.stereo is not None else ("bev",)

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        named = dict(zip(self.input_names, inputs))
        depth, context, match = self.encode(named)
        probs = depth.softmax(2).half().float()  # 1 x N x D x h x w, as features.zarr stores it
        bev = splat_segments(probs, context.half().float(), *(named[k] for k in PLAN_INPUTS),
                            bev_shape=(1, self.grid.ny, self.grid.nx))  # 1 x C x ny x nx
        return (self.layers(bev),) + ((match,) if match is not None else ())

    def encode(self, x: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor | None]:
        """Depth logits ``[1, N, D, h, w]``, context ``[1, N, C, h, w]`` and matching features (None without stereo)."""
        images = x["images"]
        b, n = images.shape[:2]
        enc = self.encoder
        feats = enc.backbone(images.flatten(0, 1))
        params = camera_params(x["intrinsics"], x["sensor2ego"], x["ida"]).flatten(0, 1)
        depth, context = enc.depthnet(enc.neck(feats), params)
        depth, context = depth.view(b, n, *depth.shape[1:]), context.view(b, n, *context.shape[1:])
        if self.stereo is None:
            return depth, context, None
        match = enc.stereo.features(feats)
        match = match.view(b, n, *match.shape[1:])  # 1 x N x C_match x h4 x w4
        prev = torch.where(x["self_match"].view(1, 1, 1, 1, 1) > 0, match, x["prev_match"])
        depth = self.stereo(depth, match, prev, x["stereo_rays"], x["prev_proj"], *(x[k] for k in PAIR_INPUTS))
        return depth, context, match


class FusionGraph(nn.Module):
    """Per-keyframe graph: the history ring's maps in slot order ``maps [1, T+1, C, H, W]`` (float16, as the ring
    keeps them), the slots' sampling affines ``theta [1, T, 2, 3]`` (bev_slot <- bev_curr, from the poses; absent
    at T = 0) and ``ages [1, T+1]`` -> the head's maps, one output per task and map (``task<i>.<map>``).

    Slots 1..T are warped into the current frame inside the graph (:func:`~pipelines.data.history.resample`,
    float16 values, as :func:`~pipelines.data.history.warp_slots` warps them): the host only picks the slots and
    computes the affines.
    """

    def __init__(self, fusion: FusionDetector):
        super().__init__()
        self.fusion = fusion.eval()
        self.names = [(i, name) for i, head in enumerate(fusion.head.task_heads) for name in head.branches]

    @property
    def input_names(self) -> tuple[str, ...]:
        return ("maps", "theta", "ages") if self.fusion.frames else ("maps", "ages")

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(f"task{i}.{name}" for i, name in self.names)

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        named = dict(zip(self.input_names, inputs))
        maps = named["maps"].float()  # 1 x (T+1) x C x H x W
        if self.fusion.frames:
            warped = resample(maps[0, 1:], named["theta"][0]).half().float()  # T x C x H x W
            maps = torch.cat([maps[:, :1], warped[None]], 1)
        out = self.fusion({"volume": maps, "ages": named["ages"]})
        return tuple(out[i][name] for i, name in self.names)
