"""BEV-side networks: per-frame BEV layers (phase 1) and the BEV encoder + neck (phase 2 and single-frame model).

All maps are ``B x C x H x W`` in the :class:`pipelines.core.geometry.BevGrid` layout (rows along +y, columns along +x).

- :class:`FrameBevLayers` -- the per-frame "pre-process" blocks and 1x1 embed applied to every splatted BEV map
  before it is cached or fused (part of the encoder checkpoint, docs/DESIGN.md section 3).
- :class:`BevEncoder` -- a 3-stage residual net (strides 1, 2, 2 relative to its input) and an FPN-style neck
  that upsamples the last stage back to stride 1 and fuses it with the first: the output has the input's
  resolution (the BEV grid, 128 x 128 at 0.8 m), which is also the CenterPoint heatmap resolution.
  Paper widths (C = 80 BEV channels): stages ``(2C, 4C, 8C) = (160, 320, 640)``, neck ``256`` channels.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from pipelines.model.layers import BasicBlock, conv_bn_relu, resize_to


def residual_stage(in_ch: int, out_ch: int, stride: int, blocks: int) -> nn.Sequential:
    """``blocks`` basic blocks, the first one carrying the stride and the channel change."""
    return nn.Sequential(BasicBlock(in_ch, out_ch, stride),
                         *[BasicBlock(out_ch, out_ch) for _ in range(blocks - 1)])


class FrameBevLayers(nn.Module):
    """Per-frame BEV pre-process: ``blocks`` residual 3x3 blocks + a 1x1 embed (conv, BN, ReLU), C -> C."""

    def __init__(self, channels: int = 80, blocks: int = 2):
        super().__init__()
        self.blocks = nn.Sequential(*[BasicBlock(channels, channels) for _ in range(blocks)])
        self.embed = conv_bn_relu(channels, channels, kernel=1)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        """``B x C x H x W`` (one frame's splatted BEV map) -> ``B x C x H x W``."""
        return self.embed(self.blocks(bev))


class BevEncoder(nn.Module):
    """3-stage residual BEV net + FPN-style neck; output at the input resolution.

    Stage ``i`` has ``widths[i]`` channels and stride ``strides[i]`` relative to the previous stage
    (default 1, 2, 2: stride 1, 2, 4 of the BEV grid). The neck upsamples the last stage bilinearly to the
    first stage's size, concatenates the two, and applies two 3x3 conv-BN-ReLU layers -> ``out_ch``.
    """

    def __init__(self, in_ch: int = 160, widths: Sequence[int] = (160, 320, 640),
                 strides: Sequence[int] = (1, 2, 2), blocks: int = 2, out_ch: int = 256):
        super().__init__()
        if len(widths) != 3 or len(strides) != 3:
            raise ValueError(f"BevEncoder needs 3 stages, got widths={widths}, strides={strides}")
        chans = [in_ch, *widths]
        self.stages = nn.ModuleList(residual_stage(chans[i], chans[i + 1], strides[i], blocks) for i in range(3))
        self.neck = nn.Sequential(conv_bn_relu(widths[0] + widths[2], out_ch), conv_bn_relu(out_ch, out_ch))
        self.out_ch = out_ch

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        """``B x in_ch x H x W`` -> ``B x out_ch x H' x W'`` (H' = H / strides[0]; = H with the defaults)."""
        feats = []
        x = bev
        for stage in self.stages:
            x = stage(x)  # B x widths[i] x H_i x W_i
            feats.append(x)
        first, last = feats[0], feats[-1]
        up = resize_to(last, first)  # B x w2 x H' x W'
        return self.neck(torch.cat([first, up], dim=1))  # B x out_ch x H' x W'
