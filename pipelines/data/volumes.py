"""Phase-2 data: cached history volumes (``costvolume.zarr``, either layout) and their GT boxes, BEV-augmented
together."""
from __future__ import annotations

import os
from collections import OrderedDict
from typing import Sequence

import numpy as np
import torch
import zarr
from torch import Tensor

from pipelines.core import stores
from pipelines.core.config import Config, DataConfig
from pipelines.core.geometry import BevGrid
from pipelines.data.augment import augment_bev, augment_boxes, random_bev_augment
from pipelines.data.history import assemble_slots
from pipelines.data.reader import IngestReader

MAP_CACHE_BYTES = 512 << 20   # decoded maps kept per process by a frames-layout reader (neighbours share maps)


class MapCache:
    """Rows of a ``[N, C, H, W]`` zarr array, decoded on first use and kept (least recently used out) within
    ``max_bytes``."""

    def __init__(self, array: zarr.Array, max_bytes: int = MAP_CACHE_BYTES):
        self.array, self.max_bytes, self.bytes = array, max_bytes, 0
        self._maps: OrderedDict[int, Tensor] = OrderedDict()

    def rows(self, rows: Sequence[int]) -> list[Tensor]:
        """Maps ``[C, H, W]`` of ``rows`` (their stored dtype); the missing ones are read in one call over their
        span (a sample's slots are consecutive rows of one scene, so zarr decodes them together)."""
        missing = sorted({int(r) for r in rows} - self._maps.keys())
        if missing:
            block = np.asarray(self.array[missing[0]:missing[-1] + 1])  # span x C x H x W
            for r in missing:
                self._keep(r, torch.from_numpy(block[r - missing[0]]))
        out = [self._maps[int(r)] for r in rows]
        for r in rows:
            self._maps.move_to_end(int(r))
        self._evict(len(set(rows)))
        return out

    def _keep(self, row: int, m: Tensor) -> None:
        self._maps[row] = m
        self.bytes += m.nbytes

    def _evict(self, keep: int) -> None:
        """Drop least recently used maps past ``max_bytes``, never the ``keep`` most recent."""
        while self.bytes > self.max_bytes and len(self._maps) > keep:
            self.bytes -= self._maps.popitem(last=False)[1].nbytes


class HistoryReader:
    """Per-sample volumes ``[T+1, C, H, W]`` float16 of a costvolume store of either layout.

    Dense: the stored volume. Frames: the sample's slot maps (through a :class:`MapCache`), assembled by
    :func:`pipelines.data.history.assemble_slots` with the stored warps: bit-identical to the dense layout.
    """

    def __init__(self, group: zarr.Group, grid: BevGrid, *, cache_bytes: int = MAP_CACHE_BYTES):
        self.layout, self.frames, self.grid = str(group.attrs.get("layout", "dense")), int(group.attrs["frames"]), grid
        if self.layout == "dense":
            self._volume = group["volume"]  # the array handle once: a group lookup costs a zarr read
            return
        self._maps = MapCache(group["maps"], cache_bytes)
        self._slots, self._history = np.asarray(group["slots"][:]), np.asarray(group["history"][:])
        self._transforms = np.asarray(group["transforms"][:])

    def volume(self, row: int) -> Tensor:
        """The volume of ingest row ``row``: ``[T+1, C, H, W]`` float16."""
        if self.layout == "dense":
            return torch.from_numpy(np.asarray(self._volume[row]))
        history = int(self._history[row])
        n = max(history, 1) if self.frames else 0
        maps = self._maps.rows(self._slots[row, :n + 1])
        return assemble_slots(maps, history, self.frames, self._transforms[row], self.grid)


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
            self._history = HistoryReader(self._cv, self.grid)
            self._ages = np.asarray(self._cv["ages"][:], np.float32)
            self._pid = os.getpid()

    def __getitem__(self, key: tuple[int, ...]) -> dict:
        """``(index, epoch)``, or ``(index, epoch, copy)`` for a class-balanced list's repeat (its own augmentation)."""
        self._open()
        index, epoch, *copy = key
        row = int(self.rows[index])
        volume = self._history.volume(row).float()  # (T+1) x C x H x W
        boxes = self.reader.boxes(row, seen_only=self.train and self.data_cfg.seen_boxes_only)
        if self.train:
            m = self._bev_aug(np.random.default_rng([self.seed, epoch, row, *copy]))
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
