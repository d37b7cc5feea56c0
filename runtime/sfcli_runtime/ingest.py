"""Keyframes from an ``sfcli ingest`` store (zarr), read without sfcli: a split's scenes in time order, each row's
calibration, poses and sample token, and its six images from the dataroot.

An unreadable or missing image stops the walk (``missing="fail"``, an offline evaluation) or drops that camera
from the frame (``missing="skip"``, as a car runs on); every drop is recorded in :attr:`IngestSource.dropped`.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from sfcli_runtime.loop import Frame
from sfcli_runtime.model import Refused

COLUMNS = ("scene", "timestamp", "split", "token", "lidar_ego2global", "cam_intrinsic", "cam_sensor2ego",
           "cam_ego2global", "cam2bev", "image_path", "image_hw", "scene_name")
MISSING = ("fail", "skip")


def open_ingest(url: str):
    """The ingest store at ``url`` (read only), refused unless an ``sfcli ingest`` store that completed."""
    import zarr

    try:
        group = zarr.open_group(url, mode="r")
    except Exception:  # noqa: BLE001 - zarr raises several kinds for "no store here"
        raise Refused(f"--ingest {url}: no ingest store here; run `sfcli ingest DATAROOT --out {url}`") from None
    if group.attrs.get("stage") != "ingest":
        raise Refused(f"--ingest {url}: a {group.attrs.get('stage')!r} store, not an ingest store")
    if not group.attrs.get("complete", False):
        raise Refused(f"--ingest {url}: the ingest store is incomplete (interrupted); rerun `sfcli ingest --resume`")
    return group


def dropped_image(row: int, token: str, camera: str, scene: str, path: str) -> dict:
    """One entry of ``timing.json``'s ``dropped_images``: the keyframe (row, sample token, scene), the camera and
    its file."""
    return {"row": int(row), "sample_token": str(token), "camera": camera, "scene": str(scene), "path": str(path)}


def drop_warning(entry: dict) -> str:
    """The warning line of one :func:`dropped_image` entry (without the ``warning:`` prefix)."""
    return (f"{entry['camera']} of sample {entry['sample_token']} (row {entry['row']}): {entry['path']} unreadable; "
            f"detected without it")


class IngestSource:
    """The keyframes of one split of an ingest store, frame by frame (:meth:`frame`)."""

    def __init__(self, url: str, *, cameras: tuple[str, ...], images_root: str | None = None,
                 missing: str = "fail") -> None:
        if missing not in MISSING:
            raise Refused(f"--missing-camera {missing}: choose fail or skip")
        group = open_ingest(url)
        if tuple(group.attrs.get("cameras", cameras)) != tuple(cameras):
            raise Refused(f"--ingest {url}: cameras {group.attrs.get('cameras')} but the model takes {list(cameras)}")
        self.url, self.attrs, self.cameras, self.missing = url, dict(group.attrs), cameras, missing
        self.columns = {k: np.asarray(group[f"samples/{k}"][:]) for k in COLUMNS}
        self.root = Path(images_root or self.attrs["dataroot"])
        self.dropped: list[dict] = []

    def split_scenes(self, split: str | None, default_suffix: str = "val") -> list[np.ndarray]:
        """Rows of each scene of ``split`` (default: the store's ``*val``), in time order."""
        names = list(self.attrs.get("splits", []))
        if split is None:
            split = next((n for n in names if n.endswith(default_suffix)), None)
        if split not in names:
            raise Refused(f"--split {split}: not a split of this ingest store (it has: {', '.join(names) or 'none'})")
        rows = np.flatnonzero(self.columns["split"] == names.index(split))
        if not len(rows):
            raise Refused(f"--split {split}: no samples of this split in the ingest store")
        cuts = np.flatnonzero(np.diff(self.columns["scene"][rows])) + 1  # the store keeps (scene, time) order
        return np.split(rows, cuts)

    def image(self, row: int, camera: int) -> np.ndarray | None:
        """RGB uint8 image of one camera of ``row``; unreadable: a refusal (fail) or None, recorded (skip)."""
        path = self.root / str(self.columns["image_path"][row, camera])
        data = np.fromfile(path, np.uint8) if path.is_file() else np.zeros(0, np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None  # an empty buffer makes imdecode raise
        if img is not None:
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if self.missing == "fail":
            raise Refused(f"{path}: missing or unreadable image; pass --missing-camera skip to detect without it, "
                          f"or --images-root if the dataset moved")
        self.dropped.append(dropped_image(row, self.token(row), self.cameras[camera], self.columns["scene_name"][row],
                                          path))
        return None

    def token(self, row: int) -> str:
        return str(self.columns["token"][row])

    def timed_frame(self, row: int) -> tuple[Frame, float]:
        """:meth:`frame` and the wall milliseconds its reading took (the callers add it to the "images" phase)."""
        t = time.perf_counter()
        frame = self.frame(row)
        return frame, 1e3 * (time.perf_counter() - t)

    def frame(self, row: int) -> Frame:
        """Keyframe ``row`` with its images."""
        c = self.columns
        return Frame([self.image(row, k) for k in range(len(self.cameras))], c["image_hw"][row],
                     c["cam_intrinsic"][row], c["cam_sensor2ego"][row], c["cam_ego2global"][row],
                     c["lidar_ego2global"][row], int(c["timestamp"][row]), int(c["scene"][row]), c["cam2bev"][row],
                     int(row))
