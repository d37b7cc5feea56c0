"""One loader for each kind of trained checkpoint, so every stage reads the same weights the same way.

- encoder (``sfcli train --stage encoder``, stage id ``encoder``): :func:`load_encoder`, :func:`load_bev_layers`;
- fusion (phase 2, ``sfcli train --costvolume ...``, stage id ``fusion``; ``head`` is its old name, still read):
  :func:`load_fusion`.

Each takes the EMA weights where the checkpoint has them, else the trained ones (:func:`trained_weights`; which,
:func:`weights_name`, goes into the stage's provenance), with the parameter names of checkpoints written before
the blocks had one owner renamed (:func:`pipelines.model.layers.rename_legacy_keys`).
"""
from __future__ import annotations

from pathlib import Path

import torch

from pipelines.core.checkpoint import load_stage_checkpoint
from pipelines.core.config import Config, require_same_sections, stored_config
from pipelines.core.contract import StageError
from pipelines.model.bev import FrameBevLayers
from pipelines.model.encoder import EncoderModel
from pipelines.model.end_to_end import FUSION_SIDE, IMAGE_SIDE, EndToEndDetector, split_weights
from pipelines.model.fusion import FusionDetector
from pipelines.model.layers import rename_legacy_keys

ENCODER_STAGE = "encoder"
FUSION_STAGES = ("fusion", "head")            # the id written, then the old one still read
ENCODER_RERUN = "sfcli train --stage encoder"
FUSION_RERUN = "sfcli train --costvolume ..."
BEV_LAYERS_PREFIX = "bev_layers."             # the per-frame BEV layers inside an encoder's weights


def weights_name(ckpt: dict) -> str:
    """``"ema"`` where the checkpoint holds EMA weights, else ``"model"``: the weights the loaders take."""
    return "ema" if ckpt.get("ema") else "model"


def trained_weights(ckpt: dict) -> dict[str, torch.Tensor]:
    """The state dict to run: the EMA weights where present, else the trained ones; legacy names renamed."""
    return rename_legacy_keys(ckpt[weights_name(ckpt)])


def load_encoder_checkpoint(path: Path) -> dict:
    """A complete phase-1 checkpoint (anything else is refused naming the command)."""
    return load_stage_checkpoint(Path(path), ENCODER_STAGE, ENCODER_RERUN)


def encoder_model(ckpt: dict) -> tuple[Config, EncoderModel]:
    """The resolved config of an encoder checkpoint and its model with the trained weights (eval mode, CPU)."""
    cfg = stored_config(ckpt["config"])
    model = EncoderModel(cfg, pretrained=False)  # the checkpoint's weights follow: model.backbone_weights is not read
    model.load_state_dict(trained_weights(ckpt))
    return cfg, model.eval()


def load_encoder(path: Path, device: torch.device) -> tuple[dict, Config, EncoderModel]:
    """The phase-1 checkpoint at ``path``, its config and its model (eval mode, on ``device``)."""
    ckpt = load_encoder_checkpoint(path)
    cfg, model = encoder_model(ckpt)
    return ckpt, cfg, model.to(device)


def load_bev_layers(ckpt: dict, checkpoint: Path) -> tuple[FrameBevLayers, Config, str]:
    """The per-frame BEV layers (eval mode) of a loaded encoder checkpoint, its resolved config and its
    fingerprint."""
    cfg = stored_config(ckpt["config"])
    weights = {k[len(BEV_LAYERS_PREFIX):]: v for k, v in trained_weights(ckpt).items()
               if k.startswith(BEV_LAYERS_PREFIX)}
    layers = FrameBevLayers(cfg.model.context_channels)
    try:
        layers.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise StageError(f"{checkpoint}: model '{BEV_LAYERS_PREFIX}*' weights do not fit FrameBevLayers("
                         f"{cfg.model.context_channels}): {str(e).splitlines()[0]}; rerun `{ENCODER_RERUN}`") from None
    return layers.eval(), cfg, str(ckpt["fingerprint"])


def load_fusion_checkpoint(path: Path) -> dict:
    """A complete phase-2 checkpoint (``fusion``, or ``head`` as older ones are named)."""
    return load_stage_checkpoint(Path(path), FUSION_STAGES, FUSION_RERUN)


def fusion_model(ckpt: dict, device: torch.device) -> FusionDetector:
    """The phase-2 model of a loaded fusion checkpoint (T from the checkpoint; eval mode, on ``device``)."""
    model = FusionDetector(stored_config(ckpt["config"]), int(ckpt["frames"]))
    try:  # an end-to-end phase 2's weights hold its image side too: the fine-tuned encoder checkpoint's part
        model.load_state_dict(split_weights(trained_weights(ckpt), FUSION_SIDE))
    except RuntimeError as e:
        first = next((ln.strip() for ln in str(e).splitlines() if "size mismatch" in ln or "Missing" in ln), "")
        raise StageError(f"phase-2 checkpoint: its weights do not fit this version's FusionDetector ({first}); one "
                         f"from before the residual history fusion (docs/DESIGN.md 3.2) needs phase 2 retrained: "
                         f"`{FUSION_RERUN}`") from None
    return model.to(device).eval()


def load_fusion(path: Path, device: torch.device) -> tuple[dict, FusionDetector]:
    """The phase-2 checkpoint at ``path`` and its model (eval mode, on ``device``)."""
    ckpt = load_fusion_checkpoint(path)
    return ckpt, fusion_model(ckpt, device)


def fine_tuned_encoder_path(fusion: Path) -> Path:
    """Where an end-to-end phase 2 writes its fine-tuned encoder: ``fusion.pt`` -> ``fusion.encoder.pt``."""
    return Path(fusion).with_name(Path(fusion).stem + ".encoder.pt")


def fine_tuned_encoder(start: dict, fusion_ckpt: dict, *, fingerprint: str, upstream: dict) -> dict:
    """The encoder checkpoint of an end-to-end phase 2: the start encoder's weights (``start``, its phase-1 BEV
    encoder and head kept) with the image side (``encoder.*``, ``bev_layers.*``) of the run's weights (EMA where
    kept), under its own ``fingerprint``."""
    weights = {**trained_weights(start), **split_weights(trained_weights(fusion_ckpt), IMAGE_SIDE)}
    return {"model": weights, "ema": None, "stage": ENCODER_STAGE, "complete": True, "config": fusion_ckpt["config"],
            "fingerprint": fingerprint, "upstream": upstream, "precision": fusion_ckpt.get("precision"),
            "step": fusion_ckpt.get("step")}


def end_to_end_model(encoder_ckpt: dict, fusion_ckpt: dict, device: torch.device) -> EndToEndDetector:
    """The end-to-end detector (eval mode, on ``device``) of an encoder checkpoint's image side and a phase-2
    checkpoint's fusion, BEV encoder and head (T and the config from the phase-2 checkpoint)."""
    model = EndToEndDetector(stored_config(fusion_ckpt["config"]), int(fusion_ckpt["frames"]))
    model.load_state_dict({**split_weights(trained_weights(encoder_ckpt), IMAGE_SIDE),
                           **split_weights(trained_weights(fusion_ckpt), FUSION_SIDE)})
    return model.to(device).eval()


def require_same_model(encoder: Config, fusion: Config, encoder_path: Path, fusion_path: Path) -> None:
    """Refuse a phase-2 model whose ``[model]`` or ``[grid]`` differs from the encoder's (names the first key)."""
    require_same_sections(fusion, encoder, lambda name, key, have, want: (
        f"{fusion_path}: config [{name}] {key} = {have!r} but encoder {encoder_path} has {want!r}; "
        f"pass the phase-2 checkpoint trained on this encoder's costvolume"))


def trained_on_encoder(ckpt: dict) -> str | None:
    """The fingerprint of the encoder whose maps a phase-2 checkpoint was trained on (None: written before it was
    recorded)."""
    return ckpt.get("upstream", {}).get("encoder", {}).get("fingerprint")


def require_same_encoder(ckpt: dict, path: Path, encoder: str | None, source: str) -> None:
    """Refuse a phase-2 checkpoint trained on another encoder's maps than ``source``'s (fingerprint ``encoder``);
    checkpoints from before the record pass unchecked."""
    trained = trained_on_encoder(ckpt)
    if trained is not None and trained != encoder:
        hint = (f"pass its fine-tuned encoder ({fine_tuned_encoder_path(path).name}) as --encoder"
                if history_encoder_of(ckpt) else "pass the phase-2 checkpoint trained on this encoder's costvolume")
        raise StageError(f"{path}: pairs with encoder {trained}, but {source} is encoder {encoder}; {hint}")


def history_encoder_of(ckpt: dict) -> str | None:
    """The encoder of the history store an end-to-end phase 2 trained on (None: a cached phase 2)."""
    return ckpt.get("upstream", {}).get("history_encoder", {}).get("fingerprint")


def require_history_encoder(ckpt: dict, path: Path, store_encoder: str | None, *, encoder: str,
                            store: str) -> None:
    """Refuse a history store built with another encoder than ``encoder`` or the one the end-to-end phase 2 at
    ``path`` read its history from (``ckpt``'s ``history_encoder``)."""
    history = history_encoder_of(ckpt)
    if store_encoder is None or store_encoder not in {encoder, history}:
        raise StageError(f"{store}: built with encoder {store_encoder}, but {path} pairs with encoder {encoder} and "
                         f"trained on the history of encoder {history}; pass a history store of either")
