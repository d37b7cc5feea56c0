"""The end-to-end phase 2's samples (``[train_fusion] encoder = "trained"``, docs/DESIGN.md 3.2): the current
keyframe and its previous one from the images, as phase 1 reads them (:class:`~pipelines.data.pairs.PairDataset`:
image augmentation, the BEV augmentation ``bda`` before the splat, depth targets, GT boxes moved by ``bda``), plus
the T previous maps from the history store, warped into the current BEV frame with ``bda`` composed into the warp
(:meth:`~pipelines.data.history_store.HistoryReader.previous`), and the slots' ages.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from pipelines.core import stores
from pipelines.core.config import Config
from pipelines.data.history_store import HistoryReader
from pipelines.data.pairs import PairDataset, collate_pairs
from pipelines.data.reader import IngestReader


class EndToEndDataset(torch.utils.data.Dataset):
    """``dataset[(index, epoch)]`` -> a :class:`PairDataset` sample + ``history`` ``T x C x H x W`` float32 and
    ``ages`` ``[T+1]`` seconds (slot 0 the current keyframe)."""

    def __init__(self, costvolume: str, reader: IngestReader, rows: np.ndarray, cfg: Config, stride: int, *,
                 train: bool, seed: int = 0):
        self.pairs = PairDataset(reader, rows, cfg.data, stride, train=train, seed=seed)
        self.costvolume, self.grid = costvolume, cfg.grid
        self._pid = -1

    def __len__(self) -> int:
        return len(self.pairs)

    def _open(self) -> None:
        if self._pid != os.getpid():  # zarr's event loop does not survive fork: open in each worker
            group = stores.open_store(self.costvolume)
            self._history = HistoryReader(group, self.grid)
            self._ages = np.asarray(group["ages"][:], np.float32)
            self._pid = os.getpid()

    def __getitem__(self, key: tuple[int, ...]) -> dict:
        """``(index, epoch)`` or ``(index, epoch, copy)``, as :class:`PairDataset`."""
        self._open()
        item = self.pairs[key]
        row = item["row"]
        item["history"] = self._history.previous(row, item["bda"].double().numpy())  # T x C x H x W
        item["ages"] = torch.from_numpy(self._ages[row])
        return item


def collate_end_to_end(items: list[dict]) -> dict:
    """Stack :class:`EndToEndDataset` samples (``history`` ``B x T x C x H x W``); boxes stay a list."""
    return collate_pairs(items)
