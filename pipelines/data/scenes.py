"""The scenes of an ingest store: their row ranges (checked against the explicit scene columns) and names."""
from __future__ import annotations

import numpy as np
import zarr

from pipelines.core.contract import StageError


def scene_bounds(ingest: zarr.Group, url: str) -> np.ndarray:
    """Per scene ``[S, 2]`` (first row, end row) from the explicit scene columns, checked for consistency."""
    s = ingest["samples"]
    scene, start, prev = np.asarray(s["scene"][:]), np.asarray(s["scene_start"][:]), np.asarray(s["prev"][:])
    t = np.asarray(s["timestamp"][:])
    rows = np.arange(len(scene))
    if len(scene) == 0:
        raise StageError(f"{url}: ingest store holds no samples; rerun `sfcli ingest`")
    changed = np.concatenate([[True], scene[1:] != scene[:-1]])
    if not start[0] or np.any(changed & ~start) or np.any(start & ~changed):
        raise StageError(f"{url}: samples/scene_start disagrees with samples/scene; rerun `sfcli ingest`")
    if np.any(prev != np.where(start, -1, rows - 1)) or np.any(np.diff(t)[~start[1:]] <= 0):
        raise StageError(f"{url}: samples/prev or samples/timestamp out of (scene, time) order; rerun `sfcli ingest`")
    first = np.flatnonzero(start)
    return np.stack([first, np.append(first[1:], len(scene))], -1)


def scene_names(ingest: zarr.Group) -> np.ndarray:
    """Scene name of every row ``[N]`` (numpy str)."""
    return np.array([str(s) for s in np.asarray(ingest["samples/scene_name"][:])])
