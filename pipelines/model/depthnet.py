"""Camera-aware depth net and the phase-1 per-frame depth encoder (docs/DESIGN.md section 3).

- :func:`camera_params`: the 22 numbers a camera gate sees (fx, fy, cx, cy; sensor2ego 3x4; image aug 2x3).
- :class:`DepthNet`: stride-16 neck features -> D depth logits and C context channels (the reference's layout):
  context a 1x1 conv; depth a 1x1 conv gated SE-style by a linear map of the (batch-normalised) camera
  parameters, residual blocks, a deformable 3x3 conv + BN, a 1x1 conv to the bins.
- :class:`DepthEncoder`: backbone + neck + depth net (+ temporal stereo) for ``B x N`` camera images.

Depth bin ``i`` has centre ``depth_min + (i + 0.5) * depth_step`` (:func:`pipelines.model.splat.depth_bin_centres`).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from pipelines.core.config import ModelConfig
from pipelines.core.precision import at_least_float32
from pipelines.model.backbone import Neck, ResNet, backbone_weights_file, has_backbone_weights, load_backbone_weights
from pipelines.model.dcn import ModulatedDeformConv2d
from pipelines.model.layers import bev_stage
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
    """The reference's SE-like module: a 1x1 conv ``[M, in, h, w] -> [M, C, h, w]``, times
    ``sigmoid(Linear(BN(params [M, P])))`` per channel."""

    def __init__(self, n_params: int, cin: int, channels: int):
        super().__init__()
        self.input_conv = nn.Conv2d(cin, channels, 1)
        self.fc = nn.Sequential(nn.BatchNorm1d(n_params), nn.Linear(n_params, channels))

    def forward(self, x: Tensor, params: Tensor) -> Tensor:
        return self.input_conv(x) * torch.sigmoid(self.fc(params))[:, :, None, None]


class DepthNet(nn.Module):
    """Neck features ``[M, in, h, w]`` + camera params ``[M, 22]`` -> depth logits ``[M, D, h, w]`` and context
    ``[M, C, h, w]`` (stride 16, cameras folded into M), in the reference's layout: context a plain 1x1 conv;
    depth the camera gate, ``blocks`` residual blocks, a deformable 3x3 conv + BN (``dcn``), a 1x1 conv."""

    def __init__(self, in_channels: int, channels: int, depth_bins: int, context_channels: int, blocks: int = 3, *,
                 dcn: bool = True):
        super().__init__()
        self.gate = CameraGate(N_CAMERA_PARAMS, in_channels, channels)
        self.depth_blocks = bev_stage(channels, channels, 1, blocks)
        self.dcn = nn.Sequential(ModulatedDeformConv2d(channels, channels), nn.BatchNorm2d(channels)) if dcn else None
        self.depth_out = nn.Conv2d(channels, depth_bins, 1)
        self.context_out = nn.Conv2d(in_channels, context_channels, 1)

    def forward(self, x: Tensor, params: Tensor) -> tuple[Tensor, Tensor]:
        depth = self.depth_blocks(self.gate(x, params))  # M x channels x h x w
        depth = depth if self.dcn is None else self.dcn(depth)
        return self.depth_out(depth), self.context_out(x)


class EncoderOutput(NamedTuple):
    """Per-camera outputs at stride 16 (and the stereo matching features at stride 4)."""

    depth_logits: Tensor   # B x N x D x H/16 x W/16 (mono + stereo when enabled)
    context: Tensor        # B x N x C x H/16 x W/16
    match: Tensor | None   # B x N x C_match x H/4 x W/4, the next frame's PrevFrame.match; None without stereo
    mono_logits: Tensor    # B x N x D x H/16 x W/16 before stereo (the same tensor as depth_logits without)


class DepthEncoder(nn.Module):
    """Phase-1 per-frame encoder: ``B x N`` images -> depth logits and context (stride 16).

    ``pretrained``: load the file ``cfg.backbone_weights`` names into the backbone (phase 1's start only; a model
    rebuilt from a checkpoint gets the checkpoint's weights instead, so it never needs that file). Either way a
    config with weights (a path or ``"imagenet"``; not ``""`` / ``"none"``) freezes ``cfg.backbone_frozen_stages``.
    """

    def __init__(self, cfg: ModelConfig, *, pretrained: bool = False):
        super().__init__()
        weighted = has_backbone_weights(cfg.backbone_weights)
        frozen = cfg.backbone_frozen_stages if weighted else -1  # a random stem is not worth keeping
        self.backbone = ResNet(cfg.backbone_depth, cfg.backbone_base, frozen_stages=frozen)
        if pretrained and weighted:
            path = backbone_weights_file(cfg.backbone_weights, cfg.backbone_depth)
            load_backbone_weights(self.backbone, path)
        self.neck = Neck(self.backbone.channels, cfg.neck_level_channels)
        self.depthnet = DepthNet(self.neck.out_channels, cfg.depth_channels, cfg.depth_bins, cfg.context_channels,
                                 cfg.depth_blocks, dcn=cfg.depth_dcn)
        depths = depth_bin_centres(cfg.depth_min, cfg.depth_max, cfg.depth_step)
        self.register_buffer("depths", depths, persistent=False)
        self.stereo = TemporalStereo(self.backbone.channels, depths, channels=cfg.stereo_channels,
                                     groups=cfg.stereo_groups,
                                     k=cfg.stereo_k, sigma=cfg.stereo_sigma, uniform=cfg.stereo_uniform,
                                     head_widths=cfg.stereo_cost_widths) if cfg.stereo else None

    def matching_features(self, images: Tensor) -> Tensor:
        """Matching features of a frame ``[B, N, 3, H, W]`` -> ``[B, N, C_match, H/4, W/4]`` (the previous
        keyframe's)."""
        b, n = images.shape[:2]
        feats = self.backbone(images.flatten(0, 1))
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
        elif prev.match is None:  # the frame itself, with the caller's transforms (e.g. a dropped camera unseen)
            prev = prev._replace(match=match)
        fused = self.stereo(depth, match, intrinsics, img_aug, prev, (img_h, img_w))
        return EncoderOutput(fused, context, match, depth)
