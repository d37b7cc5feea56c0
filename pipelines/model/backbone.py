"""Image encoder: a ResNet written out with torchvision's state-dict names, and its two necks.

- :class:`ResNet` (depth 18 / 34 / 50 / 101) -> features at strides 4, 8, 16, 32; ``base`` scales every
  width for CPU configs (64 = torchvision, so its checkpoints load with :func:`load_backbone_weights`).
- :class:`Neck`: every level resampled to stride 16, concatenated, fused by a 1x1 conv (depth net input).
- :class:`StereoNeck`: a small FPN over the *detached* stride 4 / 8 / 16 levels -> 64-channel
  L2-normalised matching features at stride 4 (temporal stereo).

All modules take images / features with cameras folded into the batch: ``M = B * N``.
Images are expected normalised by the caller (ImageNet mean / std for torchvision weights).
"""
from __future__ import annotations

import pickle
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipelines.core.contract import StageError
from pipelines.model.layers import BasicBlock, conv_bn_relu, projection, resample, resize_to


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (carries the stride, torchvision "v1.5"), 1x1 expand x4, + shortcut (ResNet-50/101)."""

    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = projection(cin, planes * 4, stride)

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


# depth -> (block, blocks per stage), as in He et al. 2016
RESNET_LAYOUTS: dict[int, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
    101: (Bottleneck, (3, 4, 23, 3)),
}


class ResNet(nn.Module):
    """ResNet trunk without the classifier: ``[M, 3, H, W]`` -> 4 maps at strides 4, 8, 16, 32.

    ``channels`` holds their widths (ResNet-50, base 64: 256, 512, 1024, 2048). H, W must be multiples of 32.
    """

    def __init__(self, depth: int = 50, base: int = 64):
        super().__init__()
        if depth not in RESNET_LAYOUTS:
            raise StageError(f"model.backbone_depth: {depth} is not one of {sorted(RESNET_LAYOUTS)}")
        block, counts = RESNET_LAYOUTS[depth]
        self.conv1 = nn.Conv2d(3, base, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(base)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin, widths = base, []
        for i, count in enumerate(counts):
            planes = base * 2 ** i
            blocks = [block(cin if j == 0 else planes * block.expansion, planes, 2 if (i > 0 and j == 0) else 1)
                      for j in range(count)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            cin = planes * block.expansion
            widths.append(cin)
        self.channels = tuple(widths)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor, levels: int = 4) -> list[Tensor]:
        """The first ``levels`` maps (strides 4, 8, 16, 32)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4)[:levels]:
            x = layer(x)
            out.append(x)
        return out


def load_backbone_weights(model: ResNet, path: str | Path) -> None:
    """Load a local torchvision-layout ResNet state dict (``fc.*`` ignored, every backbone key required).

    Read with ``torch.load(weights_only=True)``: pickled objects other than tensors are refused.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise StageError(f"{path}: backbone checkpoint not found; set model.backbone_weights to a local file") from None
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise StageError(f"{path}: not a weights-only torch state dict ({first})") from None
    if not isinstance(state, dict):
        raise StageError(f"{path}: expected a state dict of tensors, got {type(state).__name__}")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as e:  # a key with the wrong shape
        raise StageError(f"{path}: {str(e).strip().splitlines()[-1].strip()}") from None
    if result.missing_keys or result.unexpected_keys:
        what = "missing key" if result.missing_keys else "unexpected key"
        key = (result.missing_keys or result.unexpected_keys)[0]
        raise StageError(f"{path}: {what} '{key}' for a ResNet with stage widths {model.channels}")


# ----------------------------------------------------------------------------- necks
class Neck(nn.Module):
    """Backbone levels (strides 4, 8, 16, 32) -> one stride-16 map ``[M, out_channels, H/16, W/16]``.

    Each level is resampled to stride 16 with ``level_channels`` (SECOND-FPN style), the four are
    concatenated and fused by a 1x1 conv.
    """

    def __init__(self, in_channels: tuple[int, ...], level_channels: int = 128, out_channels: int = 512,
                 strides: tuple[int, ...] = (4, 8, 16, 32)):
        super().__init__()
        self.levels = nn.ModuleList([resample(c, level_channels, 16 / s) for c, s in zip(in_channels, strides)])
        self.fuse = conv_bn_relu(level_channels * len(in_channels), out_channels, 1)

    def forward(self, feats: list[Tensor]) -> Tensor:
        return self.fuse(torch.cat([level(f) for level, f in zip(self.levels, feats)], 1))


class StereoNeck(nn.Module):
    """Small FPN on detached stride 4 / 8 / 16 features -> ``[M, channels, H/4, W/4]``, unit L2 norm per pixel.

    Detached: the matching loss path does not train the backbone (the paper's short-term stereo branch).
    """

    def __init__(self, in_channels: tuple[int, int, int], channels: int = 64):
        super().__init__()
        self.lateral = nn.ModuleList([nn.Conv2d(c, channels, 1) for c in in_channels])
        self.out = nn.Conv2d(channels, channels, 3, 1, 1)

    def forward(self, feats: list[Tensor]) -> Tensor:
        x = self.lateral[-1](feats[len(self.lateral) - 1].detach())
        for i in range(len(self.lateral) - 2, -1, -1):
            f = feats[i].detach()
            x = resize_to(x, f) + self.lateral[i](f)
        return F.normalize(self.out(x), dim=1)
