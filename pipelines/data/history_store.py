"""The history store (``sfcli costvolume`` writes it, phase 2, ``sfcli eval`` and the benchmarks read it): its plan,
its writer and its reader.

Per sample (ingest row) the store holds its history of T = ``frames`` previous keyframes: the history plan of
:mod:`pipelines.data.history` (slot ``j`` of row ``r`` in a scene starting at ``s`` shows row ``max(r - j, s)``;
scenes never mix), the slots' ages and their warps into the sample's BEV frame.

Two layouts (attribute ``layout``), one chunk per row, zstd; both hold ``ages [N, T+1]`` float32, ``history [N]``
int32, ``rows [N]`` int64 (written whole when the store is created) and ``done [N]`` bool:

- ``shared`` (default): ``maps [N, C, H, W]`` float16 (each keyframe's map once, shared by the samples that read
  it), ``slots [N, T+1]`` int64 and ``transforms [N, T, 4, 4]`` float64 (bev_slot <- bev_row). The volume is
  assembled on read (:class:`HistoryReader`), bit-identical to the dense one. ~1/(T+1) of the dense size. Stores
  written before the rename say ``frames``: read as ``shared``.
- ``dense``: ``volume [N, T+1, C, H, W]`` float16, assembled by the writer.

Attributes: ``frames``, ``layout``, ``grid``, ``C``, ``upstream`` {features, ingest, encoder}, ``config``, and
``complete`` (last) + ``fingerprint``.

- plan: :class:`HistoryPlan` (:func:`make_history_plan`);
- writer: :func:`create_history_store`, :func:`reopen_history_store`, :func:`write_rows` (background threads,
  each row flagged done once written), :func:`finalize_history_store`;
- reader: :class:`HistoryReader` (a sample's volume), :class:`VolumeDataset` (phase 2's samples: volume, ages, GT
  boxes, BEV-augmented together) and :func:`collate_volumes`.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import os
from collections import OrderedDict, deque
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
import torch
import zarr
from torch import Tensor

from pipelines.core import stores
from pipelines.core.config import Config, DataConfig, config_to_dict
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import BevGrid
from pipelines.data.augment import augment_bev, augment_boxes, random_bev_augment
from pipelines.data.history import (
    assemble_slots,
    history_counts,
    history_slots,
    slot_ages,
    slot_transforms,
    warp_slots,
)
from pipelines.data.reader import IngestReader

STAGE = "costvolume"                                 # the stage that writes it (its ``stage`` attribute)
LAYOUTS = ("shared", "dense")
DEFAULT_LAYOUT = "shared"                            # why: docs/DESIGN.md section 4.4
FORMER_LAYOUTS = {"frames": "shared"}                # layout names stores may still hold -> today's
CODEC = zarr.codecs.ZstdCodec(level=1)  # maps / volumes: level 3 packs them no smaller, slower (bench_costvolume)
WRITERS = max(1, min(8, (os.cpu_count() or 2) // 2))  # threads compressing + writing volumes (zstd drops the GIL)
MAP_CACHE_BYTES = 512 << 20   # decoded maps kept per process by a shared-layout reader (neighbours share maps)


# ----------------------------------------------------------------------------- the history plan
@dataclasses.dataclass(frozen=True)
class HistoryPlan:
    """The history of every ingest row (:mod:`pipelines.data.history`): which row each slot shows, how old it is and
    its warp."""

    slots: np.ndarray       # [N, T+1] int64 ingest row shown in each slot
    history: np.ndarray     # [N] int32 real history frames
    ages: np.ndarray        # [N, T+1] float32 seconds
    transforms: np.ndarray  # [N, T, 4, 4] float64 bev_slot <- bev_row of slots 1..T

    @property
    def frames(self) -> int:
        return self.slots.shape[1] - 1


def make_history_plan(ingest: zarr.Group, frames: int) -> HistoryPlan:
    """The :class:`HistoryPlan` of an ingest store's rows for T = ``frames``."""
    s = ingest["samples"]
    scene_start, timestamp = np.asarray(s["scene_start"][:]), np.asarray(s["timestamp"][:])
    slots = history_slots(scene_start, frames)
    return HistoryPlan(slots, history_counts(scene_start, frames), slot_ages(timestamp, slots),
                       slot_transforms(np.asarray(s["lidar_ego2global"][:]), slots))


# ----------------------------------------------------------------------------- the writer
def create_history_store(out: str, frames: int, cfg: Config, upstream: dict, plan: HistoryPlan,
                         layout: str) -> zarr.Group:
    """The empty history store of ``layout`` with its plan's arrays written, ``complete = False``."""
    grid, c, n = cfg.grid, cfg.model.context_channels, len(plan.history)
    group = stores.create_store(out, STAGE, config_to_dict(cfg), upstream, frames=frames, layout=layout,
                                grid=config_to_dict(cfg.grid), C=c, num_samples=n)
    if layout == "dense":
        stores.empty(group, "volume", (n, frames + 1, c, grid.ny, grid.nx), np.float16, fill_value=0,
                     compressors=CODEC)
    else:
        stores.empty(group, "maps", (n, c, grid.ny, grid.nx), np.float16, fill_value=0, compressors=CODEC)
        stores.put(group, "slots", plan.slots, chunk_rows=n)
        stores.put(group, "transforms", plan.transforms, chunk_rows=n)
    stores.put(group, "ages", plan.ages, chunk_rows=n)
    stores.put(group, "history", plan.history, chunk_rows=n)
    stores.put(group, "rows", np.arange(n, dtype=np.int64), chunk_rows=n)
    stores.empty(group, "done", (n,), bool, fill_value=False)
    return group


def reopen_history_store(out: str, frames: int, cfg: Config, upstream: dict, layout: str) -> zarr.Group:
    """The interrupted history store, refused unless it was started with the same frames, layout, inputs and
    config."""
    group = stores.open_store(out, mode="r+")
    a = group.attrs
    same = {"stage": (a.get("stage"), STAGE), "frames": (a.get("frames"), frames),
            "layout": (store_layout(group), layout), "config": (a.get("config"), config_to_dict(cfg)),
            "upstream": (a.get("upstream"), upstream)}
    stores.require_same_start(out, same, f"sfcli costvolume --frames {frames} --layout {layout} --overwrite")
    return group


def store_layout(group: zarr.Group) -> str:
    """A history store's layout, one of :data:`LAYOUTS`."""
    return layout_of(group.attrs)


def layout_of(attrs: Mapping) -> str:
    """The layout a history store's attributes name, in today's words (stores written before layouts existed are
    dense; "frames" is the shared layout's former name)."""
    stored = str(attrs.get("layout", "dense"))
    return FORMER_LAYOUTS.get(stored, stored)


def finalize_history_store(out: str) -> str:
    """Mark a history store complete once every row is done (after sharded runs); returns its fingerprint. The
    identity holds the layout as stored, so a store written as "frames" keeps its fingerprint."""
    group = stores.open_store(out, mode="r+")
    done = stores.rows_done(group)
    if not done.all():
        raise StageError(f"{out}: {int((~done).sum())} of {len(done)} samples are not written yet; "
                         f"run the remaining `sfcli costvolume --shard i/n --resume` shards first")
    stored = str(group.attrs.get("layout", "dense"))
    return stores.finalize(group, {"frames": int(group.attrs["frames"]), "layout": stored, "num_samples": len(done)})


def write_row(group: zarr.Group, name: str, row: int, data: np.ndarray) -> None:
    """Write one row's chunk of ``group[name]``, then flag the row done."""
    group[name][row] = data
    stores.mark_done(group, [row])


def write_rows(group: zarr.Group, name: str, items: Iterator[tuple[int, np.ndarray]], total: int,
               run: StageRun) -> int:
    """Write ``(row, data)`` items into ``group[name]`` through ``WRITERS`` background threads (compression overlaps
    the next rows' compute; at most ``WRITERS + 1`` rows pending); returns the number written. A failed write is
    raised here."""
    pending: deque = deque()
    count = 0
    with concurrent.futures.ThreadPoolExecutor(max_workers=WRITERS) as writer:
        for row, data in run.track(items, total, "samples"):
            with run.phase("write (waiting)"):
                while len(pending) > WRITERS:
                    pending.popleft().result()
            pending.append(writer.submit(write_row, group, name, row, data))
            count += 1
        with run.phase("write (waiting)"):
            for future in pending:
                future.result()
    return count


# ----------------------------------------------------------------------------- the reader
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
    """Per-sample volumes ``[T+1, C, H, W]`` float16 of a history store of either layout.

    Dense: the stored volume. Shared: the sample's slot maps (through a :class:`MapCache`), assembled by
    :func:`pipelines.data.history.assemble_slots` with the stored warps: bit-identical to the dense layout.
    """

    def __init__(self, group: zarr.Group, grid: BevGrid, *, cache_bytes: int = MAP_CACHE_BYTES):
        self.layout, self.frames, self.grid = store_layout(group), int(group.attrs["frames"]), grid
        self.channels = int(group.attrs["C"])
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

    def previous(self, row: int, bda: np.ndarray) -> Tensor:
        """The T previous maps of ingest row ``row`` in its BEV frame moved by the augmentation ``bda`` ``[4, 4]``:
        ``[T, C, H, W]`` (float16 values, as the store holds them, in float32), the end-to-end phase 2's history.
        Shared layout: each slot map warped once, ``bda`` composed into its warp (bev_slot <- bev_row <- augmented);
        dense: the stored slots resampled by ``bda`` (:func:`pipelines.data.augment.augment_bev`). With ``bda`` the
        identity, :meth:`volume`'s slots 1..T, bitwise."""
        if self.layout == "dense":
            stored = torch.from_numpy(np.asarray(self._volume[row, 1:])).float()
            return stored if np.array_equal(bda, np.eye(4)) else augment_bev(stored, bda, self.grid).half().float()
        out = torch.empty((self.frames, self.channels, self.grid.ny, self.grid.nx), dtype=torch.float16)
        if not self.frames:
            return out.float()
        n = max(int(self._history[row]), 1)
        warps = self._transforms[row, :n] @ np.linalg.inv(bda)  # n x 4 x 4: bev_slot <- augmented bev_row
        return warp_slots(out, self._maps.rows(self._slots[row, 1:n + 1]), warps, self.grid).float()


class OpenedHistory:
    """A history store's :class:`HistoryReader` and ages ``[N, T+1]``, opened on first use in each process (zarr's
    event loop does not survive the fork of DataLoader workers)."""

    def __init__(self, url: str, grid: BevGrid):
        self.url, self.grid, self._pid = url, grid, -1

    def opened(self) -> tuple[HistoryReader, np.ndarray]:
        if self._pid != os.getpid():
            group = stores.open_store(self.url)
            self._reader, self._ages = HistoryReader(group, self.grid), np.asarray(group["ages"][:], np.float32)
            self._pid = os.getpid()
        return self._reader, self._ages


class VolumeDataset(torch.utils.data.Dataset):
    """``dataset[(index, epoch)]`` -> one sample's volume, its ages and its (augmented) GT boxes."""

    def __init__(self, costvolume: str, ingest: str, rows: np.ndarray, cfg: Config, train: bool, seed: int = 0):
        self.costvolume, self.ingest, self.rows = costvolume, ingest, rows
        self.data_cfg: DataConfig = cfg.data
        self.grid, self.train, self.seed = cfg.grid, train, seed
        self.reader = IngestReader(ingest)  # GT boxes, opened lazily per process
        self.history = OpenedHistory(costvolume, cfg.grid)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, key: tuple[int, ...]) -> dict:
        """``(index, epoch)``, or ``(index, epoch, copy)`` for a class-balanced list's repeat (its own augmentation)."""
        history, ages = self.history.opened()
        index, epoch, *copy = key
        row = int(self.rows[index])
        volume = history.volume(row).float()  # (T+1) x C x H x W
        boxes = self.reader.boxes(row, seen_only=self.train and self.data_cfg.seen_boxes_only)
        if self.train:
            m = self._bev_aug(np.random.default_rng([self.seed, epoch, row, *copy]))
            volume, boxes = augment_bev(volume, m, self.grid), augment_boxes(boxes, m)
        return {"volume": volume, "ages": torch.from_numpy(ages[row]),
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
