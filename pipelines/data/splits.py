"""Which rows of an ingest store a stage reads: one split rule for every stage (refuse, naming the splits present)."""
from __future__ import annotations

import numpy as np
import zarr

from pipelines.core.contract import StageError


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
