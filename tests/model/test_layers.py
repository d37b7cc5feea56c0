"""model/layers.py: the one BasicBlock, and checkpoints from before it had one owner (``shortcut.*``) still load."""
from __future__ import annotations

import torch

from conftest import REPO
from pipelines.core.config import load_config
from pipelines.model.bev import BevEncoder, FrameBevLayers
from pipelines.model.checkpoints import trained_weights, weights_name
from pipelines.model.fusion import FusionDetector, init_from
from pipelines.model.layers import BasicBlock, rename_legacy_keys


def legacy(state: dict) -> dict:
    """A state dict as it was written before one BasicBlock: the BEV blocks' projections named ``shortcut``."""
    return {k.replace(".downsample.", ".shortcut."): v for k, v in state.items()}


def randomised(model: torch.nn.Module) -> torch.nn.Module:
    torch.manual_seed(0)
    for p in model.state_dict().values():
        if p.is_floating_point():
            p.copy_(torch.rand_like(p) + 0.5)  # positive: BN variances stay valid
    return model.eval()


def test_an_old_bev_encoder_state_loads_into_the_one_block():
    ref = randomised(BevEncoder(8, widths=(8, 16, 32), out_ch=16))
    old = legacy(ref.state_dict())
    assert any(".shortcut." in k for k in old) and not any(".downsample." in k for k in old)
    model = BevEncoder(8, widths=(8, 16, 32), out_ch=16).eval()
    model.load_state_dict(old, strict=True)
    x = torch.randn(2, 8, 16, 16)
    torch.testing.assert_close(model(x), ref(x), rtol=0, atol=0)


def test_rename_legacy_keys_and_init_from_read_old_names():
    cfg = load_config(REPO / "configs" / "tiny.toml")
    ref = randomised(FusionDetector(cfg, 1))
    old = legacy(ref.state_dict())
    assert rename_legacy_keys(old).keys() == ref.state_dict().keys()
    fresh = FusionDetector(cfg, 1)
    copied = init_from(fresh, old)
    assert len(copied) == len(ref.state_dict())
    assert all(torch.equal(fresh.state_dict()[k], v) for k, v in ref.state_dict().items())


def test_the_block_keeps_torchvision_names_and_shapes():
    block = BasicBlock(8, 16, stride=2)
    names = set(block.state_dict())
    assert {"conv1.weight", "bn1.weight", "conv2.weight", "bn2.running_mean", "downsample.0.weight",
            "downsample.1.weight"} <= names
    assert block(torch.randn(1, 8, 10, 10)).shape == (1, 16, 5, 5)
    assert BasicBlock(8, 8).downsample is None
    assert isinstance(BasicBlock(8, 8, conv_shortcut=True).downsample, torch.nn.Conv2d)
    layers = FrameBevLayers(8)  # the reference's pre-process: its first block's shortcut is a 3x3 conv with bias
    assert [k for k in layers.state_dict() if "downsample" in k] == ["blocks.0.downsample.weight",
                                                                     "blocks.0.downsample.bias"]


def test_trained_weights_prefer_ema_and_rename_old_keys():
    w = {"a.shortcut.0.weight": torch.zeros(1)}
    e = {"a.shortcut.0.weight": torch.ones(1)}
    assert weights_name({"model": w, "ema": None}) == "model"
    assert weights_name({"model": w, "ema": e}) == "ema"
    assert list(trained_weights({"model": w, "ema": e})) == ["a.downsample.0.weight"]
    assert float(trained_weights({"model": w, "ema": e})["a.downsample.0.weight"]) == 1.0
