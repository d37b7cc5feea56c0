"""Phase-2 data: cached history volumes (``costvolume.zarr``) and their GT boxes, BEV-augmented together."""
from __future__ import annotations

import os

import numpy as np
import torch

from pipelines.core import stores
from pipelines.core.config import Config, DataConfig
from pipelines.data.augment import augment_bev, augment_boxes, random_bev_augment
from pipelines.data.reader import IngestReader


class VolumeDataset(torch.utils.data.Dataset):
    """``dataset[(index, epoch)]`` -> one cached volume, its ages and its (augmented) GT boxes."""

    def __init__(self, costvolume: str, ingest: str, rows: np.ndarray, cfg: Config, train: bool, seed: int = 0):
        self.costvolume, self.ingest, self.rows = costvolume, ingest, rows
        self.data_cfg: DataConfig = cfg.data
        self.grid, self.train, self.seed = cfg.grid, train, seed
        self.reader = IngestReader(ingest)  # GT boxes, opened lazily per process
        self._pid = -1

    def __len__(self) -> int:
        return len(self.rows)

    def _open(self) -> None:
        if self._pid != os.getpid():  # zarr's event loop does not survive fork: open in each worker
            self._cv = stores.open_store(self.costvolume)
            self._volume = self._cv["volume"]  # the array handle once: a group lookup costs a zarr read
            self._ages = np.asarray(self._cv["ages"][:], np.float32)
            self._pid = os.getpid()

    def __getitem__(self, key: tuple[int, int]) -> dict:
        self._open()
        index, epoch = key
        row = int(self.rows[index])
        volume = torch.from_numpy(np.asarray(self._volume[row], np.float32))  # (T+1) x C x H x W
        boxes = self.reader.boxes(row)
        if self.train:
            m = self._bev_aug(np.random.default_rng([self.seed, epoch, row]))
            volume, boxes = augment_bev(volume, m, self.grid), augment_boxes(boxes, m)
        return {"volume": volume, "ages": torch.from_numpy(self._ages[row]),
                "boxes": {k: v[: self.data_cfg.max_boxes] for k, v in boxes.items()}, "row": row}

    def _bev_aug(self, rng: np.random.Generator) -> np.ndarray:
        c = self.data_cfg
        rot = np.deg2rad(c.bev_rotate_deg)
        flip = 0.5 if c.bev_flip else 0.0
        return random_bev_augment(rng, (-rot, rot), c.bev_scale, flip, flip)


def collate_volumes(items: list[dict]) -> dict:
    """Stack volumes and ages; boxes stay a list of per-sample dicts."""
    return {"volume": torch.stack([it["volume"] for it in items]), "ages": torch.stack([it["ages"] for it in items]),
            "boxes": [it["boxes"] for it in items], "row": torch.tensor([it["row"] for it in items])}
