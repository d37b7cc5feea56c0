"""The building blocks every network of the model is made of, each with one owner (as detectron2's ``layers/``).

- :func:`conv_bn_relu`: a 2D conv (same padding), BatchNorm, ReLU;
- :class:`BasicBlock`: the ResNet basic block, torchvision's parameter names (``conv1 bn1 conv2 bn2 downsample``);
  the image backbone, the depth net, the per-frame BEV layers and the BEV encoder all use it;
- :func:`projection`: the 1x1 conv + BN shortcut of a block whose shape changes;
- :func:`bev_stage`: a stage of the reference's BEV-side ResNet (``ResNetForBEVDet``): basic blocks whose first
  shortcut is a plain 3x3 conv; the depth net's blocks, the per-frame BEV layers and the BEV encoder use it;
- :func:`resample`: a strided (down) or transposed (up) conv + BN + ReLU by an integer factor (the necks);

Checkpoints written before the blocks had one owner named the BEV blocks' shortcut ``shortcut``; loading them
renames those keys (:func:`rename_legacy_keys`), so old encoder and phase-2 checkpoints still load.
"""
from __future__ import annotations

from torch import Tensor, nn

LEGACY_NAMES = ((".shortcut.", ".downsample."),)   # (old, new) parts of parameter names


def conv_bn_relu(cin: int, cout: int, kernel: int = 3, stride: int = 1, *, bias: bool = False) -> nn.Sequential:
    """Conv (same padding for odd kernels) + BatchNorm + ReLU: ``B x cin x H x W -> B x cout x H/s x W/s``.

    ``bias``: the conv keeps a bias before the BN (redundant, but the reference's BEV embed has one)."""
    conv = nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=bias)
    return nn.Sequential(conv, nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def projection(cin: int, cout: int, stride: int) -> nn.Sequential | None:
    """The 1x1 projection shortcut (``0`` conv, ``1`` BN), None where the identity fits."""
    if stride == 1 and cin == cout:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))


def bev_stage(cin: int, cout: int, stride: int, blocks: int) -> nn.Sequential:
    """``blocks`` basic blocks, the first carrying the stride, the channel change and a 3x3 conv shortcut (with
    bias, no BN: the reference's ``ResNetForBEVDet``, even where the shape does not change):
    ``B x cin x H x W -> B x cout x H/s x W/s``."""
    first = BasicBlock(cin, cout, stride, conv_shortcut=True)
    return nn.Sequential(first, *[BasicBlock(cout, cout) for _ in range(blocks - 1)])


def rename_legacy_keys(state: dict) -> dict:
    """A state dict with the parameter names of :data:`LEGACY_NAMES` renamed to today's (other keys as they are)."""
    out = {}
    for key, value in state.items():
        for old, new in LEGACY_NAMES:
            key = key.replace(old, new)
        out[key] = value
    return out


class BasicBlock(nn.Module):
    """Two 3x3 convs + shortcut (ResNet-18/34, the BEV nets): ``B x cin x H x W -> B x planes x H/s x W/s``."""

    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, *, conv_shortcut: bool = False):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = nn.Conv2d(cin, planes, 3, stride, 1) if conv_shortcut else projection(cin, planes, stride)

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # noqa: ANN001 - torch's hook signature
        """Old checkpoints' ``shortcut.*`` keys of this block load as ``downsample.*``."""
        for key in [k for k in state_dict if k.startswith(prefix + "shortcut.")]:
            state_dict[prefix + "downsample." + key[len(prefix + "shortcut."):]] = state_dict.pop(key)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def resample(cin: int, cout: int, factor: float) -> nn.Sequential:
    """Change resolution by ``factor`` (>= 1: strided conv down, < 1: transposed conv up) + BN + ReLU."""
    if factor >= 1:
        conv: nn.Module = nn.Conv2d(cin, cout, int(factor), int(factor), bias=False)
    else:
        conv = nn.ConvTranspose2d(cin, cout, int(round(1 / factor)), int(round(1 / factor)), bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

