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


def training_boxes(num_pts: np.ndarray, *, seen_only: bool) -> np.ndarray:
    """``[M]`` bool: the GT boxes training keeps; with ``seen_only`` those with LiDAR + radar points (the
    reference's ``valid_flag``), else all."""
    return num_pts > 0 if seen_only else np.ones(len(num_pts), bool)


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
        self._pid, self._group, self._cache = -1, None, {}

    def _open(self):
        """The store, its ragged offsets and the per-sample columns, read once per process (a zarr read costs
        ~2 ms whatever its size, so one per key per sample was two thirds of a phase-1 sample's loading)."""
        if self._pid != os.getpid():
            self._group, self._pid = stores.open_store(self.url), os.getpid()
            self._cache = {k: stores.ragged_offsets(self._group, k) for k in ("boxes/center", "depth/uvd")}
            self._columns = {k: np.asarray(self._group[f"samples/{k}"][:]) for k in SAMPLE_KEYS}
            keys = (*(f"boxes/{b}" for b in BOX_KEYS), "boxes/num_pts", "depth/uvd")
            self._values = {k: self._group[f"{k}/values"] for k in keys}
        return self._group

    def column(self, key: str) -> np.ndarray:
        """A whole ``samples/<key>`` column ``[N, ...]``."""
        g = self._open()
        return self._columns[key].copy() if key in self._columns else np.asarray(g[f"samples/{key}"][:])

    def sample(self, row: int) -> dict[str, np.ndarray]:
        """Calibration, poses and paths of one keyframe row."""
        self._open()
        return {k: self._columns[k][row].copy() for k in SAMPLE_KEYS}

    def boxes(self, row: int, *, seen_only: bool = False) -> dict[str, np.ndarray]:
        """GT boxes (BEV frame) of one row: center [M,3], size [M,3], yaw [M], velocity [M,2], label [M]; with
        ``seen_only`` only those with LiDAR + radar points (the reference's training ``valid_flag``)."""
        self._open()
        a, b = (int(x) for x in self._cache["boxes/center"][row:row + 2])
        boxes = {k: np.asarray(self._values[f"boxes/{k}"][a:b]) for k in BOX_KEYS}
        if not seen_only:
            return boxes
        keep = training_boxes(np.asarray(self._values["boxes/num_pts"][a:b]), seen_only=True)
        return {k: v[keep] for k, v in boxes.items()}

    def box_labels(self, *, seen_only: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every row's GT box labels ``[M]``, their offsets by row ``[N + 1]`` and which of them the training GT
        keeps ``[M]`` bool (:func:`training_boxes`), in one read each."""
        self._open()
        keep = training_boxes(np.asarray(self._values["boxes/num_pts"][:]), seen_only=seen_only)
        return np.asarray(self._values["boxes/label"][:]), self._cache["boxes/center"], keep

    def lidar_depths(self, row: int, num_cams: int) -> list[np.ndarray]:
        """LiDAR depth targets ``[P_c, 3]`` (u, v, depth) of each camera ``c`` of one row, in one read."""
        self._open()
        off = self._cache["depth/uvd"][row * num_cams:(row + 1) * num_cams + 1].astype(np.int64)
        values = np.asarray(self._values["depth/uvd"][int(off[0]):int(off[-1])])
        return [values[a - off[0]:b - off[0]] for a, b in zip(off[:-1], off[1:])]

    def image(self, rel_path: str) -> np.ndarray:
        """RGB uint8 image ``H x W x 3`` at ``rel_path`` under the dataroot."""
        path = self.dataroot / str(rel_path)
        data = np.fromfile(path, np.uint8) if path.is_file() else np.zeros(0, np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None  # an empty buffer makes imdecode raise
        if img is None:
            where = "--images-root" if self.moved else f"the dataroot recorded at ingest ({self.dataroot})"
            raise StageError(f"{path}: missing or unreadable image under {where}; if the dataset moved, pass "
                             f"--images-root NEW_ROOT, else rerun `sfcli ingest`")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
