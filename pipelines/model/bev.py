"""BEV-side networks: per-frame BEV layers (phase 1) and the BEV encoder + neck (phase 2 and single-frame model).

All maps are ``B x C x H x W`` in the :class:`pipelines.core.geometry.BevGrid` layout (rows along +y, columns along +x).
The layout is the reference's (Divadi/SOLOFusion's R50 config):

- :class:`FrameBevLayers` -- the per-frame "pre-process" stage (2 basic blocks) and a 2-layer 1x1 embed applied to
  every splatted BEV map before it is cached or fused (part of the encoder checkpoint, docs/DESIGN.md section 3).
- :class:`BevEncoder` -- a 3-stage residual net (strides 2, 2, 2) and a SECOND-FPN neck that brings its input and
  each stage back to the input's resolution (transposed convs by 1, 2, 4, 8) with ``out / 4`` channels each and
  concatenates them: the output has the BEV grid's resolution, the CenterPoint heatmap resolution.
  Paper widths (C = 80 BEV channels): stages ``(2C, 4C, 8C) = (160, 320, 640)``, neck ``4 x 64 = 256`` channels.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from pipelines.model.layers import bev_stage, conv_bn_relu, resample


class FrameBevLayers(nn.Module):
    """Per-frame BEV pre-process: a ``blocks``-block stage + a 1x1 embed (two conv, BN, ReLU layers), C -> C."""

    def __init__(self, channels: int = 80, blocks: int = 2):
        super().__init__()
        self.blocks = bev_stage(channels, channels, 1, blocks)
        self.embed = nn.Sequential(*[conv_bn_relu(channels, channels, 1, bias=True) for _ in range(2)])

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        """``B x C x H x W`` (one frame's splatted BEV map) -> ``B x C x H x W``."""
        return self.embed(self.blocks(bev))


class BevEncoder(nn.Module):
    """3-stage residual BEV net + SECOND-FPN neck over [input, stage 1, 2, 3]; output at the input resolution.

    Stage ``i`` has ``widths[i]`` channels and stride ``strides[i]`` relative to the previous stage (the reference:
    2, 2, 2). Each of the four maps is brought back to the input's size by a transposed conv (+ BN + ReLU) with
    ``out_ch / 4`` channels, and the four are concatenated.
    """

    def __init__(self, in_ch: int = 160, widths: Sequence[int] = (160, 320, 640),
                 strides: Sequence[int] = (2, 2, 2), blocks: int = 2, out_ch: int = 256):
        super().__init__()
        if len(widths) != 3 or len(strides) != 3 or out_ch % 4:
            raise ValueError(f"BevEncoder needs 3 stages and out_ch divisible by 4, got widths={widths}, "
                             f"strides={strides}, out_ch={out_ch}")
        chans = [in_ch, *widths]
        self.stages = nn.ModuleList(bev_stage(chans[i], chans[i + 1], strides[i], blocks) for i in range(3))
        ups = [math.prod(strides[:i]) for i in range(4)]  # 1, s0, s0 s1, s0 s1 s2
        self.neck = nn.ModuleList(resample(c, out_ch // 4, 1 / u) for c, u in zip(chans, ups))
        self.out_ch, self.step = out_ch, ups[-1]

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        """``B x in_ch x H x W`` -> ``B x out_ch x H x W`` (H, W multiples of the strides' product)."""
        if bev.shape[-2] % self.step or bev.shape[-1] % self.step:
            raise ValueError(f"BevEncoder: a {tuple(bev.shape[-2:])} map is not a multiple of its strides' {self.step}")
        feats = [bev]
        for stage in self.stages:
            feats.append(stage(feats[-1]))  # B x widths[i] x H_i x W_i
        return torch.cat([up(f) for up, f in zip(self.neck, feats)], dim=1)  # B x out_ch x H x W
