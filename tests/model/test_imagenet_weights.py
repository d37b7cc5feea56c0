"""``[model] backbone_weights = "imagenet"``: torchvision's ImageNet ResNet file, found in the torch hub cache
(``$TORCH_HOME/hub/checkpoints``) or refused in one line, at phase 1's start only; ``"none"``: from scratch.

The hub files here are the project's own ResNets at base width 64 (torchvision's state-dict names, pinned by
tests/model/test_backbone_weights.py) plus a classifier, saved under torchvision's file names; nothing is downloaded.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from pipelines.core.config import Config, ModelConfig, config_to_dict
from pipelines.core.contract import StageError, StageRun
from pipelines.model import checkpoints
from pipelines.model.backbone import IMAGENET_FILES, ResNet, backbone_weights_file, imagenet_file
from pipelines.model.depthnet import DepthEncoder
from pipelines.model.encoder import EncoderModel
from pipelines.stages import train
from pipelines.stages.train import no_weights_line, train_encoder

KEY = 'model.backbone_weights = "imagenet"'
SMALL = dict(neck_level_channels=4, depth_channels=8, depth_blocks=1, context_channels=4, stereo=False,
             backbone_frozen_stages=0)


def model_cfg(depth: int = 50, weights: str = "imagenet") -> ModelConfig:
    """A small encoder around a full-width (torchvision-sized) ResNet of ``depth``."""
    return ModelConfig(backbone_depth=depth, backbone_base=64, backbone_weights=weights, **SMALL)


def hub_state(depth: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A torchvision-layout state dict of ResNet-``depth`` (seeded init, a 1000-class ``fc`` as in the real file)."""
    torch.manual_seed(seed)
    net = ResNet(depth, 64)
    return {**net.state_dict(), "fc.weight": torch.zeros(1000, net.channels[-1]), "fc.bias": torch.zeros(1000)}


def put_in_hub(home: Path, depth: int, state: dict) -> Path:
    """Save ``state`` where torch.hub keeps torchvision's ImageNet ResNet-``depth`` under ``TORCH_HOME=home``."""
    path = home / "hub" / "checkpoints" / IMAGENET_FILES[depth]
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return path


@pytest.fixture(scope="module")
def r50_hub(tmp_path_factory) -> tuple[Path, dict[str, torch.Tensor]]:
    """One TORCH_HOME holding torchvision's ResNet-50 file name (saved once: ~100 MB), and its state."""
    home, state = tmp_path_factory.mktemp("torch_home"), hub_state(50)
    put_in_hub(home, 50, state)
    return home, state


def refusal(make) -> str:
    with pytest.raises(StageError) as info:
        make()
    message = str(info.value)
    assert "\n" not in message
    return message


# ----------------------------------------------------------------------------- where the file is looked for
def test_imagenet_files_are_torchvisions_v1_names_in_the_torch_hub_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    assert imagenet_file(50) == tmp_path / "hub" / "checkpoints" / "resnet50-0676ba61.pth"
    assert {d: imagenet_file(d).name for d in (18, 34, 101)} == {
        18: "resnet18-f37072fd.pth", 34: "resnet34-b627a593.pth", 101: "resnet101-63fe2227.pth"}
    assert "ResNet-152" in refusal(lambda: imagenet_file(152))


def test_none_and_empty_name_no_file(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    assert backbone_weights_file("none", 50) is None and backbone_weights_file("", 50) is None


# ----------------------------------------------------------------------------- found: loaded, stem frozen
def test_imagenet_file_in_the_hub_cache_loads_and_freezes_the_stem(r50_hub, monkeypatch):
    home, state = r50_hub
    monkeypatch.setenv("TORCH_HOME", str(home))
    enc = DepthEncoder(model_cfg(), pretrained=True)
    for key, value in enc.backbone.state_dict().items():
        assert torch.equal(value, state[key]), key
    assert not enc.backbone.conv1.weight.requires_grad and not enc.backbone.bn1.weight.requires_grad
    assert enc.backbone.layer1[0].conv1.weight.requires_grad          # frozen_stages 0: the stem only


def test_none_trains_from_scratch_with_the_stem_unfrozen(r50_hub, monkeypatch):
    home, state = r50_hub
    monkeypatch.setenv("TORCH_HOME", str(home))                        # the file is there, and not read
    enc = DepthEncoder(model_cfg(weights="none"), pretrained=True)
    assert all(p.requires_grad for p in enc.backbone.parameters())
    assert not torch.equal(enc.backbone.conv1.weight, state["conv1.weight"])
    assert no_weights_line(Config(model=model_cfg(weights="none")), "v1.0-trainval") is None  # on purpose: silent
    assert no_weights_line(Config(model=model_cfg(weights="")), "v1.0-trainval") is not None  # "" still says it


# ----------------------------------------------------------------------------- refused
def test_missing_imagenet_file_is_refused_naming_the_key_the_path_and_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    message = refusal(lambda: DepthEncoder(model_cfg(), pretrained=True))
    want = tmp_path / "hub" / "checkpoints" / "resnet50-0676ba61.pth"
    assert message.startswith(KEY) and str(want) in message
    assert "torchvision.models.resnet50(weights='IMAGENET1K_V1')" in message
    assert "https://download.pytorch.org/models/resnet50-0676ba61.pth" in message
    assert not want.exists()                                           # nothing was downloaded


def test_imagenet_file_without_a_key_is_refused_naming_it(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    state = hub_state(18)
    del state["layer2.1.conv2.weight"], state["layer4.0.bn1.running_var"]
    put_in_hub(tmp_path, 18, state)
    message = refusal(lambda: DepthEncoder(model_cfg(18), pretrained=True))
    assert "model.backbone_weights" in message and "resnet18-f37072fd.pth" in message
    assert "missing key 'layer2.1.conv2.weight' (expected shape (128, 128, 3, 3))" in message
    assert "layer4.0" not in message                                   # the first missing key only


def test_imagenet_file_of_another_shape_is_refused_naming_the_key_and_both_shapes(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    put_in_hub(tmp_path, 18, {**hub_state(18), "layer3.0.conv1.weight": torch.zeros(256, 128, 1, 1)})
    message = refusal(lambda: DepthEncoder(model_cfg(18), pretrained=True))
    assert "key 'layer3.0.conv1.weight' has shape (256, 128, 1, 1), expected (256, 128, 3, 3)" in message


def test_a_narrow_backbone_is_refused_torchvisions_widths(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    put_in_hub(tmp_path, 18, hub_state(18))
    cfg = dataclasses.replace(model_cfg(18), backbone_base=16)
    message = refusal(lambda: DepthEncoder(cfg, pretrained=True))
    assert "'conv1.weight' has shape (64, 3, 7, 7), expected (16, 3, 7, 7)" in message and "backbone_base" in message


# ----------------------------------------------------------------------------- only phase 1's start reads it
def tiny_imagenet_config() -> Config:
    cfg = Config()
    m = dataclasses.replace(cfg.model, backbone_depth=18, backbone_base=8, backbone_weights="imagenet", **SMALL,
                            bev_widths=(8, 8, 8), bev_out_channels=8, head_channels=8)
    return dataclasses.replace(cfg, model=m)


def test_a_model_rebuilt_from_its_checkpoint_never_reads_the_imagenet_file(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))                    # an empty hub cache
    cfg = tiny_imagenet_config()
    trained = EncoderModel(cfg).state_dict()                            # the default: no weights file read
    _, model = checkpoints.encoder_model({"config": config_to_dict(cfg), "model": trained})
    assert torch.equal(model.encoder.backbone.conv1.weight, trained["encoder.backbone.conv1.weight"])
    assert not model.encoder.backbone.conv1.weight.requires_grad        # still the stem of a weighted config


def test_phase1_refuses_a_missing_imagenet_file_before_reading_any_image(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))

    def no_reading(*args, **kwargs):
        raise AssertionError("phase 1 opened its ingest store before checking the weights file")
    monkeypatch.setattr(train, "IngestReader", no_reading)
    monkeypatch.setattr(train.stores, "open_store", no_reading)
    monkeypatch.setattr(train, "PairDataset", no_reading)
    message = refusal(lambda: train_encoder(str(tmp_path / "no-ingest.zarr"), tmp_path / "encoder.pt",
                                            tiny_imagenet_config(), split=None, overwrite=False, resume=False,
                                            device="cpu", run=StageRun("t", quiet=True)))
    assert message.startswith(KEY) and "resnet18-f37072fd.pth" in message


def test_a_resumed_phase1_does_not_need_the_file(tmp_path, monkeypatch):
    """Resuming restores the backbone from the run's own state, so the weights file is not looked for."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    out = tmp_path / "encoder.pt"
    (tmp_path / "encoder.pt.resume").write_bytes(b"")                  # an interrupted run's state

    class Reached(Exception):
        pass

    def reached(*args, **kwargs):
        raise Reached
    monkeypatch.setattr(train, "IngestReader", reached)
    with pytest.raises(Reached):
        train_encoder(str(tmp_path / "no-ingest.zarr"), out, tiny_imagenet_config(), split=None, overwrite=False,
                      resume=True, device="cpu", run=StageRun("t", quiet=True))
