"""pipelines/model/reference_params.py: hand-derived pins of the reference SOLOFusion R50's parameter counts, a few
of its formulas against the same layers built in plain torch (on the meta device: shapes only), and its script
(benchmarks/probes/reference_params.py)."""
import json
import subprocess
import sys

import torch
from torch import nn

from conftest import REPO
from pipelines.model import reference_params as rp


def numel(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_hand_pins():
    assert rp.img_backbone() == 23_508_032                   # torchvision resnet50 less fc (2048 * 1000 + 1000)
    assert rp.fpn_level(256, 128, 0.25) == 256 * 128 * 16 + 2 * 128  # img_neck level 0: 4x4 stride-4 conv, BN
    assert rp.fpn_level(2048, 64, 8) == 8_388_736            # stereo_neck level 3: 8x8 deconv 2048 -> 64, BN
    assert rp.stereo_neck() == 9_888_512 and rp.img_neck() == 1_967_104
    assert rp.separate_branch(2) == 64 * 64 * 9 + 128 + 64 * 2 * 9 + 2 == 38_146
    assert rp.task_head(1) == 6 * 36_992 + 577 * 11 == 228_299
    assert rp.dcn() == 256 * 256 * 9 + (256 * 27 * 9 + 27) + 512 == 652_571
    assert rp.depth_bins() == 112 and rp.history_fusion()["cat_conv"] == 1360 * 160 + 160 + 320


def test_phase_totals_and_their_difference():
    t = rp.totals()
    assert t["phase1"]["params"] == 64_539_628 and t["phase2"]["params"] == 64_999_948
    # phase 2 = phase 1 + history fusion + the BEV encoder's input at 160 instead of 80: the first block's conv1
    # and its 3x3 projection each gain 80 * 160 * 9, the neck's 1x1 deconv of level 0 gains 80 * 64
    assert t["phase2"]["params"] - t["phase1"]["params"] == 224_800 + 2 * 80 * 160 * 9 + 80 * 64
    assert "history_fusion" not in rp.groups("phase1") and rp.groups("phase2")["history_fusion"] == 224_800


def basic_block(cin, cout, first):
    m = [nn.Conv2d(cin, cout, 3, bias=False), nn.BatchNorm2d(cout), nn.Conv2d(cout, cout, 3, bias=False),
         nn.BatchNorm2d(cout)]
    return nn.Sequential(*m, *([nn.Conv2d(cin, cout, 3, 2, 1)] if first else []))


def test_formulas_match_plain_torch_layers():
    with torch.device("meta"):
        stage = nn.Sequential(basic_block(80, 160, True), basic_block(160, 160, False))
        branch = nn.Sequential(nn.Conv2d(64, 64, 3, bias=False), nn.BatchNorm2d(64), nn.Conv2d(64, 3, 3))
        deconv = nn.Sequential(nn.ConvTranspose2d(320, 64, 4, 4, bias=False), nn.BatchNorm2d(64))
        se = nn.ModuleList([nn.Conv2d(512, 256, 1), nn.BatchNorm1d(33), nn.Linear(33, 256)])
        sim = nn.Sequential(nn.Conv3d(8, 16, 1, bias=False), nn.BatchNorm3d(16), nn.Conv3d(16, 8, 1, bias=False),
                            nn.BatchNorm3d(8), nn.Conv3d(8, 1, 1))
    assert numel(stage) == rp.bevdet_stage(80, 160, 2)
    assert numel(branch) == rp.separate_branch(3) and numel(deconv) == rp.fpn_level(320, 64, 4)
    assert numel(se) == rp.se_module() and numel(sim) == rp.similarity_net() == 313


def test_cli_writes_the_json(tmp_path):
    out = tmp_path / "p.json"
    subprocess.run([sys.executable, str(REPO / "benchmarks" / "probes" / "reference_params.py"), "--out", str(out)],
                   check=True, capture_output=True, cwd=REPO)
    doc = json.loads(out.read_text())
    assert set(doc["reference"]) == {"phase1", "phase2"} and doc["totals"]["phase1"]["millions"] == 64.54
    assert sum(doc["reference"]["phase2"].values()) == doc["totals"]["phase2"]["params"]
