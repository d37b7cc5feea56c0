"""model/end_to_end.py: the end-to-end phase 2 starts where phase 1 ends. Initialised from a phase-1 model with the
residual fusion, its predictions and depth on a batch of images are phase 1's (bitwise, eval and train mode, any T);
its weights split into an encoder checkpoint's and a fusion detector's by prefix; its loss trains the image side."""
from __future__ import annotations

import pytest
import torch

from conftest import REPO
from pipelines.core.config import load_config, replace_section
from pipelines.model.encoder import EncoderModel
from pipelines.model.end_to_end import FUSION_SIDE, IMAGE_SIDE, EndToEndDetector, split_weights
from pipelines.model.fusion import FusionDetector, init_from


def image_batch(cfg, frames: int) -> dict:
    """A batch of 1 with random images (current, previous), identity augmentations and a random history."""
    g = torch.Generator().manual_seed(2)
    n, (h, w) = 6, (32, 96)
    k = torch.tensor([[60.0, 0, 48], [0, 60.0, 16], [0, 0, 1]]).expand(1, n, 3, 3)
    ego = torch.eye(4).expand(1, n, 4, 4).clone()
    ego[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])   # camera looking along +x
    return {"images": torch.randn(1, 2, n, 3, h, w, generator=g), "intrinsics": k, "prev_intrinsics": k,
            "sensor2ego": ego, "cam2bev": ego, "ida": torch.eye(3).expand(1, n, 3, 3),
            "curr2prev": torch.eye(4).expand(1, n, n, 4, 4),
            "history": torch.rand(1, frames, cfg.model.context_channels, cfg.grid.ny, cfg.grid.nx, generator=g),
            "ages": torch.arange(frames + 1, dtype=torch.float32)[None] * 0.5}


@pytest.fixture(scope="module")
def cfg():
    cfg = load_config(REPO / "configs" / "tiny.toml")
    cfg = replace_section(cfg, "data", image_size=[32, 96])
    return replace_section(cfg, "grid", cell=1.6)


def perturbed(model: torch.nn.Module) -> torch.nn.Module:
    """``model`` with every BatchNorm's statistics and affine moved off their defaults (its convolutions keep their
    seeded random init: finite through a whole ResNet, unlike :func:`conftest.randomised`)."""
    torch.manual_seed(0)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            with torch.no_grad():
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.normal_(1, 0.1)
                m.bias.normal_(0, 0.1)
    return model


@pytest.mark.parametrize("mode, frames", [("eval", 2), ("train", 0)])
def test_at_step_zero_it_is_phase_one(cfg, mode, frames):
    enc = perturbed(EncoderModel(cfg))
    e2e = EndToEndDetector(cfg, frames)
    copied = init_from(e2e, enc.state_dict())
    assert {k.split(".")[0] for k in e2e.state_dict() if k not in copied} == {"fusion"}
    batch = image_batch(cfg, frames)
    enc.train(mode == "train")
    e2e.train(mode == "train")
    with torch.no_grad():
        want, got = enc(batch), e2e(batch)
    assert torch.equal(want.depth_logits, got.depth_logits)
    for a, b in zip(want.preds, got.preds):
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_its_weights_split_into_an_encoder_s_and_a_fusion_detector_s(cfg):
    e2e = EndToEndDetector(replace_section(cfg, "model", fusion="concat"), 2)
    state = e2e.state_dict()
    image, fusion = split_weights(state, IMAGE_SIDE), split_weights(state, FUSION_SIDE)
    assert image.keys() | fusion.keys() == state.keys() and not image.keys() & fusion.keys()
    assert image.keys() <= EncoderModel(cfg).state_dict().keys()
    FusionDetector(e2e.cfg, 2).load_state_dict(fusion)              # strict: the same modules, shapes and names


def test_the_loss_trains_the_image_side(cfg):
    """The current keyframe's map keeps its graph: backbone and depth net get gradients from the detection loss."""
    e2e = EndToEndDetector(cfg, 2).train()
    loss = sum(t["heatmap"].sum() for t in e2e(image_batch(cfg, 2)).preds)
    loss.backward()
    for part in (e2e.encoder.backbone, e2e.encoder.depthnet, e2e.bev_layers):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())
