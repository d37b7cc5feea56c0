"""The end-to-end phase 2's samples (``[train_fusion] encoder = "trained"``, docs/DESIGN.md 3.2): the current
keyframe and its previous one from the images, as phase 1 reads them (:class:`~pipelines.data.pairs.PairDataset`:
image augmentation, the BEV augmentation ``bda`` before the splat, depth targets, GT boxes moved by ``bda``), plus
the T previous maps from the history store, warped into the current BEV frame with ``bda`` composed into the warp
(:meth:`~pipelines.data.history_store.HistoryReader.previous`), and the slots' ages. Batches collate as phase 1's
(:func:`~pipelines.data.pairs.collate_pairs`: ``history`` stacks to ``B x T x C x H x W``).
"""
from __future__ import annotations

import numpy as np
import torch

from pipelines.core.config import Config
from pipelines.data.history_store import OpenedHistory
from pipelines.data.pairs import PairDataset
from pipelines.data.reader import IngestReader


class EndToEndDataset(torch.utils.data.Dataset):
    """``dataset[(index, epoch)]`` -> a :class:`PairDataset` sample + ``history`` ``T x C x H x W`` float32 and
    ``ages`` ``[T+1]`` seconds (slot 0 the current keyframe)."""

    def __init__(self, costvolume: str, reader: IngestReader, rows: np.ndarray, cfg: Config, stride: int, *,
                 train: bool, seed: int = 0):
        self.pairs = PairDataset(reader, rows, cfg.data, stride, train=train, seed=seed)
        self.history = OpenedHistory(costvolume, cfg.grid)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, key: tuple[int, ...]) -> dict:
        """``(index, epoch)`` or ``(index, epoch, copy)``, as :class:`PairDataset`."""
        history, ages = self.history.opened()
        item = self.pairs[key]
        row = item["row"]
        item["history"] = history.previous(row, item["bda"].numpy())  # T x C x H x W
        item["ages"] = torch.from_numpy(ages[row])
        return item
