"""Image encoder: a ResNet written out with torchvision's state-dict names, and its two necks.

- :class:`ResNet` (depth 18 / 34 / 50 / 101) -> features at strides 4, 8, 16, 32; ``base`` scales every
  width for CPU configs (64 = torchvision, so its checkpoints load with :func:`load_backbone_weights`).
- :func:`backbone_weights_file`: the file ``model.backbone_weights`` names (``"imagenet"``: torchvision's ImageNet
  file in the torch hub cache, :func:`imagenet_file`; ``""`` / ``"none"``: none), refused in one line when absent.
- :class:`Neck`: every level resampled to stride 16 and concatenated (the depth net's input).
- :class:`StereoNeck`: a SECOND-FPN over the *detached* 4 levels to stride 4, then 3x3 / 1x1 convs -> 64-channel
  matching features, L2-normalised (temporal stereo).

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
from pipelines.model.layers import BasicBlock, conv_bn_relu, projection, resample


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

    def __init__(self, depth: int = 50, base: int = 64, *, frozen_stages: int = -1):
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
        self.frozen_stages = frozen_stages
        self._init_weights()
        for p in self.frozen_parameters():
            p.requires_grad_(False)

    def frozen_modules(self) -> list[nn.Module]:
        """The stem (``frozen_stages >= 0``) and stages 1..frozen_stages, as mmdet's ResNet freezes them."""
        stem = [self.conv1, self.bn1] if self.frozen_stages >= 0 else []
        return stem + [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]

    def frozen_parameters(self) -> list[nn.Parameter]:
        return [p for m in self.frozen_modules() for p in m.parameters()]

    def train(self, mode: bool = True) -> ResNet:
        """Train mode, but the frozen modules' BatchNorms keep their running statistics (eval mode)."""
        super().train(mode)
        for m in self.frozen_modules():
            m.eval()
        return self

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> list[Tensor]:
        """``[M, 3, H, W]`` -> the 4 maps ``[M, channels[i], H / 2^(i+2), W / 2^(i+2)]`` (strides 4, 8, 16, 32)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
            out.append(x)
        return out


# ----------------------------------------------------------------------------- ImageNet weights
IMAGENET = "imagenet"         # model.backbone_weights: torchvision's ImageNet file from the torch hub cache
NO_WEIGHTS = ("", "none")     # model.backbone_weights: from scratch ("" the synthetic configs', "none" on purpose)
IMAGENET_URL = "https://download.pytorch.org/models/"
# torchvision's ResNet IMAGENET1K_V1 files (torchvision.models.resnet*; mmcv's ``torchvision://resnet50``, which
# the reference loads, is resnet50-0676ba61.pth), as torch.hub names them in its checkpoints folder
IMAGENET_FILES = {18: "resnet18-f37072fd.pth", 34: "resnet34-b627a593.pth", 50: "resnet50-0676ba61.pth",
                  101: "resnet101-63fe2227.pth"}


def has_backbone_weights(spec: str) -> bool:
    """Whether ``model.backbone_weights`` starts the backbone from weights (a path or ``"imagenet"``)."""
    return spec not in NO_WEIGHTS


def imagenet_file(depth: int) -> Path:
    """Where torch.hub keeps torchvision's ImageNet ResNet-``depth``: ``$TORCH_HOME/hub/checkpoints/<file>``
    (``torch.hub.get_dir()``, by default ``~/.cache/torch/hub``). Nothing is downloaded."""
    name = IMAGENET_FILES.get(depth)
    if name is None:
        raise StageError(f'model.backbone_weights = "{IMAGENET}": no torchvision ImageNet file is known for '
                         f"ResNet-{depth} (known: {sorted(IMAGENET_FILES)}); set a local checkpoint path or \"none\"")
    return Path(torch.hub.get_dir()) / "checkpoints" / name


def backbone_weights_file(spec: str, depth: int) -> Path | None:
    """The file ``model.backbone_weights`` names: None for ``""`` / ``"none"``, :func:`imagenet_file` for
    ``"imagenet"``, else the path itself; a file that is not there is refused in one line saying how to get it."""
    if not has_backbone_weights(spec):
        return None
    path = imagenet_file(depth) if spec == IMAGENET else Path(spec)
    if not path.is_file():
        raise StageError(missing_weights_line(spec, path, depth))
    return path


def missing_weights_line(spec: str, path: Path, depth: int) -> str:
    """The refusal of an absent weights file: the key, the path looked for and how to get the file there."""
    if spec != IMAGENET:
        return (f'model.backbone_weights = "{spec}": backbone checkpoint not found; set it to a local file, '
                f'"{IMAGENET}" or "none"')
    fetch = f"import torchvision; torchvision.models.resnet{depth}(weights='IMAGENET1K_V1')"
    return (f'model.backbone_weights = "{IMAGENET}": {path} not found (nothing is downloaded); get it on a machine '
            f'with network by `python -c "{fetch}"` (torch hub saves it as {path.name}) or from '
            f"{IMAGENET_URL}{path.name}, and put it in {path.parent}")


def load_backbone_weights(model: ResNet, path: str | Path) -> None:
    """Load a local torchvision-layout ResNet state dict (``fc.*`` ignored, every backbone key required).

    Read with ``torch.load(weights_only=True)``: pickled objects other than tensors are refused.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise StageError(f"{path}: backbone checkpoint not found; set model.backbone_weights to a local file, "
                         f'"{IMAGENET}" or "none"') from None
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise StageError(f"{path}: not a weights-only torch state dict ({first})") from None
    if not isinstance(state, dict):
        raise StageError(f"{path}: expected a state dict of tensors, got {type(state).__name__}")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    bad = first_bad_key(model.state_dict(), state)
    if bad:
        raise StageError(f"model.backbone_weights {path}: {bad}; the backbone is a torchvision-layout ResNet with "
                         f"stage widths {model.channels} (torchvision's files fit model.backbone_base = 64)")
    model.load_state_dict(state, strict=False)  # only num_batches_tracked may be absent (older checkpoints)


def first_bad_key(expected: dict[str, Tensor], state: dict) -> str | None:
    """What is wrong with the first key, in the model's order, that is missing or misshaped; then the first
    unexpected key; None when ``state`` fits (``num_batches_tracked`` counters may be absent)."""
    for key, want in expected.items():
        got = state.get(key)
        if got is None and not key.endswith("num_batches_tracked"):
            return f"missing key '{key}' (expected shape {tuple(want.shape)})"
        if got is not None and (not isinstance(got, Tensor) or got.shape != want.shape):
            shape = tuple(got.shape) if isinstance(got, Tensor) else type(got).__name__
            return f"key '{key}' has shape {shape}, expected {tuple(want.shape)}"
    extra = [k for k in state if k not in expected]
    return f"unexpected key '{extra[0]}'" if extra else None


# ----------------------------------------------------------------------------- necks
class Neck(nn.Module):
    """Backbone levels (strides 4, 8, 16, 32) -> one stride-16 map ``[M, 4 level_channels, H/16, W/16]``.

    The reference's SECOND-FPN image neck: each level is resampled to stride 16 with ``level_channels`` (strided
    or transposed conv + BN + ReLU) and the four are concatenated.
    """

    def __init__(self, in_channels: tuple[int, ...], level_channels: int = 128,
                 strides: tuple[int, ...] = (4, 8, 16, 32)):
        super().__init__()
        self.levels = nn.ModuleList([resample(c, level_channels, 16 / s) for c, s in zip(in_channels, strides)])
        self.out_channels = level_channels * len(in_channels)

    def forward(self, feats: list[Tensor]) -> Tensor:
        return torch.cat([level(f) for level, f in zip(self.levels, feats)], 1)  # M x 4 level x H/16 x W/16


class StereoNeck(nn.Module):
    """The reference's stereo neck: a SECOND-FPN over the *detached* 4 levels, each brought to stride 4 with
    ``channels`` (transposed convs by 1, 2, 4, 8), concatenated, then 3x3 conv-BN-ReLU to ``2 channels`` and a
    1x1 conv to ``channels``: ``[M, channels, H/4, W/4]`` matching features, unit L2 norm per pixel (as the
    reference's ``image_encoder`` normalises them).

    Detached: the matching loss path does not train the backbone (the paper's short-term stereo branch).
    """

    def __init__(self, in_channels: tuple[int, ...], channels: int = 64, strides: tuple[int, ...] = (4, 8, 16, 32)):
        super().__init__()
        self.levels = nn.ModuleList([resample(c, channels, 4 / s) for c, s in zip(in_channels, strides)])
        n = len(in_channels) * channels
        self.out = nn.Sequential(conv_bn_relu(n, n // 2, 3), nn.Conv2d(n // 2, channels, 1, bias=False))

    def forward(self, feats: list[Tensor]) -> Tensor:
        ups = [level(f.detach()) for level, f in zip(self.levels, feats)]  # each M x channels x H/4 x W/4
        return F.normalize(self.out(torch.cat(ups, 1)), dim=1, eps=1e-5)
