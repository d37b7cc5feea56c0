"""The reference's frozen stem (``backbone_frozen_stages = 0``) and the line phase 1 says without ImageNet weights."""
from __future__ import annotations

import dataclasses

import torch

from pipelines.core.config import Config, ModelConfig
from pipelines.core.distributed import SyncBatchNorm, sync_batchnorm
from pipelines.model.backbone import ResNet
from pipelines.model.depthnet import DepthEncoder
from pipelines.stages.train import no_weights_line


def test_a_frozen_stem_gets_no_gradient_and_keeps_its_bn_statistics():
    net = ResNet(18, 8, frozen_stages=0).train()
    before = net.bn1.running_mean.clone()
    net(torch.randn(2, 3, 64, 64))[-1].sum().backward()
    assert net.conv1.weight.grad is None and net.bn1.weight.grad is None
    assert not net.bn1.training and net.layer1.training         # only the stem's BN stays in eval mode
    assert torch.equal(net.bn1.running_mean, before)
    assert net.layer1[0].conv1.weight.grad is not None


def test_frozen_stages_count_the_stem_then_stages():
    net = ResNet(18, 8, frozen_stages=2)
    frozen = {n for n, p in net.named_parameters() if not p.requires_grad}
    assert {n.split(".")[0] for n in frozen} == {"conv1", "bn1", "layer1", "layer2"}
    assert all(p.requires_grad for p in ResNet(18, 8).parameters())  # -1: nothing frozen


def test_the_encoder_freezes_the_stem_of_loaded_weights_only(tmp_path):
    cfg = ModelConfig(backbone_depth=18, backbone_base=8, neck_level_channels=4, depth_channels=8, depth_blocks=1,
                      context_channels=4, stereo=False, backbone_frozen_stages=0)
    assert DepthEncoder(cfg).backbone.conv1.weight.requires_grad          # a random stem is not kept
    torch.save(ResNet(18, 8).state_dict(), tmp_path / "r18.pth")
    enc = DepthEncoder(dataclasses.replace(cfg, backbone_weights=str(tmp_path / "r18.pth")), pretrained=True)
    assert not enc.backbone.conv1.weight.requires_grad and enc.backbone.layer1[0].conv1.weight.requires_grad


def test_batch_norm_synced_over_ranks_keeps_the_stem_frozen():
    net = sync_batchnorm(ResNet(18, 8, frozen_stages=0))
    frozen = {n for n, p in net.named_parameters() if not p.requires_grad}
    assert frozen == {"conv1.weight", "bn1.weight", "bn1.bias"} and isinstance(net.bn1, SyncBatchNorm)
    assert not net.train().bn1.training


def test_phase1_says_what_training_without_imagenet_weights_costs_on_real_data_only():
    cfg = Config()
    line = no_weights_line(cfg, "v1.0-mini")
    assert line is not None and "\n" not in line and "model.backbone_weights" in line
    assert no_weights_line(cfg, cfg.synth.version) is None                       # the synthetic world: silent
    weighted = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, backbone_weights="r50.pth"))
    assert no_weights_line(weighted, "v1.0-trainval") is None
