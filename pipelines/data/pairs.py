"""Phase-1 data: ingest.zarr rows + images -> augmented (current, previous) keyframe pairs.

Image augmentation is one 3x3 pixel transform ``ida`` (original pixel -> network pixel, pixel centres at
integers) used both to warp the image and, by the model, to undo it when lifting; intrinsics stay those
of the original image. BEV augmentation is one 4x4 ``bda`` applied to the BEV frame (``cam2bev' = bda @
cam2bev``) and to the boxes. zarr is opened lazily in each process (DataLoader workers fork).
"""
from __future__ import annotations

import numpy as np
import torch

from pipelines.core.config import DataConfig
from pipelines.core.transforms import curr2prev_transforms
from pipelines.data.augment import augment_boxes, image_aug_matrix, random_bev_augment, sample_image_aug, warp_image
from pipelines.data.reader import IngestReader

IMAGE_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
IMAGE_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)


# ----------------------------------------------------------------------------- depth targets


def normalise_image(img: np.ndarray) -> np.ndarray:
    """RGB uint8 ``H x W x 3`` -> normalised float32 ``3 x H x W``."""
    return ((img.astype(np.float32) - IMAGE_MEAN) / IMAGE_STD).transpose(2, 0, 1)


def depth_target_map(uvd: np.ndarray, ida: np.ndarray, out_hw: tuple[int, int], stride: int) -> np.ndarray:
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


# ----------------------------------------------------------------------------- network images
def image_transforms(image_hw: np.ndarray, cfg: DataConfig, train: bool, rng: np.random.Generator) -> np.ndarray:
    """One image transform per camera ``[N, 3, 3]`` (original pixel -> network pixel) for images of size
    ``image_hw [N, 2]``: random with ``train``, else the test-time centred resize-crop (``rng`` then unused)."""
    augs = [sample_image_aug(tuple(hw), cfg, train, rng) for hw in image_hw]
    return np.stack([image_aug_matrix(a, cfg.image_size) for a in augs])


def network_images(images: list[np.ndarray], ida: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """RGB images ``H0 x W0 x 3`` warped by ``ida [N, 3, 3]`` and normalised: ``N x 3 x H x W`` float32."""
    return np.stack([normalise_image(warp_image(img, ida[c], image_size)) for c, img in enumerate(images)])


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

    def __getitem__(self, key: tuple[int, ...]) -> dict:
        """``(index, epoch)``, or ``(index, epoch, copy)`` for a class-balanced list's repeat (its own augmentation)."""
        index, epoch, *copy = key
        row = int(self.rows[index])
        prev_row = int(self.prev[row]) if self.prev[row] >= 0 else row
        rng = np.random.default_rng([self.seed, epoch, row, *copy])
        cur, prev = self.reader.sample(row), self.reader.sample(prev_row)
        n = len(cur["image_path"])
        ida = image_transforms(cur["image_hw"], self.cfg, self.train, rng)  # N x 3 x 3
        bda = self._bev_aug(rng)
        boxes = augment_boxes(self.reader.boxes(row, seen_only=self.train and self.cfg.seen_boxes_only), bda)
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
            "depth": torch.from_numpy(np.stack([depth_target_map(uvd, ida[c], self.cfg.image_size, self.stride)
                                                for c, uvd in enumerate(self.reader.lidar_depths(row, n))])),
            "bda": torch.from_numpy(bda),  # float64: the end-to-end history composes it into its warps
            "boxes": {k: v[: self.cfg.max_boxes] for k, v in boxes.items()},
            "row": row,
        }

    def _images(self, frame: dict, ida: np.ndarray) -> np.ndarray:
        """One frame's six images, warped and normalised: ``N x 3 x H x W``."""
        return network_images([self.reader.image(p) for p in frame["image_path"]], ida, self.cfg.image_size)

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
