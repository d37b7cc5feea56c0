"""The sensor rig: the embedded real nuScenes calibration (six cameras and LIDAR_TOP), as the synthetic world renders
it and as benchmarks and tests feed it to the network.

Frames: ``sensor2ego`` maps camera coordinates (x right, y down, z forward) to the ego frame (x forward, y left,
z up); intrinsics are in pixels of the image size asked for.
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from importlib.resources import files

import numpy as np

from pipelines.core.config import DataConfig
from pipelines.core.geometry import make_transform, quat_to_matrix, scale_intrinsic
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.augment import image_aug_matrix, sample_image_aug

LIDAR_PERIOD = 0.05        # s per LIDAR_TOP revolution (20 Hz); its timestamp marks the end of the sweep
SWEEP_START_YAW = np.pi / 2  # ego-frame azimuth where a sweep begins; it turns clockwise (like nuScenes)


def rig_path() -> str:
    """Path of the embedded nuScenes rig calibration (``pipelines/data/nuscenes_rig.json``)."""
    return str(files("pipelines.data") / "nuscenes_rig.json")


@dataclass(frozen=True)
class Camera:
    """One camera of the rig at the image size it was loaded for."""

    name: str
    translation: list[float]     # sensor -> ego, as in the rig file
    rotation: list[float]        # [w, x, y, z]
    intrinsic: np.ndarray        # 3 x 3 for the rendered size
    width: int
    height: int
    time_offset: float           # s relative to the LIDAR_TOP timestamp of the same sweep

    @property
    def sensor2ego(self) -> np.ndarray:
        return make_transform(np.array(self.translation), np.array(self.rotation))


@dataclass(frozen=True)
class Rig:
    """Six cameras and LIDAR_TOP (sensor -> ego calibration)."""

    cameras: tuple[Camera, ...]
    lidar_translation: list[float]
    lidar_rotation: list[float]

    @property
    def lidar2ego(self) -> np.ndarray:
        return make_transform(np.array(self.lidar_translation), np.array(self.lidar_rotation))

    def camera(self, name: str) -> Camera:
        return next(c for c in self.cameras if c.name == name)

    # The cameras as arrays, in ``cameras`` order (the localization-potential analysis reads them vectorised).
    @functools.cached_property
    def names(self) -> tuple[str, ...]:
        """Camera names ``[N]``."""
        return tuple(c.name for c in self.cameras)

    @functools.cached_property
    def sensor2ego(self) -> np.ndarray:
        """Sensor -> ego transforms ``[N, 4, 4]``."""
        return np.stack([c.sensor2ego for c in self.cameras])

    @functools.cached_property
    def intrinsic(self) -> np.ndarray:
        """Intrinsics ``[N, 3, 3]`` at the loaded image size."""
        return np.stack([c.intrinsic for c in self.cameras])

    @property
    def hw(self) -> tuple[int, int]:
        """(height, width) of the images (every camera of a rig file has the same size)."""
        return self.cameras[0].height, self.cameras[0].width


def camera_time_offset(rotation: list[float]) -> float:
    """When the sweep passes the camera's optical axis, relative to the sweep's end (s, in (-0.05, 0])."""
    axis = quat_to_matrix(np.array(rotation))[:, 2]
    yaw = np.arctan2(axis[1], axis[0])
    return float(-LIDAR_PERIOD + LIDAR_PERIOD * (np.mod(SWEEP_START_YAW - yaw, 2 * np.pi) / (2 * np.pi)))


@functools.lru_cache(maxsize=8)
def load_rig(image_scale: float) -> Rig:
    """The nuScenes rig with intrinsics scaled to ``round(1600 s) x round(900 s)`` images."""
    rig = parse_rig(json.loads(open(rig_path()).read()), image_scale)
    assert len(rig.cameras) == len(CAMERAS), "the embedded rig has all six cameras"
    return rig


def parse_rig(data: dict, image_scale: float = 1.0) -> Rig:
    """A rig JSON's content (the embedded rig's format: ``image_size``, ``cameras.<name>.translation / rotation /
    camera_intrinsic``, ``lidar.LIDAR_TOP``) -> :class:`Rig` of the cameras it has, in CAMERAS order, intrinsics
    scaled by ``image_scale``. A rig without ``lidar`` gets LIDAR_TOP at the ego origin. Raises KeyError /
    ValueError / TypeError on a malformed file."""
    w0, h0 = data["image_size"]
    width, height = int(round(w0 * image_scale)), int(round(h0 * image_scale))
    cams = []
    for name in (c for c in CAMERAS if c in data["cameras"]):
        c = data["cameras"][name]
        k = scale_intrinsic(np.array(c["camera_intrinsic"], dtype=np.float64).reshape(3, 3), width / w0, height / h0)
        cams.append(Camera(name, c["translation"], c["rotation"], k, width, height,
                           camera_time_offset(c["rotation"])))
    lidar = data.get("lidar", {}).get("LIDAR_TOP", {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]})
    return Rig(tuple(cams), lidar["translation"], lidar["rotation"])


def rig_inputs(image_size: tuple[int, int], cameras: tuple[str, ...] = CAMERAS) -> tuple[np.ndarray, ...]:
    """The embedded nuScenes rig as network inputs of ``image_size`` (H, W), for benchmarks and tests: intrinsics
    (1600 x 900) ``[n, 3, 3]``, sensor2ego ``[n, 4, 4]`` and the test-time image transform ``[n, 3, 3]``."""
    by_name = {c.name: c for c in load_rig(1.0).cameras}
    cams = [by_name[c] for c in cameras]
    aug = sample_image_aug((cams[0].height, cams[0].width), DataConfig(image_size=tuple(image_size)), False,
                           np.random.default_rng(0))
    ida = image_aug_matrix(aug, tuple(image_size))
    return (np.stack([c.intrinsic for c in cams]), np.stack([c.sensor2ego for c in cams]),
            np.broadcast_to(ida, (len(cams), 3, 3)).copy())
