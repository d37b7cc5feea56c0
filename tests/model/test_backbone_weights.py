"""``model.backbone_weights``: a local torchvision-layout ResNet-50 state dict (the file in a torch hub cache) loads
into :class:`pipelines.model.backbone.ResNet` with :func:`load_backbone_weights`, no download.

torchvision does not import beside this project's torch, so its ``resnet50(weights=None).state_dict()`` layout
(every key in order with its shape and dtype, ``fc.*`` and ``num_batches_tracked`` included) was written once into
``data/torchvision_resnet50_state.json`` (the file records the torchvision version and the generating command).
Checkpoints here are seeded random tensors in that layout, saved with ``torch.save``.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from pipelines.core.contract import StageError
from pipelines.model.backbone import ResNet, load_backbone_weights

LAYOUT_FILE = Path(__file__).parent / "data" / "torchvision_resnet50_state.json"
LAYOUT = json.loads(LAYOUT_FILE.read_text())
TV_KEYS = [e["name"] for e in LAYOUT["state_dict"]]                       # torchvision's order
TV_SHAPES = {e["name"]: tuple(e["shape"]) for e in LAYOUT["state_dict"]}
TV_DTYPES = {e["name"]: getattr(torch, e["dtype"]) for e in LAYOUT["state_dict"]}
STEM_KEYS = [k for k in TV_KEYS if k.startswith(("conv1.", "bn1."))]


def tv_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """A torchvision-layout state dict of seeded random tensors (BN variances positive, counters non-zero)."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key in TV_KEYS:
        shape, dtype = TV_SHAPES[key], TV_DTYPES[key]
        if not dtype.is_floating_point:
            state[key] = torch.randint(1, 10_000, shape, generator=gen, dtype=dtype)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=gen, dtype=dtype) + 0.5
        else:
            state[key] = torch.randn(shape, generator=gen, dtype=dtype) * 0.1
    return state


def save(state: dict, path: Path) -> Path:
    torch.save(state, path)
    return path


@pytest.fixture(scope="module")
def tv(tmp_path_factory) -> tuple[Path, dict[str, torch.Tensor]]:
    """One seeded checkpoint (``fc.*`` included) and its state; tests edit shallow copies, never the tensors."""
    state = tv_state()
    return save(state, tmp_path_factory.mktemp("tv") / "resnet50-tv.pth"), state


def stem(model: ResNet, x: torch.Tensor) -> torch.Tensor:
    """conv1 -> bn1 -> relu -> maxpool, eval mode (stride 4, 64 channels)."""
    model.eval()
    with torch.no_grad():
        return model.maxpool(model.relu(model.bn1(model.conv1(x))))


def refusal(path: Path, make=lambda: ResNet(50)) -> str:
    """The StageError message of loading ``path``, with the path itself cut out (it may hold digits)."""
    with pytest.raises(StageError) as info:
        load_backbone_weights(make(), path)
    return str(info.value).replace(str(path), "<path>")


def shapes_in(message: str) -> set[tuple[int, ...]]:
    """Every ``[a, b, ...]`` / ``(a, b, ...)`` integer tuple a message writes (``torch.Size([..])`` included)."""
    return {tuple(int(d) for d in m.split(",") if d.strip())
            for m in re.findall(r"[\[(]\s*(\d+(?:\s*,\s*\d+)*)\s*,?\s*[\])]", message)}


# ----------------------------------------------------------------------------- the data file itself
def test_layout_file_is_torchvision_resnet50():
    assert LAYOUT["source"] == "torchvision.models.resnet50(weights=None).state_dict()"
    assert LAYOUT["torchvision_version"] and LAYOUT["generated_by"]
    assert len(TV_KEYS) == len(set(TV_KEYS)) == LAYOUT["num_keys"] == 320
    params = [e for e in LAYOUT["state_dict"] if e["kind"] == "parameter"]
    assert sum(torch.Size(e["shape"]).numel() for e in params) == LAYOUT["num_parameters"] == 25_557_032
    assert TV_SHAPES["fc.weight"] == (1000, 2048) and TV_SHAPES["conv1.weight"] == (64, 3, 7, 7)
    assert sum(k.endswith("num_batches_tracked") for k in TV_KEYS) == 53


# ----------------------------------------------------------------------------- layout
def test_resnet50_has_torchvision_names_shapes_and_order_minus_the_classifier():
    ours = ResNet(50, base=64).state_dict()
    dropped = [k for k in TV_KEYS if k not in ours]
    assert dropped == ["fc.weight", "fc.bias"]                      # exactly the classifier, nothing else
    assert all(k.startswith("fc.") for k in dropped)                # ... which is what the loader ignores
    assert not set(ours) - set(TV_KEYS)                             # nothing of our own
    assert list(ours) == [k for k in TV_KEYS if k not in dropped]   # same order
    assert {k: tuple(v.shape) for k, v in ours.items()} == {k: TV_SHAPES[k] for k in ours}
    assert {k: v.dtype for k, v in ours.items()} == {k: TV_DTYPES[k] for k in ours}


# ----------------------------------------------------------------------------- loading
def test_loaded_checkpoint_gives_the_stem_of_hand_set_weights(tv):
    path, state = tv
    assert "fc.weight" in torch.load(path, weights_only=True)        # the classifier is in the file, and ignored
    loaded = ResNet(50)
    load_backbone_weights(loaded, path)

    by_hand = ResNet(50)
    with torch.no_grad():
        for key in STEM_KEYS:
            module, name = key.split(".")
            getattr(getattr(by_hand, module), name).copy_(state[key])
    x = torch.randn(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    out = stem(loaded, x)
    assert out.shape == (2, 64, 16, 24)
    assert torch.equal(out, stem(by_hand, x))
    assert not torch.allclose(out, stem(ResNet(50), x))             # the load changed the stem at all

    assert torch.equal(loaded.layer4[2].conv3.weight, state["layer4.2.conv3.weight"])
    assert torch.equal(loaded.layer4[0].downsample[1].running_var, state["layer4.0.downsample.1.running_var"])
    for key, value in loaded.state_dict().items():                  # and every other tensor
        assert torch.equal(value, state[key]), key


def test_checkpoint_without_num_batches_tracked_loads(tv, tmp_path):
    """Checkpoints saved before BatchNorm had the counter (old hub files) lack it; the counter starts at 0."""
    state = {k: v for k, v in tv[1].items() if not k.endswith("num_batches_tracked")}
    model = ResNet(50)
    load_backbone_weights(model, save(state, tmp_path / "old.pth"))
    assert torch.equal(model.layer2[1].conv2.weight, state["layer2.1.conv2.weight"])
    assert int(model.bn1.num_batches_tracked) == 0


# ----------------------------------------------------------------------------- refusals
def test_missing_key_refused_in_one_line_naming_the_first_missing_key(tv, tmp_path):
    state = dict(tv[1])
    del state["layer2.1.conv2.weight"], state["layer4.0.bn1.running_var"]     # two gaps; the first is named
    message = refusal(save(state, tmp_path / "missing.pth"))
    assert "\n" not in message
    assert "missing key 'layer2.1.conv2.weight'" in message and "layer4.0" not in message


def test_missing_key_message_names_the_expected_shape(tv, tmp_path):
    state = dict(tv[1])
    del state["layer2.1.conv2.weight"]
    assert TV_SHAPES["layer2.1.conv2.weight"] in shapes_in(refusal(save(state, tmp_path / "missing.pth")))


def test_misshaped_key_refused_in_one_line_naming_it_and_the_expected_shape(tv, tmp_path):
    state = dict(tv[1])
    state["layer3.0.conv2.weight"] = torch.zeros(256, 256, 3, 1)
    message = refusal(save(state, tmp_path / "misshaped.pth"))
    assert "\n" not in message
    assert "layer3.0.conv2.weight" in message
    assert TV_SHAPES["layer3.0.conv2.weight"] in shapes_in(message)            # (256, 256, 3, 3)


def test_first_of_two_misshaped_keys_is_named(tv, tmp_path):
    state = dict(tv[1])
    state["layer1.0.conv2.weight"] = torch.zeros(64, 64, 1, 3)
    state["layer3.0.conv2.weight"] = torch.zeros(256, 256, 3, 1)
    message = refusal(save(state, tmp_path / "misshaped2.pth"))
    assert "layer1.0.conv2.weight" in message and TV_SHAPES["layer1.0.conv2.weight"] in shapes_in(message)
