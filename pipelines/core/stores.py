"""Chunked zarr v3 stores shared by every stage (docs/DESIGN.md section 4).

A store is a zarr group. Its attributes carry ``stage``, ``package_version``, the resolved ``config``,
``upstream`` (name -> fingerprint record of each input), ``complete`` (set true as the very last write) and,
once complete, its own ``fingerprint``. Rows are chunked one per sample/frame along the first axis;
ragged per-row data is stored as ``<name>/values`` plus ``<name>/offsets`` (``[rows + 1]``).
Paths may be local paths or fsspec URLs (``file://``, ``memory://``, ``s3://`` ...).
"""
from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import numpy.typing as npt
import zarr
import zarr.codecs

from pipelines import __version__
from pipelines.core.config import fingerprint
from pipelines.core.contract import StageError, is_url, remove_path
from pipelines.core.distributed import barrier

if TYPE_CHECKING:
    from zarr.core.array import CompressorsLike

STRING = np.dtypes.StringDType()
_COMPRESSOR = zarr.codecs.ZstdCodec(level=3)
_RAGGED_CHUNK = 1 << 16


def _location(url: str | os.PathLike) -> str:
    """Local path for plain paths and ``file://`` URLs; other URLs unchanged."""
    s = str(url)
    return s[len("file://"):] if s.startswith("file://") else s


def exists(url: str | os.PathLike) -> bool:
    """True if a zarr group is present at ``url``."""
    loc = _location(url)
    if not is_url(loc):
        return (Path(loc) / "zarr.json").is_file()
    try:
        zarr.open_group(loc, mode="r")
        return True
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, KeyError, ValueError):
        return False


def state(url: str | os.PathLike) -> bool | None:
    """None when no store is at ``url``, else whether its stage completed."""
    if not exists(url):
        return None
    return bool(zarr.open_group(_location(url), mode="r").attrs.get("complete", False))


def open_store(url: str | os.PathLike, mode: Literal["r", "r+"] = "r") -> zarr.Group:
    """Open an existing store (``r`` or ``r+``); a missing or unreadable store is a StageError."""
    loc = _location(url)
    try:
        return zarr.open_group(loc, mode=mode)
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, KeyError, ValueError) as e:
        raise StageError(f"{url}: not a readable zarr store ({type(e).__name__})") from None


def create_store(url: str | os.PathLike, stage: str, config: dict, upstream: dict[str, dict],
                 **attrs: Any) -> zarr.Group:
    """Create (replacing anything there) a store stamped with its provenance and ``complete = False``."""
    loc = _location(url)
    if not is_url(loc):
        Path(loc).mkdir(parents=True, exist_ok=True)
    group = zarr.open_group(loc, mode="w")
    group.attrs.update({"stage": stage, "package_version": __version__, "config": config,
                        "upstream": upstream, "complete": False, **attrs})
    return group


def finalize(group: zarr.Group, identity: dict) -> str:
    """Compute the store's fingerprint from its provenance + ``identity`` and mark it complete (last write)."""
    attrs = dict(group.attrs)
    fp = fingerprint({"stage": attrs["stage"], "config": attrs["config"], "upstream": attrs["upstream"],
                      "identity": identity})
    group.attrs.update({"fingerprint": fp, "identity": identity})
    group.attrs["complete"] = True
    return fp


def provenance(group: zarr.Group) -> dict:
    """The record a downstream stage keeps of this store: stage, fingerprint, version."""
    a = group.attrs
    return {"stage": a.get("stage"), "fingerprint": a.get("fingerprint"), "package_version": a.get("package_version")}


def upstream_fingerprint(group: zarr.Group, name: str) -> str | None:
    """The fingerprint of the upstream ``name`` (ingest, features, encoder, ...) a store was built from."""
    upstream = cast(dict[str, dict[str, Any]], group.attrs.get("upstream", {}))  # name -> provenance record
    return upstream.get(name, {}).get("fingerprint")


def require_upstream(group: zarr.Group, url: str, name: str, want: str | None, *, source: str, fix: str) -> None:
    """Refuse a store built from another ``name`` than ``source`` (whose fingerprint is ``want``); ``fix`` says
    what to run."""
    got = upstream_fingerprint(group, name)
    if got != want:
        raise StageError(f"{url}: was built from another {name}: {name} fingerprint {got}, but {source} has {want}; "
                         f"{fix}")


def require_same_start(out: str, same: dict[str, tuple[object, object]], rerun: str) -> None:
    """Refuse to resume or join ``out`` when it was started otherwise: ``same`` maps what must agree to
    ``(the store's, this run's)``; the first difference is named."""
    for key, (have, want) in same.items():
        if have != want:
            raise StageError(f"{out}: cannot resume or join: it was started with another {key} (its {key} differs from "
                             f"this run's: {have!r}, this run: {want!r}); rerun `{rerun}` (shards: remove the store "
                             f"first)")


def require_complete(url: str | os.PathLike, stage: str, rerun: str) -> zarr.Group:
    """Open an upstream store, insisting it exists, was written by ``stage`` and completed; else say ``rerun``."""
    st = state(url)
    if st is None:
        raise StageError(f"{url}: no {stage} store here; run `{rerun}` first")
    group = open_store(url)
    if group.attrs.get("stage") != stage:
        raise StageError(f"{url}: is a '{group.attrs.get('stage')}' store, expected '{stage}'; run `{rerun}`")
    if not st:
        raise StageError(f"{url}: {stage} store is incomplete (interrupted run); run `{rerun} --resume`")
    return group


# ----------------------------------------------------------------------------- several writers
def open_output(url: str, mode: str, create: Callable[[str], zarr.Group],
                reopen: Callable[[], zarr.Group], shard: int = 0) -> zarr.Group:
    """The output store of a (possibly sharded) data stage, opened for writing.

    ``mode``: ``"new"`` / ``"overwrite"`` -> ``create(url)``; ``"resume"`` -> ``reopen()``; under torchrun rank 0
    does one of these while the other ranks (``"join"``) wait for it, then ``reopen()``. ``"shard"`` (one of
    several independent ``--shard i/n`` jobs, this is shard ``shard``): on a local path the first shard to get
    there creates the store and the others open it; at a URL shard 0 creates it and the others wait for it.
    """
    if mode == "join":
        _barrier()
        return reopen()
    if mode == "shard":
        if not exists(url):
            _create_once(url, create, shard)
        return reopen()
    group = reopen() if mode == "resume" else create(url)
    _barrier()
    return group


def _barrier() -> None:
    """Wait for the other torchrun ranks (torch is imported only here, so reading stores stays light)."""

    barrier()


def _create_once(url: str, create: Callable[[str], zarr.Group], shard: int, wait_s: float = 600.0) -> None:
    """Create the store at ``url`` unless another process does first.

    Local paths: built aside, then renamed into place (atomic). URLs (object stores have no atomic rename, and
    creating deletes what is there): shard 0 creates, the others wait up to ``wait_s`` for it.
    """
    loc = _location(url)
    if is_url(loc):
        if shard == 0:
            create(url)
            return
        deadline = time.monotonic() + wait_s
        while not exists(url):
            if time.monotonic() > deadline:
                raise StageError(f"{url}: shard 0 has not created the store in {wait_s:.0f} s; start shard 0 "
                                 f"(it creates stores at URLs), then rerun this shard")
            time.sleep(1.0)
        return
    tmp = f"{loc.rstrip('/')}.creating-{os.getpid()}"
    create(tmp)
    try:
        os.rename(tmp, loc)
    except OSError:  # another shard created it meanwhile
        remove_path(tmp)


def close_output(url: str, mode: str, finalize: Callable[[], str], shard: tuple[int, int],
                 say: Callable[[str], None]) -> bool:
    """After this process's rows of shard ``(i, n)``: mark the store complete when every row is done (one
    process: always, which fails when rows are missing), else ``say`` how many rows other shards still owe.
    Returns whether it is complete. Under torchrun, rank 0 does it once every rank is done."""
    _barrier()
    if mode == "join":
        return False
    left = int((~rows_done(open_store(url))).sum()) if shard[1] > 1 else 0
    if left:
        say(f"shard {shard[0]}/{shard[1]} written; {left} rows are left to other shards (the last one marks the "
            f"store complete)")
        return False
    finalize()
    return True


# ----------------------------------------------------------------------------- arrays
def array_at(group: zarr.Group, path: str) -> zarr.Array:
    """The array at ``path`` in ``group`` (zarr's ``group[path]`` is an array or a group; a group is a StageError)."""
    node = group[path]
    if not isinstance(node, zarr.Array):
        raise StageError(f"{path}: a zarr group where an array is expected")
    return node


def group_at(group: zarr.Group, path: str) -> zarr.Group:
    """The group at ``path`` in ``group`` (an array there is a StageError)."""
    node = group[path]
    if not isinstance(node, zarr.Group):
        raise StageError(f"{path}: a zarr array where a group is expected")
    return node


def _chunks(shape: tuple[int, ...], rows: int) -> tuple[int, ...]:
    return (max(1, min(rows, shape[0])) if shape else 1,) + tuple(max(1, s) for s in shape[1:])


def put(group: zarr.Group, name: str, data: np.ndarray, chunk_rows: int = 1) -> zarr.Array:
    """Write a whole array, ``chunk_rows`` rows per chunk along the first axis (strings as variable-length)."""
    data = np.asarray(data)
    if data.dtype.kind in "US":
        data = data.astype(STRING)
    arr = empty(group, name, data.shape, data.dtype, chunk_rows)
    if data.size:
        arr[...] = data
    return arr


def empty(group: zarr.Group, name: str, shape: tuple[int, ...], dtype: npt.DTypeLike, chunk_rows: int = 1,
          fill_value: object = None, *, compressors: CompressorsLike = _COMPRESSOR) -> zarr.Array:
    """Create an array to be filled row by row (one chunk per ``chunk_rows`` rows), compressed by ``compressors``
    (zstd level 3 unless told; ``None``: stored raw)."""
    shape = tuple(int(s) for s in shape)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=UserWarning)
        return group.create_array(name, shape=shape, dtype=dtype, chunks=_chunks(shape, chunk_rows),
                                  compressors=compressors, fill_value=fill_value, overwrite=True)


def put_ragged(group: zarr.Group, name: str, pieces: list[np.ndarray], trailing: tuple[int, ...] = (),
               dtype: npt.DTypeLike = np.float32) -> None:
    """Write per-row arrays of varying length as ``name/values`` ``[sum(len), *trailing]`` + ``name/offsets``."""
    lengths = np.array([len(p) for p in pieces], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    values = (np.concatenate([np.asarray(p).reshape((-1,) + trailing) for p in pieces])
              if len(pieces) and offsets[-1] else np.zeros((0,) + trailing))
    sub = group.require_group(name)
    put(sub, "offsets", offsets, chunk_rows=max(1, len(offsets)))
    put(sub, "values", np.asarray(values).astype(dtype), chunk_rows=_RAGGED_CHUNK)


def ragged_offsets(group: zarr.Group, name: str) -> np.ndarray:
    """Offsets ``[rows + 1]`` of a ragged array."""
    return np.asarray(array_at(group, f"{name}/offsets")[:])


def read_ragged(group: zarr.Group, name: str, row: int, offsets: np.ndarray | None = None) -> np.ndarray:
    """Values of one row of a ragged array ``[len, *trailing]``."""
    off = ragged_offsets(group, name) if offsets is None else offsets
    return np.asarray(array_at(group, f"{name}/values")[int(off[row]):int(off[row + 1])])


class RaggedAppender:
    """A ragged array written row by row in ``stores.put_ragged``'s layout (``name/values`` +
    ``name/offsets [rows + 1]``) without holding all values: they are appended in whole chunks."""

    def __init__(self, group: zarr.Group, name: str, rows: int, trailing: tuple[int, ...], dtype: npt.DTypeLike,
                 chunk: int = _RAGGED_CHUNK) -> None:
        self.group = group.require_group(name)
        self.values = empty(self.group, "values", (chunk,) + trailing, dtype, chunk_rows=chunk)
        self.values.resize((0,) + trailing)
        self.lengths = np.zeros(rows, dtype=np.int64)
        self.chunk, self.trailing, self.dtype = chunk, trailing, dtype
        self.row, self.buffered = 0, 0
        self.pending: list[np.ndarray] = []  # rows' values not yet appended, each [len, *trailing]

    def add(self, piece: np.ndarray) -> None:
        """Append the next row's values ``[len, *trailing]``."""
        self.lengths[self.row] = len(piece)
        self.row += 1
        self.pending.append(piece)
        self.buffered += len(piece)
        if self.buffered >= self.chunk:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        block = np.concatenate(self.pending).astype(self.dtype) if self.pending else \
            np.zeros((0,) + self.trailing, self.dtype)
        cut = len(block) if final else len(block) // self.chunk * self.chunk
        if cut:
            self.values.append(block[:cut])
        self.pending, self.buffered = [block[cut:]], len(block) - cut

    def close(self) -> int:
        """Write what is buffered and the offsets; returns the number of values."""
        if self.row != len(self.lengths):
            raise ValueError(f"RaggedAppender: {self.row} rows added, {len(self.lengths)} expected")
        self._flush(final=True)
        offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        put(self.group, "offsets", offsets, chunk_rows=len(offsets))
        return int(offsets[-1])


# ----------------------------------------------------------------------------- resumable rows
def rows_done(group: zarr.Group) -> np.ndarray:
    """Per-row completion flags ``[rows]`` of a resumable stage (all False when absent)."""
    if "done" not in group:
        return np.zeros(0, dtype=bool)
    return np.asarray(array_at(group, "done")[:])


def mark_done(group: zarr.Group, rows: Iterable[int]) -> None:
    """Flag rows complete; call only after the rows' data chunks are written."""
    idx = np.fromiter(rows, dtype=np.int64)
    if len(idx):
        array_at(group, "done").set_coordinate_selection((idx,), np.ones(len(idx), dtype=bool))


def stored_bytes(group: zarr.Group) -> int:
    """Compressed bytes of every array in the store."""
    total = 0
    for _, arr in group.arrays():
        total += int(arr.nbytes_stored())
    for _, sub in group.groups():
        total += stored_bytes(sub)
    return total
