"""Parameter counts of this project's modules at the R50 config (configs/nuscenes-r50.toml), pinned so that a drift
shows. docs/DESIGN.md section 3.5 sets them beside the reference's (pipelines/model/reference_params.py)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pipelines.core.config import load_config
from pipelines.model.backbone import ResNet
from pipelines.model.encoder import EncoderModel
from pipelines.model.fusion import FusionDetector

R50 = Path(__file__).resolve().parents[2] / "configs" / "nuscenes-r50.toml"

PHASE1 = {
    "encoder.backbone": 23_508_032,        # torchvision's resnet50 without fc: the reference's too
    "encoder.neck": 1_967_104,             # SECOND-FPN 4 x 128 at stride 16: the reference's
    "encoder.depthnet": 4_991_751,         # the reference's 4,994,589 less its 11 constant camera numbers (33 vs 22)
    "encoder.stereo.neck": 9_888_512,      # SECOND-FPN 4 x 64 at stride 4 + 3x3 / 1x1: the reference's
    "encoder.stereo.head": 313,            # 1x1x1 8 -> 16 -> 8 -> 1: the reference's
    "bev_layers": 302_000,                 # pre-process 2 blocks + 2-layer embed: the reference's
    "bev_encoder": 22_359_392,             # strides 2, 2, 2 + SECOND-FPN 4 x 64: the reference's phase 1
    "head": 1_519_686,                     # CenterPoint, 6 tasks, 64 wide: the reference's
}
PHASE2 = {"fusion": 224_560,            # the reference's 224,800 less the biases of its two convs before BN (240)
          "bev_encoder": 22_594_912,       # input 160 (the fused width): the reference's phase 2
          "head": 1_519_686}


def counts(model: torch.nn.Module) -> dict[str, int]:
    """Parameters per group: the encoder's submodules (stereo split into neck and cost net), else top level."""
    out: dict[str, int] = {}
    for name, p in model.named_parameters():
        parts = name.split(".")
        depth = 3 if parts[:2] == ["encoder", "stereo"] else 2 if parts[0] == "encoder" else 1
        key = ".".join(parts[:depth])
        out[key] = out.get(key, 0) + p.numel()
    return out


@pytest.fixture(scope="module")
def r50():
    return load_config(R50)


def test_phase1_counts_at_the_r50_config(r50):
    with torch.device("meta"):
        model = EncoderModel(r50)
    assert counts(model) == PHASE1
    assert sum(PHASE1.values()) == 64_536_790      # the reference's phase 1: 64,539,628


def test_phase2_counts_at_the_r50_config(r50):
    with torch.device("meta"):
        model = FusionDetector(r50, 16)
    assert counts(model) == PHASE2


def test_the_end_to_end_phase2_is_the_reference_s_within_1_percent_per_module_group(r50):
    """The R50 config's end-to-end phase 2 (image side + fusion + BEV encoder + head) against the reference's phase 2
    (pipelines/model/reference_params.py), per module group and in all."""
    from pipelines.model import reference_params as rp
    from pipelines.model.end_to_end import EndToEndDetector

    with torch.device("meta"):
        model = EndToEndDetector(r50, 16)
    ours, ref = counts(model), rp.groups("phase2")
    pairs = {"encoder.backbone": ["img_backbone"], "encoder.neck": ["img_neck"], "encoder.depthnet": ["depth_net"],
             "encoder.stereo.neck": ["stereo_neck"], "encoder.stereo.head": ["similarity_net"],
             "bev_layers": ["pre_process", "embed"], "fusion": ["history_fusion"],
             "bev_encoder": ["img_bev_encoder_backbone", "img_bev_encoder_neck"], "head": ["pts_bbox_head"]}
    assert set(pairs) == set(ours)
    for group, names in pairs.items():
        theirs = sum(ref[n] for n in names)
        assert abs(ours[group] - theirs) <= 0.01 * theirs, (group, ours[group], theirs)
    assert abs(sum(ours.values()) - sum(ref.values())) <= 0.001 * sum(ref.values())


def test_the_frozen_stem_is_the_reference_s_9536_parameters(r50):
    with torch.device("meta"):
        net = ResNet(50, 64, frozen_stages=r50.model.backbone_frozen_stages)
    frozen = sum(p.numel() for p in net.parameters() if not p.requires_grad)
    assert frozen == 64 * 3 * 7 * 7 + 2 * 64 == 9536      # conv1 + bn1
