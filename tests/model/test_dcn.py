"""DCNv2 in plain torch (pipelines/model/dcn.py) against a naive per-pixel loop, forward and backward, and against
torchvision.ops.deform_conv2d where torchvision imports."""
from __future__ import annotations

import math

import pytest
import torch

from pipelines.model.dcn import ModulatedDeformConv2d, deform_conv2d


def corner(x: torch.Tensor, b: int, c: int, y: int, xx: int) -> torch.Tensor:
    """One input value, zero outside the map."""
    h, w = x.shape[2:]
    return x[b, c, y, xx] if 0 <= y < h and 0 <= xx < w else x.new_zeros(())


def bilinear(x: torch.Tensor, b: int, c: int, py: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
    """Bilinear read at (py, px), each of the four corners zero where it lies outside the map."""
    y0, x0 = math.floor(float(py.detach())), math.floor(float(px.detach()))
    ly, lx = py - y0, px - x0
    return ((1 - ly) * (1 - lx) * corner(x, b, c, y0, x0) + (1 - ly) * lx * corner(x, b, c, y0, x0 + 1)
            + ly * (1 - lx) * corner(x, b, c, y0 + 1, x0) + ly * lx * corner(x, b, c, y0 + 1, x0 + 1))


def naive(x, offset, mask, weight, bias, stride, padding, dilation):
    """The definition, one output value at a time."""
    bsz, cin, h, w = x.shape
    cout, _, kh, kw = weight.shape
    ho, wo = offset.shape[2:]
    out = []
    for b in range(bsz):
        for o in range(cout):
            for oy in range(ho):
                for ox in range(wo):
                    acc = bias[o] if bias is not None else x.new_zeros(())
                    for i in range(kh):
                        for j in range(kw):
                            k = i * kw + j
                            py = oy * stride - padding + i * dilation + offset[b, 2 * k, oy, ox]
                            px = ox * stride - padding + j * dilation + offset[b, 2 * k + 1, oy, ox]
                            for c in range(cin):
                                acc = acc + weight[o, c, i, j] * mask[b, k, oy, ox] * bilinear(x, b, c, py, px)
                    out.append(acc)
    return torch.stack(out).view(bsz, cout, ho, wo)


def inputs(stride: int, padding: int, dilation: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 2, 5, 6, generator=g, dtype=torch.float64)
    ho = (5 + 2 * padding - dilation * 2 - 1) // stride + 1
    wo = (6 + 2 * padding - dilation * 2 - 1) // stride + 1
    offset = 1.5 * torch.randn(2, 18, ho, wo, generator=g, dtype=torch.float64)  # reaches past the border too
    mask = torch.rand(2, 9, ho, wo, generator=g, dtype=torch.float64)
    weight = torch.randn(3, 2, 3, 3, generator=g, dtype=torch.float64)
    bias = torch.randn(3, generator=g, dtype=torch.float64)
    return [t.requires_grad_() for t in (x, offset, mask, weight, bias)]


@pytest.mark.parametrize("stride,padding,dilation", [(1, 1, 1), (2, 1, 1), (1, 2, 2), (1, 0, 1)])
def test_forward_and_backward_equal_the_per_pixel_loop(stride, padding, dilation):
    a = inputs(stride, padding, dilation)
    b = [t.detach().clone().requires_grad_() for t in a]
    fast = deform_conv2d(*a, stride=stride, padding=padding, dilation=dilation)
    slow = naive(*b, stride, padding, dilation)
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(fast)
    (fast * g).sum().backward()
    (slow * g).sum().backward()
    for name, p, q in zip(("x", "offset", "mask", "weight", "bias"), a, b):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-8, atol=1e-8, msg=name)


def test_zero_offsets_and_unit_mask_are_the_plain_convolution():
    x, offset, mask, weight, bias = (t.detach() for t in inputs(1, 1, 1))
    got = deform_conv2d(x, torch.zeros_like(offset), torch.ones_like(mask), weight, bias, padding=1)
    torch.testing.assert_close(got, torch.nn.functional.conv2d(x, weight, bias, padding=1), rtol=1e-12, atol=1e-12)


def test_the_layer_starts_as_a_half_masked_convolution_and_learns_offsets():
    torch.manual_seed(0)
    layer = ModulatedDeformConv2d(4, 6, 3, padding=1)
    x = torch.randn(2, 4, 8, 8)
    want = 0.5 * torch.nn.functional.conv2d(x, layer.weight, padding=1)
    torch.testing.assert_close(layer(x), want, rtol=1e-5, atol=1e-5)
    layer(x).square().sum().backward()
    assert layer.offset.weight.grad.abs().sum() > 0 and layer.weight.grad.abs().sum() > 0


def test_equals_torchvision_where_it_imports():
    try:
        from torchvision.ops import deform_conv2d as tv_deform
        tv_deform(torch.zeros(1, 1, 3, 3), torch.zeros(1, 18, 3, 3), torch.zeros(1, 1, 3, 3), padding=1)
    except Exception as e:  # noqa: BLE001 - no torchvision, or its C++ ops do not load against this torch
        pytest.skip(f"torchvision.ops.deform_conv2d unavailable here: {type(e).__name__}")
    x, offset, mask, weight, bias = (t.detach().float() for t in inputs(1, 1, 1))
    want = tv_deform(x, offset, weight, bias, padding=1, mask=mask)
    torch.testing.assert_close(deform_conv2d(x, offset, mask, weight, bias, padding=1), want, rtol=1e-4, atol=1e-4)
