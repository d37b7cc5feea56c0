"""Splits, one rule each: which scenes of a nuScenes dataset go in which split (``sfcli ingest``), and which rows of
an ingest store a stage reads (refused, naming the splits present).

Scenes. ``splits.json`` (a JSON object ``{split name: [scene names]}``, the devkit's custom-split format) is
read from ``DATAROOT/VERSION/splits.json`` or else ``DATAROOT/splits.json`` (by
:func:`pipelines.data.tables.load_dataset`) and overrides everything. Without one, the devkit's official scene
lists, embedded in ``pipelines/data/nuscenes_splits.json`` (written by ``python tools/make_splits.py``; the devkit
itself pins numpy<2 and is not imported at run time), give ``v1.0-mini`` the splits ``mini_train`` / ``mini_val``,
``v1.0-trainval`` ``train`` / ``val`` and ``v1.0-test`` ``test``; an official split none of whose scenes the
dataset has is dropped, and when none is left (or for any other version) every scene goes in one split ``all``.
Either way scene names the dataset lacks are ignored.

Rows. :func:`split_rows`: the rows of the split :func:`resolve_split` picks, the same rule for every stage.
"""
from __future__ import annotations

import json
from importlib.resources import files
from pathlib import Path

import numpy as np
import zarr

from pipelines.core.contract import StageError

SPLITS_FILE = "nuscenes_splits.json"  # embedded official scene lists, see official_splits()
VERSION_SPLITS: dict[str, tuple[str, ...]] = {  # version -> its official splits (without a splits.json)
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-trainval": ("train", "val"),
    "v1.0-test": ("test",),
}


# ----------------------------------------------------------------------------- a dataset's scenes
def official_splits() -> dict[str, tuple[str, ...]]:
    """The devkit's official scene lists embedded in the package: split name -> scene names."""
    data = json.loads((files("pipelines.data") / SPLITS_FILE).read_text())
    return {name: tuple(scenes) for name, scenes in data.items()}


def version_splits(version: str, scene_names: list[str]) -> tuple[dict[str, tuple[str, ...]], str]:
    """The official splits of ``version`` restricted to ``scene_names`` (empty ones dropped), or ``all``."""
    present, lists = set(scene_names), official_splits()
    splits = {k: tuple(n for n in lists[k] if n in present) for k in VERSION_SPLITS.get(version, ())}
    splits = {k: v for k, v in splits.items() if v}
    if splits:
        return splits, f"official {version} lists"
    why = f"none in the official {version} lists" if version in VERSION_SPLITS else "no splits.json"
    return {"all": tuple(scene_names)}, f"all scenes ({why})"


def parse_splits(path: Path, data: object, present: set[str]) -> dict[str, tuple[str, ...]]:
    """A ``splits.json``'s content -> split name -> the scene names of it that are ``present`` (malformed: refused)."""
    if not isinstance(data, dict) or not data:
        raise StageError(f"{path}: expected a JSON object {{split name: [scene names]}}; fix the file")
    for name, scenes in data.items():
        if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
            raise StageError(f"{path}: split '{name}': expected a list of scene names; fix the file")
    return {name: tuple(s for s in scenes if s in present) for name, scenes in data.items()}


def scene_splits(names: list[str], splits: dict[str, tuple[str, ...]], split: str | None, *, source: str,
                 where: Path) -> tuple[np.ndarray, np.ndarray]:
    """Scene rows to ingest (``names``: the scenes in ``scene.json`` order) and each one's split index ``[n]`` (-1: in
    no split), from the split lists ``splits`` (read from ``source``; ``where``: the scene table, for the refusal).

    A scene in several splits gets the first one listed; with ``split`` only that split's scenes are kept.
    """
    order = list(splits)
    if split is not None and split not in splits:
        raise StageError(f"--split {split!r}: no such split in {source}; "
                         f"available: {', '.join(order)}")
    member = {}
    for k in reversed(order):
        member.update({s: order.index(k) for s in splits[k]})
    idx = np.array([member.get(n, -1) for n in names], dtype=np.int64)
    keep = np.ones(len(names), bool) if split is None else idx == order.index(split)
    if not keep.any():
        what = f"split {split!r} ({source}) names none of its scenes" if split else "there are no scenes"
        raise StageError(f"{where}: {what}; nothing to ingest -- pick another split or dataset")
    if split is not None:
        idx[keep] = order.index(split)
    return np.flatnonzero(keep), idx[keep]


# ----------------------------------------------------------------------------- an ingest store's rows
def resolve_split(names: list[str], split: str | None, default_suffix: str) -> str:
    """The split a stage uses: ``split``, by default the store's split whose name ends with ``default_suffix``
    (``train`` for training, ``val`` for evaluation and the depth report). Anything else is refused, naming the
    splits the store has."""
    listed = ", ".join(names) or "none"
    if split is None:
        match = [n for n in names if n.endswith(default_suffix)]
        if not match:
            raise StageError(f"ingest store: no split named '*{default_suffix}' to use by default; "
                             f"pass --split (one of: {listed})")
        return match[0]
    if split not in names:
        raise StageError(f"--split {split}: not a split of this ingest store (it has: {listed})")
    return split


def split_rows(ingest: zarr.Group, split: str | None, default_suffix: str) -> np.ndarray:
    """Store rows ``[S]`` (ascending) of the split :func:`resolve_split` picks; an empty split is refused."""
    names = list(ingest.attrs.get("splits", []))
    name = resolve_split(names, split, default_suffix)
    rows = np.flatnonzero(np.asarray(ingest["samples/split"][:]) == names.index(name))
    if not len(rows):
        raise StageError(f"--split {name}: no samples of this split in the ingest store; ingest it with "
                         f"`sfcli ingest DATAROOT --split {name}`")
    return rows
