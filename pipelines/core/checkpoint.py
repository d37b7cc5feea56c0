"""Checkpoints: a dict of tensors and plain metadata, written atomically, read with ``weights_only=True``."""
from __future__ import annotations

import warnings
from pathlib import Path

import torch

from pipelines.core.contract import StageError, atomic_file


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Write ``payload`` (tensors, numbers, strings, lists, dicts only) to ``path`` atomically."""
    with atomic_file(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint without unpickling arbitrary objects; anything else is refused with a StageError."""
    p = Path(path)
    if not p.is_file():
        raise StageError(f"{p}: checkpoint not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - every unpickling failure means refusal
        kind = "holds pickled objects that weights-only loading refuses" if "Weights only" in str(e) else \
            f"is unreadable ({type(e).__name__})"
        raise StageError(f"{p}: not a weights-only checkpoint: it {kind}; use a checkpoint written by sfcli") \
            from None
    if not isinstance(ckpt, dict):
        raise StageError(f"{p}: checkpoint holds a {type(ckpt).__name__}, expected a dict of tensors and metadata")
    return ckpt


def load_stage_checkpoint(path: Path, stages: str | tuple[str, ...], rerun: str) -> dict:
    """A complete checkpoint written by one of ``stages`` (the first is its current name, the others old names
    still read); anything else is refused naming ``rerun``."""
    names = (stages,) if isinstance(stages, str) else stages
    ckpt = load_checkpoint(path)
    if ckpt.get("stage") not in names:
        raise StageError(f"{path}: is a '{ckpt.get('stage')}' checkpoint, expected '{names[0]}'; run `{rerun}`")
    if not ckpt.get("complete"):
        raise StageError(f"{path}: checkpoint is incomplete; run `{rerun} --resume`")
    return ckpt
