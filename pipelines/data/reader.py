"""Reading ``ingest.zarr`` rows: per-sample calibration, poses and GT boxes, images from the dataroot."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from pipelines.core import stores
from pipelines.core.contract import StageError

SAMPLE_KEYS = ("scene", "frame", "scene_start", "prev", "timestamp", "split", "lidar_ego2global",
               "cam_intrinsic", "cam_sensor2ego", "cam_ego2global", "cam2bev", "image_path", "image_hw")


BOX_KEYS = ("center", "size", "yaw", "velocity", "label")


class IngestReader:
    """Row access to an ingest store, opened lazily per process (safe across DataLoader forks).

    Images are read under ``dataroot`` when given (the dataset moved, or the store was built on another machine),
    else under the absolute dataroot the store recorded at ingest."""

    def __init__(self, url: str, dataroot: str | None = None) -> None:
        self.url = url
        group = stores.require_complete(url, "ingest", "sfcli ingest DATAROOT --out " + url)
        self.num_samples = int(group.attrs["num_samples"])
        self.dataroot, self.moved = Path(dataroot or group.attrs["dataroot"]), dataroot is not None
        self.fingerprint = group.attrs["fingerprint"]
        self.splits = list(group.attrs.get("splits", []))
        self._pid, self._group, self._cache = -1, None, {}

    def _open(self):
        if self._pid != os.getpid():
            self._group, self._pid = stores.open_store(self.url), os.getpid()
            self._cache = {k: stores.ragged_offsets(self._group, k) for k in ("boxes/center", "depth/uvd")}
        return self._group

    def column(self, key: str) -> np.ndarray:
        """A whole ``samples/<key>`` column ``[N, ...]``."""
        return np.asarray(self._open()[f"samples/{key}"][:])

    def sample(self, row: int) -> dict[str, np.ndarray]:
        """Calibration, poses and paths of one keyframe row."""
        g = self._open()
        return {k: np.asarray(g[f"samples/{k}"][row]) for k in SAMPLE_KEYS}

    def boxes(self, row: int) -> dict[str, np.ndarray]:
        """GT boxes (BEV frame) of one row: center [M,3], size [M,3], yaw [M], velocity [M,2], label [M]."""
        g = self._open()
        off = self._cache["boxes/center"]
        return {k: np.asarray(g[f"boxes/{k}/values"][int(off[row]):int(off[row + 1])]) for k in BOX_KEYS}

    def lidar_depth(self, row: int, cam: int, num_cams: int) -> np.ndarray:
        """LiDAR depth targets ``[P, 3]`` (u, v, depth) of one camera of one row."""
        g = self._open()
        off, r = self._cache["depth/uvd"], row * num_cams + cam
        return np.asarray(g["depth/uvd/values"][int(off[r]):int(off[r + 1])])

    def image(self, rel_path: str) -> np.ndarray:
        """RGB uint8 image ``H x W x 3`` at ``rel_path`` under the dataroot."""
        path = self.dataroot / str(rel_path)
        img = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_COLOR) if path.is_file() else None
        if img is None:
            where = "--dataroot" if self.moved else f"the dataroot recorded at ingest ({self.dataroot})"
            raise StageError(f"{path}: missing or unreadable image under {where}; if the dataset moved, pass "
                             f"--dataroot NEW_ROOT, else rerun `sfcli ingest`")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
