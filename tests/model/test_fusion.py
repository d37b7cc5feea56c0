"""model/fusion.py: phase 2 starts where phase 1 ends. Initialised from a phase-1 encoder, the fusion detector's
predictions on a volume are phase 1's single-frame predictions on its current map (bitwise, in eval and in train
mode, at any T), and one step of training moves the history's correction off zero; a checkpoint of the earlier
layout is refused in one line."""
from __future__ import annotations

import pytest
import torch

from conftest import REPO, randomised
from pipelines.core.config import config_to_dict, load_config
from pipelines.core.contract import StageError
from pipelines.model.checkpoints import fusion_model
from pipelines.model.encoder import EncoderModel
from pipelines.model.fusion import FusionDetector, init_from


def pair(frames: int):
    """A randomised phase-1 model, a phase-2 model initialised from it, and a volume ``B x (T+1) x C x H x W``."""
    cfg = load_config(REPO / "configs" / "tiny.toml")
    enc = randomised(EncoderModel(cfg))
    fus = FusionDetector(cfg, frames)
    copied = init_from(fus, enc.state_dict())
    assert {k.split(".")[0] for k in fus.state_dict() if k not in copied} == {"fusion"}  # the rest is phase 1's
    g = torch.Generator().manual_seed(1)
    volume = torch.rand(2, frames + 1, cfg.model.context_channels, cfg.grid.ny, cfg.grid.nx, generator=g)
    ages = torch.arange(frames + 1, dtype=torch.float32).expand(2, frames + 1) * 0.5
    return enc, fus, {"volume": volume, "ages": ages}


@pytest.mark.parametrize("frames", [0, 3])
@pytest.mark.parametrize("mode", ["eval", "train"])
def test_phase_two_at_step_zero_is_phase_one_on_the_current_map(frames, mode):
    enc, fus, batch = pair(frames)
    enc.train(mode == "train")
    fus.train(mode == "train")
    with torch.no_grad():
        single = enc.head(enc.bev_encoder(batch["volume"][:, 0]))
        fused = fus(batch)
    for a, b in zip(single, fused):
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_one_step_moves_the_history_correction_off_zero():
    _, fus, batch = pair(3)
    fus.train()
    opt = torch.optim.SGD(fus.parameters(), lr=0.1)
    loss = sum(t["heatmap"].sum() for t in fus(batch))
    loss.backward()
    assert (fus.fusion.fuse.weight.grad != 0).float().mean() > 0.5  # the zero conv's weights all learn at once
    opt.step()
    with torch.no_grad():
        delta = fus.fusion(batch["volume"], batch["ages"]) - batch["volume"][:, 0]
    assert delta.abs().max() > 0


def test_a_checkpoint_of_the_earlier_fusion_layout_is_refused_in_one_line():
    cfg = load_config(REPO / "configs" / "tiny.toml")
    c = cfg.model.context_channels
    old = FusionDetector(cfg, 1).state_dict()  # before: a conv-BN-ReLU to 2C and a 2C-wide BEV encoder input
    old["fusion.fuse.weight"] = torch.zeros(2 * c, 2 * c, 1, 1)
    old["bev_encoder.stages.0.0.conv1.weight"] = torch.zeros(cfg.model.bev_widths[0], 2 * c, 3, 3)
    ckpt = {"config": config_to_dict(cfg), "frames": 1, "model": old}
    with pytest.raises(StageError, match=r"size mismatch for .*needs phase 2 retrained") as e:
        fusion_model(ckpt, torch.device("cpu"))
    assert "\n" not in str(e.value)


def test_the_concat_fusion_is_fusion_channels_wide_and_re_initialises_what_reads_it():
    """``fusion = "concat"`` (the reference's form): the fused map is ``fusion_channels`` wide, the BEV encoder reads
    that width, and a phase-1 start copies everything but the fusion and the BEV encoder's tensors whose shape
    depends on its input width (as the reference's non-strict load leaves them at their initialisation)."""
    from pipelines.core.config import replace_section

    cfg = load_config(REPO / "configs" / "tiny.toml")
    cfg = replace_section(cfg, "model", fusion="concat", fusion_channels=2 * cfg.model.context_channels)
    enc, fus = randomised(EncoderModel(cfg)), FusionDetector(cfg, 2)
    copied = init_from(fus, enc.state_dict())
    fresh = {k for k in fus.state_dict() if k not in copied}
    widened = {k for k, v in fus.state_dict().items() if k.startswith("bev_encoder.")
               and v.shape != enc.state_dict()[k].shape}
    assert widened and fresh == {k for k in fus.state_dict() if k.startswith("fusion.")} | widened
    assert all(k.startswith(("bev_encoder.stages.0.", "bev_encoder.neck.0.")) for k in widened)
    c = cfg.model.context_channels
    volume = torch.rand(2, 3, c, cfg.grid.ny, cfg.grid.nx)
    assert fus.fusion(volume, torch.zeros(2, 3)).shape == (2, 2 * c, cfg.grid.ny, cfg.grid.nx)
