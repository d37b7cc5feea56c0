"""model/bev.py: phase 2 starts from phase 1's BEV encoder (every weight copied by name)."""
from __future__ import annotations

import torch

from conftest import REPO
from pipelines.core.config import load_config
from pipelines.model.encoder import EncoderModel
from pipelines.model.fusion import FusionDetector, init_from


def test_phase_two_takes_phase_ones_bev_encoder():
    cfg = load_config(REPO / "configs" / "tiny.toml")
    encoder = EncoderModel(cfg)
    fusion = FusionDetector(cfg, 2)
    copied = init_from(fusion, encoder.state_dict())
    assert any(k.startswith("bev_encoder.stages.0.") for k in copied)
    for k, v in encoder.bev_encoder.state_dict().items():
        assert torch.equal(fusion.bev_encoder.state_dict()[k], v), k
