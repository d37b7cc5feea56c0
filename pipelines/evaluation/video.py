"""Per-scene videos of streaming detection (``sfcli detect --video``): the BEV view beside the six cameras.

Each frame is the BEV render of :func:`pipelines.evaluation.plots.bev_figure` (GT filled, predictions coloured by
score) on the left and the six camera images on the right, front row FRONT_LEFT, FRONT, FRONT_RIGHT and back row
BACK_LEFT, BACK, BACK_RIGHT (as a driver sees them). One MP4 per scene through OpenCV; where no MP4 encoder opens,
a GIF (Pillow) instead.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from pipelines.core.geometry import box_corners
from pipelines.core.vocabulary import CAMERA_LAYOUT, CAMERAS
from pipelines.evaluation.plots import FOOTPRINT, bev_figure

# Tiles: the images (in CAMERAS order) placed as the cameras sit around the car (CAMERA_LAYOUT).
TILE_ORDER = tuple(tuple(CAMERAS.index(c) for c in row) for row in CAMERA_LAYOUT)
FPS = 2.0                      # keyframes are 0.5 s apart: real time
BEV_SIZE = 480                 # pixels of the square BEV panel (the camera tiles fill the same height)


def footprints(boxes: Mapping[str, np.ndarray]) -> np.ndarray:
    """BEV-frame boxes (``center [M, 3]``, ``size [M, 3]`` w, l, h, ``yaw [M]``) -> footprints ``[M, 4, 2]``."""
    centre = np.asarray(boxes["center"], np.float64).reshape(-1, 3)
    size, yaw = np.asarray(boxes["size"], np.float64).reshape(-1, 3), np.asarray(boxes["yaw"], np.float64)
    return box_corners(centre, size, yaw.reshape(-1))[:, FOOTPRINT, :2]


def camera_mosaic(images: Sequence[np.ndarray], height: int) -> np.ndarray:
    """Six RGB images ``H0 x W0 x 3`` -> one BGR mosaic ``height x W x 3`` (two rows of three, see TILE_ORDER)."""
    tile_h = height // 2
    tile_w = int(round(tile_h * images[0].shape[1] / images[0].shape[0]))
    rows = [np.concatenate([cv2.resize(images[c], (tile_w, tile_h), interpolation=cv2.INTER_AREA) for c in order], 1)
            for order in TILE_ORDER]
    mosaic = np.concatenate(rows, 0)
    return cv2.cvtColor(np.pad(mosaic, ((0, height - mosaic.shape[0]), (0, 0), (0, 0))), cv2.COLOR_RGB2BGR)


def compose_frame(images: Sequence[np.ndarray], gt: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray],
                  title: str, extent: float) -> np.ndarray:
    """One video frame (BGR): the BEV render (GT vs predictions, BEV frame, ``extent`` m) beside the cameras."""
    bev = bev_figure(footprints(gt), footprints(pred), np.asarray(pred["score"]), title, extent=extent,
                     size=BEV_SIZE)
    return np.concatenate([bev, camera_mosaic(images, BEV_SIZE)], 1)


class SceneVideo:
    """Frames of one scene written to ``<stem>.mp4`` (OpenCV ``mp4v``), or to ``<stem>.gif`` if no MP4 encoder
    opens; :meth:`close` returns the file written."""

    def __init__(self, stem: Path) -> None:
        self.stem = Path(stem)
        self.writer: cv2.VideoWriter | None = None
        self.gif: list[np.ndarray] = []  # RGB frames H x W x 3, when no MP4 encoder opened

    def add(self, frame: np.ndarray) -> None:
        """Append one BGR frame ``H x W x 3`` (every frame of a scene has the same size)."""
        if self.writer is None and not self.gif:
            h, w = frame.shape[:2]
            writer = cv2.VideoWriter(str(self.stem.with_suffix(".mp4")), cv2.VideoWriter.fourcc(*"mp4v"), FPS, (w, h))
            self.writer = writer if writer.isOpened() else None
        if self.writer is not None:
            self.writer.write(frame)
        else:
            self.gif.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))

    def close(self) -> Path | None:
        """Finish the file; None when no frame was added."""
        if self.writer is not None:
            self.writer.release()
            return self.stem.with_suffix(".mp4")
        if not self.gif:
            return None
        from PIL import Image  # only on the fallback path

        frames = [Image.fromarray(f) for f in self.gif]
        path = self.stem.with_suffix(".gif")
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / FPS), loop=0)
        return path
