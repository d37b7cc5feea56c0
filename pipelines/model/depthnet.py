"""Camera-aware depth net and the phase-1 per-frame depth encoder (docs/DESIGN.md section 3).

- :func:`camera_params`: the 22 numbers a camera gate sees (fx, fy, cx, cy; sensor2ego 3x4; image aug 2x3).
- :class:`DepthNet`: stride-16 neck features -> D depth logits and C context channels; both branches are
  gated SE-style by an MLP of the (batch-normalised) camera parameters, the depth branch then runs
  residual blocks.
- :class:`DepthEncoder`: backbone + neck + depth net (+ temporal stereo) for ``B x N`` camera images.

Depth bin ``i`` has centre ``depth_min + (i + 0.5) * depth_step`` (:func:`pipelines.model.splat.depth_bin_centres`).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from pipelines.core.config import ModelConfig
from pipelines.core.precision import at_least_float32
from pipelines.model.backbone import Neck, ResNet, load_backbone_weights
from pipelines.model.layers import BasicBlock, conv_bn_relu
from pipelines.model.splat import depth_bin_centres
from pipelines.model.stereo import PrevFrame, TemporalStereo, self_curr2prev

N_CAMERA_PARAMS = 22


def camera_params(intrinsics: Tensor, sensor2ego: Tensor, img_aug: Tensor) -> Tensor:
    """intrinsics ``[B, N, 3, 3]``, sensor2ego ``[B, N, 4, 4]``, img_aug ``[B, N, 3, 3]`` -> ``[B, N, 22]``.

    fx, fy, cx, cy, then sensor2ego's top 3 rows, then img_aug's top 2 rows (row-major).
    """
    k = torch.stack([intrinsics[..., 0, 0], intrinsics[..., 1, 1], intrinsics[..., 0, 2], intrinsics[..., 1, 2]], -1)
    params = torch.cat([k, sensor2ego[..., :3, :].flatten(-2), img_aug[..., :2, :].flatten(-2)], -1)
    return at_least_float32(params)


class CameraGate(nn.Module):
    """SE-style gate: ``x [M, C, h, w] * sigmoid(MLP(params [M, P]))`` per channel."""

    def __init__(self, n_params: int, channels: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(n_params, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels))

    def forward(self, x: Tensor, params: Tensor) -> Tensor:
        return x * torch.sigmoid(self.mlp(params))[:, :, None, None]


class DepthNet(nn.Module):
    """Features ``[M, in, h, w]`` + camera params ``[M, 22]`` -> depth logits ``[M, D, h, w]`` and context
    ``[M, C, h, w]`` (stride 16, cameras folded into M)."""

    def __init__(self, in_channels: int, channels: int, depth_bins: int, context_channels: int, blocks: int = 3):
        super().__init__()
        self.reduce = conv_bn_relu(in_channels, channels, 3)
        self.param_norm = nn.BatchNorm1d(N_CAMERA_PARAMS)
        self.depth_gate = CameraGate(N_CAMERA_PARAMS, channels)
        self.context_gate = CameraGate(N_CAMERA_PARAMS, channels)
        self.depth_blocks = nn.Sequential(*[BasicBlock(channels, channels) for _ in range(blocks)])
        self.depth_out = nn.Conv2d(channels, depth_bins, 1)
        self.context_out = nn.Conv2d(channels, context_channels, 1)

    def forward(self, x: Tensor, params: Tensor) -> tuple[Tensor, Tensor]:
        x = self.reduce(x)
        params = self.param_norm(params)
        depth = self.depth_out(self.depth_blocks(self.depth_gate(x, params)))
        context = self.context_out(self.context_gate(x, params))
        return depth, context


class EncoderOutput(NamedTuple):
    """Per-camera outputs at stride 16 (and the stereo matching features at stride 4)."""

    depth_logits: Tensor   # B x N x D x H/16 x W/16 (mono + stereo when enabled)
    context: Tensor        # B x N x C x H/16 x W/16
    match: Tensor | None   # B x N x C_match x H/4 x W/4, the next frame's PrevFrame.match; None without stereo
    mono_logits: Tensor    # B x N x D x H/16 x W/16 before stereo (the same tensor as depth_logits without)


class DepthEncoder(nn.Module):
    """Phase-1 per-frame encoder: ``B x N`` images -> depth logits and context (stride 16)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.backbone = ResNet(cfg.backbone_depth, cfg.backbone_base)
        if cfg.backbone_weights:
            load_backbone_weights(self.backbone, cfg.backbone_weights)
        self.neck = Neck(self.backbone.channels, cfg.neck_level_channels, cfg.neck_channels)
        self.depthnet = DepthNet(cfg.neck_channels, cfg.depth_channels, cfg.depth_bins, cfg.context_channels,
                                 cfg.depth_blocks)
        depths = depth_bin_centres(cfg.depth_min, cfg.depth_max, cfg.depth_step)
        self.register_buffer("depths", depths, persistent=False)
        self.stereo = TemporalStereo(self.backbone.channels[:3], depths, channels=cfg.stereo_channels,
                                     groups=cfg.stereo_groups,
                                     k=cfg.stereo_k, sigma=cfg.stereo_sigma, uniform=cfg.stereo_uniform,
                                     head_widths=cfg.stereo_cost_widths) if cfg.stereo else None

    def matching_features(self, images: Tensor) -> Tensor:
        """Matching features of a frame ``[B, N, 3, H, W]`` -> ``[B, N, C_match, H/4, W/4]`` (the previous keyframe's)."""
        b, n = images.shape[:2]
        feats = self.backbone(images.flatten(0, 1), levels=3)
        match = self.stereo.features(feats)
        return match.view(b, n, *match.shape[1:])

    def forward(self, images: Tensor, intrinsics: Tensor, sensor2ego: Tensor, img_aug: Tensor,
                prev: PrevFrame | None = None) -> EncoderOutput:
        """images ``[B, N, 3, H, W]``, intrinsics / img_aug ``[B, N, 3, 3]``, sensor2ego ``[B, N, 4, 4]``.

        With stereo and ``prev`` None the frame matches against itself (a scene's first frame).
        """
        b, n, _, img_h, img_w = images.shape
        feats = self.backbone(images.flatten(0, 1))
        params = camera_params(intrinsics, sensor2ego, img_aug).flatten(0, 1)
        depth, context = self.depthnet(self.neck(feats), params)
        depth, context = depth.view(b, n, *depth.shape[1:]), context.view(b, n, *context.shape[1:])
        if self.stereo is None:
            return EncoderOutput(depth, context, None, depth)
        match = self.stereo.features(feats)
        match = match.view(b, n, *match.shape[1:])
        if prev is None:
            prev = PrevFrame(match, intrinsics, img_aug, self_curr2prev(sensor2ego))
        fused = self.stereo(depth, match, intrinsics, img_aug, prev, (img_h, img_w))
        return EncoderOutput(fused, context, match, depth)
