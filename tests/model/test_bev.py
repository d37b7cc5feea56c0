"""model/bev.py: the bearing channels of ``[model] bev_bearing`` (exact values, where they enter, what they cost)."""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from conftest import REPO
from pipelines.core.config import load_config
from pipelines.core.geometry import BevGrid
from pipelines.model.bev import BEARING_CHANNELS, BevEncoder, bearing_map
from pipelines.model.encoder import EncoderModel
from pipelines.model.fusion import FusionDetector, init_from

GRID = BevGrid(x_min=-4.0, x_max=4.0, y_min=-4.0, y_max=4.0, cell=2.0)  # 4 x 4 cells, centres at +-1, +-3 m


def test_bearing_map_is_the_cos_and_sin_of_each_cell_centres_bearing():
    b = bearing_map(GRID).numpy()
    assert b.shape == (2, 4, 4)
    # row i runs along +y, column j along +x: cell (row 2, col 3) has its centre at (3, 1) m
    np.testing.assert_allclose(b[:, 2, 3], [3 / np.hypot(3, 1), 1 / np.hypot(3, 1)], rtol=1e-6)
    np.testing.assert_allclose(b[:, 0, 0], [-np.sqrt(0.5), -np.sqrt(0.5)], rtol=1e-6)  # (-3, -3): behind, right
    np.testing.assert_allclose((b ** 2).sum(0), 1.0, rtol=1e-6)


def test_the_bev_encoder_reads_the_bearing_as_two_more_inputs():
    torch.manual_seed(0)
    plain = BevEncoder(3, widths=(4, 4, 4), strides=(1, 1, 1), out_ch=8).eval()
    with_bearing = BevEncoder(3, widths=(4, 4, 4), strides=(1, 1, 1), out_ch=8, bearing=GRID).eval()
    assert with_bearing.stages[0][0].conv1.in_channels == 3 + BEARING_CHANNELS
    assert set(with_bearing.state_dict()) == set(plain.state_dict())  # derived from the grid: not saved
    x = torch.zeros(2, 3, 4, 4)
    assert torch.equal(with_bearing.with_bearing(x)[:, 3:], bearing_map(GRID).expand(2, -1, -1, -1))
    assert not torch.allclose(with_bearing(x)[0, :, 0, 0], with_bearing(x)[0, :, 3, 3])  # where is now seen
    assert plain(x).shape == with_bearing(x).shape == (2, 8, 4, 4)


def test_phase_two_takes_phase_ones_bev_encoder_with_its_bearing_inputs():
    cfg = load_config(REPO / "configs" / "tiny.toml")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, bev_bearing=True))
    encoder = EncoderModel(cfg)
    fusion = FusionDetector(cfg, 2)
    copied = init_from(fusion, encoder.state_dict())
    assert any(k.startswith("bev_encoder.stages.0.") for k in copied)
    for k, v in encoder.bev_encoder.state_dict().items():
        assert torch.equal(fusion.bev_encoder.state_dict()[k], v), k
