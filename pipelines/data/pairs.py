"""Phase-1 data: ingest.zarr rows + images -> augmented (current, previous) keyframe pairs.

Image augmentation is one 3x3 pixel transform ``ida`` (original pixel -> network pixel, pixel centres at
integers) used both to warp the image and, by the model, to undo it when lifting; intrinsics stay those
of the original image. BEV augmentation is one 4x4 ``bda`` applied to the BEV frame (``cam2bev' = bda @
cam2bev``) and to the boxes. zarr is opened lazily in each process (DataLoader workers fork).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from pipelines.core import stores
from pipelines.core.config import DataConfig
from pipelines.core.contract import StageError
from pipelines.data.augment import augment_boxes, random_bev_augment
from pipelines.data.vocabulary import CAMERAS
from pipelines.model.stereo import curr2prev_transforms

IMAGE_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
IMAGE_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
SAMPLE_KEYS = ("scene", "frame", "scene_start", "prev", "timestamp", "split", "lidar_ego2global",
               "cam_intrinsic", "cam_sensor2ego", "cam_ego2global", "cam2bev", "image_path", "image_hw")
BOX_KEYS = ("center", "size", "yaw", "velocity", "label")


# ----------------------------------------------------------------------------- image augmentation
@dataclass(frozen=True)
class ImageAug:
    """One image transform: resize by ``scale``, crop at ``(x0, y0)``, optional flip, rotate by ``rotate_deg``."""

    scale: float
    x0: float
    y0: float
    flip: bool
    rotate_deg: float


def sample_image_aug(orig_hw: tuple[int, int], cfg: DataConfig, train: bool, rng: np.random.Generator) -> ImageAug:
    """Random (train) or centred deterministic (test) augmentation for an image of ``orig_hw``."""
    h_out, w_out = cfg.image_size
    base = w_out / orig_hw[1]
    scale = base * (1 + rng.uniform(*cfg.resize_jitter)) if train else base
    new_h, new_w = orig_hw[0] * scale, orig_hw[1] * scale
    y0 = new_h * (1 - cfg.crop_bottom) - h_out
    x0 = rng.uniform(0, max(new_w - w_out, 0)) if train else (new_w - w_out) / 2
    flip = bool(train and cfg.flip and rng.random() < 0.5)
    rot = float(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg)) if train else 0.0
    return ImageAug(float(scale), float(x0), float(y0), flip, rot)


def image_aug_matrix(aug: ImageAug, out_hw: tuple[int, int]) -> np.ndarray:
    """3x3 pixel transform (original -> network image) for ``aug``; pixel centres at integer coordinates."""
    h, w = out_hw
    m = np.array([[aug.scale, 0, 0.5 * aug.scale - 0.5 - aug.x0],
                  [0, aug.scale, 0.5 * aug.scale - 0.5 - aug.y0], [0, 0, 1]])
    if aug.flip:
        m = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]]) @ m
    if aug.rotate_deg:
        c = np.array([(w - 1) / 2, (h - 1) / 2])
        r = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), aug.rotate_deg, 1.0)
        m = np.vstack([r, [0, 0, 1]]) @ m
    return m


def rig_inputs(image_size: tuple[int, int], cameras: tuple[str, ...] = CAMERAS) -> tuple[np.ndarray, ...]:
    """The embedded nuScenes rig as network inputs of ``image_size`` (H, W), for benchmarks and tests: intrinsics
    (1600 x 900) ``[n, 3, 3]``, sensor2ego ``[n, 4, 4]`` and the test-time image transform ``[n, 3, 3]``."""
    from pipelines.synth.world import load_rig

    by_name = {c.name: c for c in load_rig(1.0).cameras}
    cams = [by_name[c] for c in cameras]
    aug = sample_image_aug((cams[0].height, cams[0].width), DataConfig(image_size=tuple(image_size)), False,
                           np.random.default_rng(0))
    ida = image_aug_matrix(aug, tuple(image_size))
    return (np.stack([c.intrinsic for c in cams]), np.stack([c.sensor2ego for c in cams]),
            np.broadcast_to(ida, (len(cams), 3, 3)).copy())


def warp_image(img: np.ndarray, ida: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Original image ``H0 x W0 x 3`` -> network image ``H x W x 3`` through ``ida``."""
    return cv2.warpAffine(img, ida[:2], (out_hw[1], out_hw[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT)


def normalise_image(img: np.ndarray) -> np.ndarray:
    """RGB uint8 ``H x W x 3`` -> normalised float32 ``3 x H x W``."""
    return ((img.astype(np.float32) - IMAGE_MEAN) / IMAGE_STD).transpose(2, 0, 1)


def depth_targets(uvd: np.ndarray, ida: np.ndarray, out_hw: tuple[int, int], stride: int) -> np.ndarray:
    """LiDAR ``[P, 3]`` (u, v original pixels, depth) -> nearest depth per stride cell ``[H/s, W/s]`` (0 = none)."""
    h, w = out_hw[0] // stride, out_hw[1] // stride
    uv = uvd[:, :2] @ ida[:2, :2].T + ida[:2, 2]
    cell = np.floor((uv + 0.5) / stride).astype(np.int64)
    keep = (cell[:, 0] >= 0) & (cell[:, 0] < w) & (cell[:, 1] >= 0) & (cell[:, 1] < h) & (uvd[:, 2] > 0)
    flat = cell[keep, 1] * w + cell[keep, 0]
    out = np.full(h * w, np.inf, dtype=np.float32)
    np.minimum.at(out, flat, uvd[keep, 2].astype(np.float32))
    out[np.isinf(out)] = 0.0
    return out.reshape(h, w)


# ----------------------------------------------------------------------------- store access
class IngestReader:
    """Row access to an ingest store, opened lazily per process (safe across DataLoader forks)."""

    def __init__(self, url: str, dataroot: str | None = None) -> None:
        self.url = url
        group = stores.require_complete(url, "ingest", "sfcli ingest DATAROOT --out " + url)
        self.num_samples = int(group.attrs["num_samples"])
        self.dataroot = Path(dataroot or group.attrs["dataroot"])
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
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise StageError(f"{path}: missing or unreadable image; check the dataroot or rerun `sfcli ingest`")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- phase-1 pairs
class PairDataset(torch.utils.data.Dataset):
    """(current, previous keyframe) pairs for phase 1; ``dataset[(row, epoch)]`` -> one sample dict.

    The previous keyframe is the row's ``prev`` (the row itself at a scene start: it matches against itself).
    Both frames share one image augmentation per camera; training adds a BEV augmentation ``bda``.
    With ``pairs=False`` only the current frame's images are loaded (``images`` is ``1 x N x 3 x H x W``).
    """

    def __init__(self, reader: IngestReader, rows: np.ndarray, cfg: DataConfig, stride: int, train: bool,
                 seed: int = 0, pairs: bool = True) -> None:
        self.reader, self.rows, self.cfg, self.stride, self.train, self.seed = reader, rows, cfg, stride, train, seed
        self.pairs = pairs
        self.prev = reader.column("prev")

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        index, epoch = key
        row = int(self.rows[index])
        prev_row = int(self.prev[row]) if self.prev[row] >= 0 else row
        rng = np.random.default_rng([self.seed, epoch, row])
        cur, prev = self.reader.sample(row), self.reader.sample(prev_row)
        n = len(cur["image_path"])
        augs = [sample_image_aug(tuple(cur["image_hw"][c]), self.cfg, self.train, rng) for c in range(n)]
        ida = np.stack([image_aug_matrix(a, self.cfg.image_size) for a in augs])  # N x 3 x 3
        bda = self._bev_aug(rng)
        boxes = augment_boxes(self.reader.boxes(row), bda)
        frames = (cur, prev) if self.pairs else (cur,)
        return {
            "images": torch.from_numpy(np.stack([self._images(f, ida) for f in frames])),  # F x N x 3 x H x W
            "intrinsics": torch.from_numpy(cur["cam_intrinsic"]).float(),
            "sensor2ego": torch.from_numpy(cur["cam_sensor2ego"]).float(),
            "cam2bev": torch.from_numpy(bda @ cur["cam2bev"]).float(),
            "prev_intrinsics": torch.from_numpy(prev["cam_intrinsic"]).float(),
            "curr2prev": curr2prev_transforms(*[torch.from_numpy(x)[None] for x in (
                cur["cam_ego2global"], cur["cam_sensor2ego"], prev["cam_ego2global"], prev["cam_sensor2ego"])])[0],
            "ida": torch.from_numpy(ida).float(),
            "depth": torch.from_numpy(np.stack([depth_targets(self.reader.lidar_depth(row, c, n), ida[c],
                                                              self.cfg.image_size, self.stride) for c in range(n)])),
            "bda": torch.from_numpy(bda).float(),
            "boxes": {k: v[: self.cfg.max_boxes] for k, v in boxes.items()},
            "row": row,
        }

    def _images(self, frame: dict, ida: np.ndarray) -> np.ndarray:
        """One frame's six images, warped and normalised: ``N x 3 x H x W``."""
        return np.stack([normalise_image(warp_image(self.reader.image(p), ida[c], self.cfg.image_size))
                         for c, p in enumerate(frame["image_path"])])

    def _bev_aug(self, rng: np.random.Generator) -> np.ndarray:
        if not self.train:
            return np.eye(4)
        c = self.cfg
        rot = np.deg2rad(c.bev_rotate_deg)
        return random_bev_augment(rng, (-rot, rot), c.bev_scale, 0.5 if c.bev_flip else 0.0,
                                  0.5 if c.bev_flip else 0.0)


def collate_pairs(items: list[dict]) -> dict:
    """Stack a list of :class:`PairDataset` samples; boxes stay a list of per-sample dicts."""
    out = {k: torch.stack([it[k] for it in items]) for k in items[0] if torch.is_tensor(items[0][k])}
    out["boxes"] = [it["boxes"] for it in items]
    out["row"] = torch.tensor([it["row"] for it in items])
    return out
