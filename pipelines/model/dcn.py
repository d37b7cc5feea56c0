"""Modulated deformable convolution (DCNv2, Zhu et al. 2019) in plain torch: no compiled ops, CPU and CUDA alike.

Each output pixel's ``kh x kw`` taps are sampled bilinearly at their regular position plus a learned offset, scaled
by a learned mask in [0, 1], then contracted with the weight in one matmul. The layout is torchvision's
``deform_conv2d``'s (tested against it where torchvision imports, and against a per-pixel loop):

- ``offset [B, 2 K, Ho, Wo]``: ``(dy, dx)`` of tap ``k = i kw + j`` in channels ``2k, 2k + 1`` (pixels);
- ``mask [B, K, Ho, Wo]``;
- a sample outside the map reads zeros (each of its four bilinear corners that lies outside counts zero).

The reference's depth net has one, after its residual blocks (``ModulatedDeformConv2dPack``: offsets and mask from
a zero-initialised 3x3 conv, so training starts from the plain convolution with mask 0.5). The sampling runs in
float32 under autocast (:func:`pipelines.core.precision.full_precision`): bf16 positions would be ~0.25 px coarse.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipelines.core.precision import full_precision


def output_size(size: int, kernel: int, *, stride: int, padding: int, dilation: int) -> int:
    """Output length of a convolution along one axis."""
    return (size + 2 * padding - dilation * (kernel - 1) - 1) // stride + 1


def tap_positions(out: int, kernel: int, *, stride: int, padding: int, dilation: int, device: torch.device,
                  dtype: torch.dtype) -> Tensor:
    """Regular sampling position of every (tap, output index) along one axis: ``[kernel, out]`` (input pixels)."""
    base = torch.arange(out, device=device, dtype=dtype) * stride - padding
    return base[None] + (torch.arange(kernel, device=device, dtype=dtype) * dilation)[:, None]


def sample_bilinear(x: Tensor, py: Tensor, px: Tensor) -> Tensor:
    """``x [B, C, H, W]`` read at pixel positions ``py, px [B, K, Ho, Wo]`` (zeros outside): ``[B, C, K, Ho, Wo]``."""
    b, c, h, w = x.shape
    _, k, ho, wo = py.shape
    grid = torch.stack([(2 * px + 1) / w - 1, (2 * py + 1) / h - 1], -1).view(b, k * ho, wo, 2)  # B x KHo x Wo x 2
    out = F.grid_sample(x, grid.to(x.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.view(b, c, k, ho, wo)


@full_precision
def deform_conv2d(x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None = None, *,
                  stride: int = 1, padding: int = 0, dilation: int = 1) -> Tensor:
    """Modulated deformable convolution: ``x [B, Cin, H, W]``, ``offset [B, 2K, Ho, Wo]``, ``mask [B, K, Ho, Wo]``,
    ``weight [Cout, Cin, kh, kw]`` -> ``[B, Cout, Ho, Wo]``."""
    cout, cin, kh, kw = weight.shape
    ho = output_size(x.shape[2], kh, stride=stride, padding=padding, dilation=dilation)
    wo = output_size(x.shape[3], kw, stride=stride, padding=padding, dilation=dilation)
    pos = dict(stride=stride, padding=padding, dilation=dilation, device=x.device, dtype=offset.dtype)
    ty, tx = tap_positions(ho, kh, **pos), tap_positions(wo, kw, **pos)  # kh x Ho, kw x Wo
    base_y = ty[:, None, :, None].expand(kh, kw, ho, wo).reshape(1, kh * kw, ho, wo)
    base_x = tx[None, :, None, :].expand(kh, kw, ho, wo).reshape(1, kh * kw, ho, wo)
    cols = sample_bilinear(x, base_y + offset[:, 0::2], base_x + offset[:, 1::2])  # B x Cin x K x Ho x Wo
    cols = cols * mask[:, None].to(cols.dtype)
    out = torch.einsum("ock,bckhw->bohw", weight.reshape(cout, cin, kh * kw), cols)
    return out if bias is None else out + bias[None, :, None, None]


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer: offsets and mask predicted from the input by a zero-initialised conv of the same geometry
    (so it starts as the plain convolution with every mask 0.5), then :func:`deform_conv2d`.

    ``B x cin x H x W -> B x cout x Ho x Wo``; ``weight`` (and ``bias``) are a ``Conv2d``'s, so a plain
    convolution's weights load into it.
    """

    def __init__(self, cin: int, cout: int, kernel: int = 3, *, stride: int = 1, padding: int = 1,
                 dilation: int = 1, bias: bool = False):
        super().__init__()
        self.stride, self.padding, self.dilation, self.taps = stride, padding, dilation, kernel * kernel
        self.weight = nn.Parameter(torch.empty(cout, cin, kernel, kernel))
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)
        self.offset = nn.Conv2d(cin, 3 * self.taps, kernel, stride, padding, dilation, bias=True)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)

    def forward(self, x: Tensor) -> Tensor:
        o = self.offset(x)                                       # B x 3K x Ho x Wo
        offset, mask = o[:, :2 * self.taps], torch.sigmoid(o[:, 2 * self.taps:])
        return deform_conv2d(x, offset, mask, self.weight, self.bias, stride=self.stride, padding=self.padding,
                             dilation=self.dilation)
