"""The 13 official nuScenes tables, loaded once, validated and turned into indexed numpy records.

:func:`load_dataset` reads ``DATAROOT/VERSION/*.json`` (all 13 tables must be there and be JSON lists of records
with unique ``token``\\ s) and the split lists; :func:`key_frames` and :func:`annotations` return the records
the ingest stage needs as arrays, in store order (scenes in ``scene.json`` order, samples along each scene's
chain, i.e. by timestamp); :func:`check_files` checks every referenced image and point-cloud file.

Every problem is a :class:`StageError` whose one line names the file, the record (its token) and the field,
and says what to do. What is checked:

- tables: missing table, malformed JSON, not a list of records, missing or duplicate ``token``, missing fields;
- references: every token-valued field the ingest follows (``sample.scene_token``, ``sample_data.sample_token``
  / ``ego_pose_token`` / ``calibrated_sensor_token`` / ``prev``, ``calibrated_sensor.sensor_token``,
  ``scene.first_sample_token`` / ``last_sample_token`` / ``log_token``, ``sample_annotation.sample_token`` /
  ``instance_token`` / ``attribute_tokens`` / ``visibility_token`` / ``prev`` / ``next``,
  ``instance.category_token``) must name an existing record;
- scenes: each scene's samples must chain from ``first_sample_token`` to ``last_sample_token`` through ``next``
  with matching ``prev`` links, increasing timestamps and ``nbr_samples`` records, and every sample must be on
  its scene's chain; every sample needs exactly one key-frame ``sample_data`` per camera and LIDAR_TOP;
- numbers (of every record the ingest uses): translations, sizes and intrinsics are finite numbers of the
  right shape (sizes positive); rotations are ``[w, x, y, z]`` quaternions of 4 numbers with
  ``|norm - 1| <= 1e-3`` (a 3x3 matrix given where a quaternion belongs is recognised and named);
  timestamps, ``nbr_samples`` and point counts are integers (a float timestamp is an error);
- files: ``filename`` must be a relative path that stays inside DATAROOT (no absolute paths, no ``..``;
  checked lexically, so symlinked ``samples/`` folders are fine); every referenced image must exist, start
  with the JPEG SOI and end with the EOI marker and have the table's ``height`` x ``width`` (read from its
  frame header, no decoding); every key-frame ``.pcd.bin`` must exist and hold a whole number of
  5-float32 points;
- annotations of detection classes may carry at most one attribute (as the devkit's ``load_gt``).

Splits: ``splits.json`` or the official lists (:mod:`pipelines.data.splits`, which says how).
"""
from __future__ import annotations

import hashlib
import json
import os
import posixpath
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from pipelines.core.contract import StageError
from pipelines.core.geometry import make_transform
from pipelines.core.vocabulary import ATTRIBUTE_NAMES, BICYCLE_RACK, CAMERAS, CATEGORY_TO_DETECTION, LIDAR, VISIBILITY
from pipelines.data.splits import (
    parse_splits,
    scene_splits,
    version_splits,
)

TABLE_NAMES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
    "scene", "sample", "sample_data", "sample_annotation", "map",
)
SENSORS: tuple[str, ...] = CAMERAS + (LIDAR,)  # key-frame channels: the six cameras, then LIDAR_TOP
QUATERNION_TOL = 1e-3
POINT_BYTES = 5 * 4  # .pcd.bin: x, y, z, intensity, ring index as float32
_TIMESTAMP_FIX = "timestamps are integer microseconds; write them without a fraction or exponent"
_REF_FIX = "fix the reference or restore the missing record"


# ----------------------------------------------------------------------------- one table
@dataclass
class Table:
    """One table: its records in file order and ``token -> row``."""

    name: str
    path: Path
    records: list[dict]
    index: dict[str, int]

    def __len__(self) -> int:
        return len(self.records)

    def error(self, row: int, field: str, problem: str, fix: str) -> StageError:
        """The one-line error for ``field`` of record ``row``."""
        token = self.records[row].get("token", f"#{row}")
        return StageError(f"{self.path}: record {token!r} field '{field}': {problem}; {fix}")

    def column(self, field: str, rows: np.ndarray | None = None) -> list:
        """Values of ``field`` for all records (or ``rows``); a record without it is an error."""
        records = self.records if rows is None else [self.records[r] for r in rows]
        try:
            return [r[field] for r in records]
        except KeyError:
            i = next(i for i, r in enumerate(records) if field not in r)
            raise self.error(_row(i, rows), field, "the field is missing",
                             f"every {self.name} record needs '{field}'") from None

    def refs(self, field: str, target: Table, rows: np.ndarray | None = None,
             optional: bool = False) -> np.ndarray:
        """Row in ``target`` named by the token in ``field`` ``[n]`` int64 (-1 for '' when ``optional``)."""
        col = self.column(field, rows)
        out = _lookup(target.index, col, optional)
        if (out == -2).any():
            i = int(np.argmax(out == -2))
            tok = col[i]
            problem = (f"token {tok!r} is not in {target.path.name}" if isinstance(tok, str)
                       else f"expected a token string, got {type(tok).__name__} {tok!r}")
            raise self.error(_row(i, rows), field, problem, _REF_FIX)
        return out

    def ints(self, field: str, rows: np.ndarray | None = None, fix: str = "write an integer") -> np.ndarray:
        """Integer-valued ``field`` ``[n]`` int64; floats (even 3.0) and bools are errors."""
        col = self.column(field, rows)
        return self._typed(col, rows, field, lambda v: type(v) is int, "an integer", fix, np.int64)

    def flags(self, field: str, rows: np.ndarray | None = None) -> np.ndarray:
        """Boolean ``field`` ``[n]``."""
        col = self.column(field, rows)
        return self._typed(col, rows, field, lambda v: type(v) is bool, "true or false", "write true or false",
                           bool)

    def strings(self, field: str, rows: np.ndarray | None = None) -> list[str]:
        """String-valued ``field`` ``[n]``."""
        col = self.column(field, rows)
        self._typed(col, rows, field, lambda v: type(v) is str, "a string", "write a string", object)
        return col

    def _typed(self, col: list, rows: np.ndarray | None, field: str, ok: Callable[[object], bool], what: str,
               fix: str, dtype: object) -> np.ndarray:
        bad = next((i for i, v in enumerate(col) if not ok(v)), None)
        if bad is not None:
            v = col[bad]
            raise self.error(_row(bad, rows), field, f"{v!r} is {type(v).__name__}, expected {what}", fix)
        return np.array(col, dtype=dtype).reshape(len(col))

    def floats(self, field: str, shape: tuple[int, ...], rows: np.ndarray | None = None,
               positive: bool = False) -> np.ndarray:
        """Finite numeric ``field`` of the given shape per record -> ``[n, *shape]`` float64."""
        col = self.column(field, rows)
        arr = _numeric(col, shape)
        if arr is not None and (not positive or (arr > 0).all()):
            return arr
        for i, v in enumerate(col):
            problem = _vector_problem(v, shape, positive)
            if problem:
                raise self.error(_row(i, rows), field, problem, _vector_fix(shape))
        raise AssertionError("unreachable: a bad column has a bad record")

    def quaternions(self, field: str, rows: np.ndarray | None = None) -> np.ndarray:
        """``[w, x, y, z]`` quaternions of ``field`` ``[n, 4]``, each within 1e-3 of unit norm."""
        q = self.floats(field, (4,), rows)
        off = np.abs(np.linalg.norm(q, axis=-1) - 1.0) > QUATERNION_TOL
        if off.any():
            i = int(np.argmax(off))
            raise self.error(_row(i, rows), field,
                             f"quaternion {q[i].tolist()} has norm {np.linalg.norm(q[i]):.6f}, not 1 (+-1e-3)",
                             "write unit [w, x, y, z] quaternions")
        return q


def _row(i: int, rows: np.ndarray | None) -> int:
    return i if rows is None else int(rows[i])


def _lookup(index: dict[str, int], tokens: list, optional: bool) -> np.ndarray:
    """Rows of ``tokens`` in ``index`` ``[n]``: -1 for '' (when optional), -2 for unknown or non-strings."""
    def one(t: object) -> int:
        if not isinstance(t, str):
            return -2
        return -1 if optional and t == "" else index.get(t, -2)
    return np.fromiter(map(one, tokens), dtype=np.int64, count=len(tokens))


def _numeric(col: list, shape: tuple[int, ...]) -> np.ndarray | None:
    """``col`` as a finite float64 array ``[n, *shape]``, or None when any record is malformed."""
    if not col:
        return np.zeros((0,) + shape)
    try:
        arr = np.array(col)
    except (ValueError, TypeError):
        return None
    if arr.shape != (len(col),) + shape or arr.dtype.kind not in "iuf" or not np.isfinite(arr).all():
        return None
    return arr.astype(np.float64)


def _vector_problem(v: object, shape: tuple[int, ...], positive: bool) -> str | None:
    """Why one record's value is not a finite numeric array of ``shape`` (None when it is)."""
    want = f"a list of {shape[0]} numbers" if len(shape) == 1 else f"a {'x'.join(map(str, shape))} nested list"
    try:
        arr = np.array(v)
    except (ValueError, TypeError):
        return f"{v!r} is not {want}"
    if shape == (4,) and arr.shape == (3, 3):
        return f"{v!r} is a 3x3 matrix (nested lists) where a [w, x, y, z] quaternion belongs"
    if arr.shape != shape or arr.dtype.kind not in "iuf":
        return f"{v!r} is not {want}"
    if not np.isfinite(arr).all():
        return f"{v!r} contains NaN or infinity"
    if positive and not (arr > 0).all():
        return f"{v!r} must be positive"
    return None


def _vector_fix(shape: tuple[int, ...]) -> str:
    if shape == (4,):
        return "write the rotation as a unit [w, x, y, z] quaternion of 4 finite numbers"
    return f"write {'x'.join(map(str, shape))} finite numbers"


# ----------------------------------------------------------------------------- the dataset
@dataclass
class Dataset:
    """All 13 tables of one version, their combined hash and the split lists."""

    root: Path                          # absolute DATAROOT
    version: str
    tables: dict[str, Table]
    sha256: str                         # over the 13 tables (and splits.json when used)
    splits: dict[str, tuple[str, ...]]  # split name -> scene names
    splits_source: str                  # path of splits.json, "official v1.0-trainval lists", "all scenes (...)"

    def __getitem__(self, name: str) -> Table:
        return self.tables[name]


def load_dataset(dataroot: str | os.PathLike, version: str) -> Dataset:
    """Read and index the 13 tables of ``DATAROOT/VERSION`` and the split lists (see module docstring)."""
    root = Path(dataroot).absolute()
    folder = root / version
    if not folder.is_dir():
        found = sorted(p.name for p in root.glob("*") if (p / "scene.json").is_file()) if root.is_dir() else []
        raise StageError(f"{folder}: no table folder for version '{version}' under {root}; "
                         f"pass --table-version with one of: {', '.join(found) or '(none found)'}")
    digest = hashlib.sha256()
    tables = {name: _load_table(folder / f"{name}.json", name, digest) for name in TABLE_NAMES}
    scene_names = tables["scene"].strings("name")
    splits, source = _read_splits(root, version, scene_names, digest)
    return Dataset(root, version, tables, digest.hexdigest(), splits, source)


def _load_table(path: Path, name: str, digest: hashlib._Hash) -> Table:
    """One table file -> :class:`Table` (missing / malformed / duplicate tokens are errors)."""
    if not path.is_file():
        raise StageError(f"{path}: table '{name}' is missing; a nuScenes version folder needs all 13 tables "
                         f"({', '.join(TABLE_NAMES)}); restore it from the dataset archive")
    blob = path.read_bytes()
    digest.update(name.encode() + hashlib.sha256(blob).digest())
    records = _parse_json(path, blob)
    if not isinstance(records, list):
        raise StageError(f"{path}: expected a JSON list of records, got a {type(records).__name__}; "
                         f"restore the table from the dataset archive")
    for i, r in enumerate(records):
        if not isinstance(r, dict) or not isinstance(r.get("token"), str):
            raise StageError(f"{path}: record #{i} field 'token': every record must be an object with a "
                             f"string token; fix the record")
    index = {r["token"]: i for i, r in enumerate(records)}
    if len(index) != len(records):
        seen: set[str] = set()
        dup = next(r["token"] for r in records if r["token"] in seen or seen.add(r["token"]))
        raise StageError(f"{path}: record {dup!r} field 'token': the token is used by more than one record; "
                         f"make tokens unique")
    return Table(name, path, records, index)


def _parse_json(path: Path, blob: bytes) -> object:
    try:
        return json.loads(blob)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        where = f" at line {e.lineno} column {e.colno}" if isinstance(e, json.JSONDecodeError) else ""
        raise StageError(f"{path}: malformed JSON{where} ({e.__class__.__name__}: "
                         f"{getattr(e, 'msg', e)}); fix or re-extract the file") from None


def _read_splits(root: Path, version: str, scene_names: list[str],
                 digest: hashlib._Hash) -> tuple[dict[str, tuple[str, ...]], str]:
    """Split name -> scene names present in the dataset, and the lists' source."""
    present = set(scene_names)
    for path in (root / version / "splits.json", root / "splits.json"):
        if path.is_file():
            blob = path.read_bytes()
            digest.update(b"splits" + hashlib.sha256(blob).digest())
            return parse_splits(path, _parse_json(path, blob), present), str(path)
    return version_splits(version, scene_names)


def select_scenes(ds: Dataset, split: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Scene rows to ingest (``scene.json`` order) and each one's split index ``[n]`` (-1: in no split):
    :func:`pipelines.data.splits.scene_splits` of the dataset's scenes."""
    return scene_splits(ds["scene"].strings("name"), ds.splits, split, source=ds.splits_source,
                        where=ds["scene"].path)


# ----------------------------------------------------------------------------- scenes and key frames
def scene_chains(ds: Dataset) -> list[np.ndarray]:
    """Sample rows of every scene in chain order ``[nbr_samples]`` each, validated (see module docstring)."""
    scene, sample = ds["scene"], ds["sample"]
    scene.refs("log_token", ds["log"])
    first, last = scene.refs("first_sample_token", sample), scene.refs("last_sample_token", sample)
    count = scene.ints("nbr_samples")
    owner = sample.refs("scene_token", scene)
    prev, nxt = sample.refs("prev", sample, optional=True), sample.refs("next", sample, optional=True)
    stamp = sample.ints("timestamp", fix=_TIMESTAMP_FIX)
    seen = np.zeros(len(sample), bool)
    chains = [_walk(scene, sample, s, first[s], owner=owner, prev=prev, nxt=nxt, stamp=stamp, seen=seen)
              for s in range(len(scene))]
    for s, rows in enumerate(chains):
        if rows[-1] != last[s]:
            raise scene.error(s, "last_sample_token", f"the chain from first_sample_token ends at sample "
                              f"{sample.records[rows[-1]]['token']!r}", "fix last_sample_token or the next links")
        if len(rows) != count[s]:
            raise scene.error(s, "nbr_samples", f"says {count[s]} but the chain has {len(rows)} samples",
                              "fix nbr_samples or the sample chain")
    if not seen.all():
        raise sample.error(int(np.argmax(~seen)), "scene_token", "this sample is not on its scene's chain from "
                           "first_sample_token through next", "fix the prev/next links")
    return chains


def _walk(scene: Table, sample: Table, s: int, start: int, *, owner: np.ndarray, prev: np.ndarray,
          nxt: np.ndarray, stamp: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Follow one scene's ``next`` links from ``start`` checking owner, ``prev`` and timestamps."""
    rows, r, before = [], start, -1
    while r >= 0:
        if seen[r] and rows:
            raise sample.error(before, "next", "links back to a sample already on a chain (a loop, or two "
                               "scenes sharing samples)", "fix the prev/next links")
        if seen[r]:
            raise scene.error(s, "first_sample_token", "names a sample on another scene's chain",
                              "fix first_sample_token")
        if owner[r] != s:
            raise sample.error(r, "scene_token", f"the sample is on the chain of scene "
                               f"{scene.records[s]['token']!r} but names another scene", "fix scene_token")
        if not rows and prev[r] >= 0:
            raise scene.error(s, "first_sample_token", f"names sample {sample.records[r]['token']!r}, which has a "
                              "prev link (it is not the first of its chain)", "fix first_sample_token or the links")
        if prev[r] != before:
            raise sample.error(r, "prev", "does not name the sample before it on its scene's chain",
                               "make prev and next links agree")
        if before >= 0 and stamp[r] <= stamp[before]:
            raise sample.error(r, "timestamp", f"{stamp[r]} is not after the previous sample's {stamp[before]}",
                               "fix the timestamps or the sample order")
        seen[r] = True
        rows.append(r)
        before, r = r, nxt[r]
    return np.array(rows, dtype=np.int64)


@dataclass
class Frames:
    """Key-frame samples in store order (N rows) with their 7 sensors (``SENSORS``: cameras, then LIDAR_TOP).

    Sweeps (S per camera, most recent first) are the camera's non-key-frame ``sample_data`` records before the
    key frame along its ``prev`` chain, back to the previous key frame; missing ones have row -1, filename '',
    timestamp -1 and NaN poses.
    """

    sample_row: np.ndarray       # N int64, row in sample.json
    token: np.ndarray            # N str
    scene: np.ndarray            # N int64, row in scene.json
    scene_name: np.ndarray       # N str
    frame: np.ndarray            # N int64, index along the scene's chain
    timestamp: np.ndarray        # N int64 (us)
    split: np.ndarray            # N int64, index into Dataset.splits (-1: in none)
    sd_row: np.ndarray           # N x 7 int64, row in sample_data.json
    filename: np.ndarray         # N x 7 str, relative to DATAROOT
    sensor_timestamp: np.ndarray  # N x 7 int64 (us)
    ego2global: np.ndarray       # N x 7 x 4 x 4, each sensor's own ego pose
    sensor2ego: np.ndarray       # N x 7 x 4 x 4
    intrinsic: np.ndarray        # N x 6 x 3 x 3
    hw: np.ndarray               # N x 6 x 2 (height, width) from the table
    sweep_row: np.ndarray        # N x 6 x S int64
    sweep_filename: np.ndarray   # N x 6 x S str
    sweep_timestamp: np.ndarray  # N x 6 x S int64
    sweep_ego2global: np.ndarray  # N x 6 x S x 4 x 4
    sweep_sensor2ego: np.ndarray  # N x 6 x S x 4 x 4

    def __len__(self) -> int:
        return len(self.sample_row)


def key_frames(ds: Dataset, scene_rows: np.ndarray, scene_split: np.ndarray, cam_sweeps: int) -> Frames:
    """Validated key frames of ``scene_rows`` (store order) with poses, calibration, files and sweeps."""
    rows, scene, split, frame = _store_order(scene_chains(ds), scene_rows, scene_split)
    sample, sd = ds["sample"], ds["sample_data"]
    channel, is_key, prev, cs_rows, ep_rows = _sample_data_links(ds)
    sd_rows = _key_frame_rows(ds, channel, is_key)[rows]                          # N x 7
    cams = sd_rows[:, :len(CAMERAS)]                                              # N x 6
    sweeps = _sweep_rows(cams, prev, is_key, cam_sweeps)                          # N x 6 x S
    ego, sens, stamp, files = _sensor_records(ds, sd_rows, cs_rows, ep_rows)
    s_ego, s_sens, s_stamp, s_files = _sensor_records(ds, sweeps, cs_rows, ep_rows)
    intrinsic = _intrinsics(ds["calibrated_sensor"], cs_rows[cams.reshape(-1)]).reshape(cams.shape + (3, 3))
    hw = np.stack([sd.ints("height", cams.reshape(-1)), sd.ints("width", cams.reshape(-1))], -1)
    names = np.array(ds["scene"].strings("name"), dtype=object)
    return Frames(rows, np.array(sample.strings("token", rows), dtype=str).reshape(len(rows)), scene,
                  names[scene].astype(str), frame, sample.ints("timestamp", rows, _TIMESTAMP_FIX), split, sd_rows,
                  files, stamp, ego, sens, intrinsic, hw.reshape(cams.shape + (2,)), sweeps, s_files, s_stamp,
                  s_ego, s_sens)


def _store_order(chains: list[np.ndarray], scene_rows: np.ndarray,
                 scene_split: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sample rows of the chosen scenes in store order and their scene row, split and frame index ``[N]`` each."""
    def cat(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, dtype=np.int64)
    lengths = [len(chains[s]) for s in scene_rows]
    return (cat([chains[s] for s in scene_rows]), cat([np.full(n, s) for n, s in zip(lengths, scene_rows)]),
            cat([np.full(n, k) for n, k in zip(lengths, scene_split)]), cat([np.arange(n) for n in lengths]))


def _intrinsics(cs: Table, rows: np.ndarray) -> np.ndarray:
    """``[n, 3, 3]`` pinhole intrinsics of calibrated_sensor ``rows`` (last row must be 0, 0, 1)."""
    k = cs.floats("camera_intrinsic", (3, 3), rows)
    bad = ~np.all(k[:, 2] == (0.0, 0.0, 1.0), axis=-1)
    if bad.any():
        i = int(np.argmax(bad))
        raise cs.error(int(rows[i]), "camera_intrinsic", f"last row {k[i, 2].tolist()} is not [0, 0, 1]",
                       "write a 3x3 pinhole intrinsic matrix in pixels")
    return k


def _sample_data_links(ds: Dataset) -> tuple[np.ndarray, ...]:
    """Per ``sample_data`` record: channel index in SENSORS (-1: other), key-frame flag, prev row,
    calibrated_sensor row, ego_pose row (all ``[n]``); checks the references of every record."""
    sd, cs, sensor = ds["sample_data"], ds["calibrated_sensor"], ds["sensor"]
    chan_of_sensor = np.array([SENSORS.index(c) if c in SENSORS else -1 for c in sensor.strings("channel")],
                              dtype=np.int64)
    cs_rows = sd.refs("calibrated_sensor_token", cs)
    channel = chan_of_sensor[cs.refs("sensor_token", sensor)][cs_rows]
    ep_rows = sd.refs("ego_pose_token", ds["ego_pose"])
    prev = sd.refs("prev", sd, optional=True)
    return channel, sd.flags("is_key_frame"), prev, cs_rows, ep_rows


def _key_frame_rows(ds: Dataset, channel: np.ndarray, is_key: np.ndarray) -> np.ndarray:
    """``[samples, 7]`` sample_data row of each sample's key frame per SENSORS channel (exactly one each)."""
    sd, sample = ds["sample_data"], ds["sample"]
    owner = sd.refs("sample_token", sample)
    out = np.full((len(sample), len(SENSORS)), -1, dtype=np.int64)
    keys = np.flatnonzero(is_key & (channel >= 0))
    flat = owner[keys] * len(SENSORS) + channel[keys]
    _, first, counts = np.unique(flat, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = keys[np.flatnonzero(flat == flat[first[np.argmax(counts > 1)]])[1]]
        raise sd.error(int(dup), "is_key_frame", f"a second key frame of {SENSORS[channel[dup]]} for sample "
                       f"{sample.records[owner[dup]]['token']!r}", "keep one key frame per sample and channel")
    out.reshape(-1)[flat] = keys
    if (out < 0).any():
        s, c = np.argwhere(out < 0)[0]
        raise sample.error(int(s), "token", f"no key-frame sample_data of {SENSORS[c]} names this sample",
                           "every sample needs key frames of the six cameras and LIDAR_TOP")
    return out


def _sweep_rows(cam_rows: np.ndarray, prev: np.ndarray, is_key: np.ndarray, count: int) -> np.ndarray:
    """``[N, 6, count]`` rows of the non-key-frame records before each key frame (-1 when none)."""
    out = np.full(cam_rows.shape + (count,), -1, dtype=np.int64)
    cur = cam_rows.copy()
    for k in range(count):
        cur = np.where(cur >= 0, prev[np.maximum(cur, 0)], -1)
        cur = np.where((cur >= 0) & ~is_key[np.maximum(cur, 0)], cur, -1)
        out[..., k] = cur
    return out


def _sensor_records(ds: Dataset, sd_rows: np.ndarray, cs_rows: np.ndarray,
                    ep_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For sample_data rows ``[...]`` (-1: none): ego2global and sensor2ego ``[..., 4, 4]`` (NaN for none),
    timestamp ``[...]`` (-1) and filename ``[...]`` ('')."""
    sd, cs, ep = ds["sample_data"], ds["calibrated_sensor"], ds["ego_pose"]
    flat = sd_rows.reshape(-1)
    used = flat[flat >= 0]
    ego = np.full((len(flat), 4, 4), np.nan)
    sens = np.full((len(flat), 4, 4), np.nan)
    stamp = np.full(len(flat), -1, dtype=np.int64)
    files = np.full(len(flat), "", dtype=object)
    ego[flat >= 0] = _poses(ep, ep_rows[used])
    sens[flat >= 0] = _poses(cs, cs_rows[used])
    stamp[flat >= 0] = sd.ints("timestamp", used, _TIMESTAMP_FIX)
    files[flat >= 0] = [_safe_relpath(sd, int(r), f) for r, f in zip(used, sd.strings("filename", used))]
    shape = sd_rows.shape
    return (ego.reshape(shape + (4, 4)), sens.reshape(shape + (4, 4)), stamp.reshape(shape),
            files.astype(str).reshape(shape))


def _poses(table: Table, rows: np.ndarray) -> np.ndarray:
    """``[n, 4, 4]`` transforms from the translation and rotation of ``rows`` (validated once per record)."""
    uniq, inverse = np.unique(rows, return_inverse=True)
    if table.name == "ego_pose":
        table.ints("timestamp", uniq, _TIMESTAMP_FIX)
    m = make_transform(table.floats("translation", (3,), uniq), table.quaternions("rotation", uniq))
    return m[inverse.reshape(-1)]


def _safe_relpath(table: Table, row: int, name: str) -> str:
    """``name`` normalised, refused when absolute or leaving DATAROOT (lexically: symlinks are allowed)."""
    norm = posixpath.normpath(name.replace("\\", "/"))
    if not name or name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":") or \
            norm == ".." or norm.startswith("../") or norm == ".":
        raise table.error(row, "filename", f"{name!r} resolves outside DATAROOT",
                          "filenames must be relative paths inside DATAROOT, e.g. samples/CAM_FRONT/x.jpg")
    return norm


# ----------------------------------------------------------------------------- annotations
@dataclass
class Annotations:
    """Annotations of the ingested samples, grouped by store row (table order within a row), global frame."""

    row: np.ndarray          # A int64, store row of the sample
    token: np.ndarray        # A str
    category: np.ndarray     # A str (general category name)
    translation: np.ndarray  # A x 3
    size: np.ndarray         # A x 3 (w, l, h)
    rotation: np.ndarray     # A x 4 (w, x, y, z)
    velocity: np.ndarray     # A x 3, NuScenes.box_velocity (NaN where it gives NaN)
    attribute: np.ndarray    # A int8, ATTRIBUTE_NAMES index (-1: none)
    visibility: np.ndarray   # A int8, level 1..4 (v0-40 ... v80-100), 0: none
    num_pts: np.ndarray      # A int32, num_lidar_pts + num_radar_pts
    instance: np.ndarray     # A int32, row in instance.json

    def select(self, mask: np.ndarray) -> Annotations:
        """The annotations where ``mask`` ``[A]`` is true."""
        return Annotations(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


def annotations(ds: Dataset, frames: Frames) -> Annotations:
    """Validated annotations of ``frames`` (store order) with devkit-rule global velocities."""
    sa, sample = ds["sample_annotation"], ds["sample"]
    store_row = np.full(len(sample), -1, dtype=np.int64)
    store_row[frames.sample_row] = np.arange(len(frames))
    owner = sa.refs("sample_token", sample)
    instance = sa.refs("instance_token", ds["instance"])
    category = np.array(ds["category"].strings("name"), dtype=object)
    cat_rows = ds["instance"].refs("category_token", ds["category"])
    names = category[cat_rows[instance]]
    translation = sa.floats("translation", (3,))
    velocity = _velocities(sa, translation, sample.ints("timestamp", fix=_TIMESTAMP_FIX)[owner])
    num_pts = sa.ints("num_lidar_pts") + sa.ints("num_radar_pts")
    out = Annotations(store_row[owner], np.array(sa.strings("token"), dtype=str).reshape(-1),
                      names.astype(str), translation, sa.floats("size", (3,), positive=True),
                      sa.quaternions("rotation"), velocity, _attributes(ds, names), _visibility(ds),
                      num_pts.astype(np.int32), instance.astype(np.int32))
    kept = out.select(out.row >= 0)
    order = np.argsort(kept.row, kind="stable")
    return kept.select(order)


def _velocities(sa: Table, translation: np.ndarray, stamp: np.ndarray) -> np.ndarray:
    """``[A, 3]`` velocities by ``NuScenes.box_velocity`` (max_time_diff 1.5 s): centred difference of the
    neighbours when both exist (allowed over up to 3 s), else one-sided; NaN for lone annotations or gaps."""
    prev, nxt = sa.refs("prev", sa, optional=True), sa.refs("next", sa, optional=True)
    idx = np.arange(len(sa))
    first, last = np.where(prev >= 0, prev, idx), np.where(nxt >= 0, nxt, idx)
    dt = 1e-6 * stamp[last] - 1e-6 * stamp[first]  # same float arithmetic as the devkit
    limit = np.where((prev >= 0) & (nxt >= 0), 3.0, 1.5)
    valid = ((prev >= 0) | (nxt >= 0)) & ~(dt > limit)
    with np.errstate(divide="ignore", invalid="ignore"):
        vel = (translation[last] - translation[first]) / dt[:, None]
    vel[~valid] = np.nan
    return vel


def _attributes(ds: Dataset, category: np.ndarray) -> np.ndarray:
    """``[A]`` int8 ATTRIBUTE_NAMES index of each annotation's attribute (-1: none).

    More than one attribute on a detection-class annotation is an error (the devkit's load_gt raises too);
    other annotations keep their first.
    """
    sa, attr = ds["sample_annotation"], ds["attribute"]
    lists = sa.column("attribute_tokens")
    bad = next((i for i, v in enumerate(lists) if not isinstance(v, list)), None)
    if bad is not None:
        raise sa.error(bad, "attribute_tokens", f"{lists[bad]!r} is not a list of tokens", "write a list")
    counts = np.array([len(v) for v in lists], dtype=np.int64)
    heads = [v[0] for v in lists if v]
    head_rows = _lookup(attr.index, heads, optional=False)
    for i, v in enumerate(lists):
        if len(v) > 1:
            _check_refs(sa, i, "attribute_tokens", v, attr)
    if (head_rows == -2).any():
        i = int(np.flatnonzero(counts > 0)[np.argmax(head_rows == -2)])
        raise sa.error(i, "attribute_tokens", f"token {lists[i][0]!r} is not in {attr.path.name}", _REF_FIX)
    multi = (counts > 1) & np.isin(category, list(CATEGORY_TO_DETECTION))
    if multi.any():
        i = int(np.argmax(multi))
        raise sa.error(i, "attribute_tokens", f"{counts[i]} attributes on a {category[i]} annotation",
                       "give each annotation at most one attribute (the devkit's load_gt rejects more)")
    names = attr.strings("name")
    index_of = np.array([ATTRIBUTE_NAMES.index(n) if n in ATTRIBUTE_NAMES else -2 for n in names] + [-1],
                        dtype=np.int64)
    rows = np.full(len(lists), -1, dtype=np.int64)
    rows[counts > 0] = head_rows
    out = index_of[rows]
    bad_name = (out == -2) & np.isin(category, list(CATEGORY_TO_DETECTION))
    if bad_name.any():
        i = int(np.argmax(bad_name))
        raise attr.error(int(rows[i]), "name", f"{names[rows[i]]!r} is not a nuScenes attribute",
                         f"use one of: {', '.join(ATTRIBUTE_NAMES)}")
    return np.where(out == -2, -1, out).astype(np.int8)


def _check_refs(table: Table, row: int, field: str, tokens: Iterable[object], target: Table) -> None:
    for t in tokens:
        if not isinstance(t, str) or t not in target.index:
            raise table.error(row, field, f"token {t!r} is not in {target.path.name}", _REF_FIX)


def _visibility(ds: Dataset) -> np.ndarray:
    """``[A]`` int8 visibility level number 1..4 (0 when the token is '')."""
    sa, vis = ds["sample_annotation"], ds["visibility"]
    levels = list(VISIBILITY.values())
    level_names = vis.strings("level")
    bad = next((i for i, n in enumerate(level_names) if n not in levels), None)
    if bad is not None:
        raise vis.error(bad, "level", f"{level_names[bad]!r} is not a nuScenes visibility level",
                        f"use one of: {', '.join(levels)}")
    number = np.array([levels.index(n) + 1 for n in level_names] + [0], dtype=np.int8)
    return number[sa.refs("visibility_token", vis, optional=True)]


def is_rack(category: np.ndarray) -> np.ndarray:
    """``[A]`` bool: bicycle racks (kept apart for the eval's bike-rack filter)."""
    return category == BICYCLE_RACK


# ----------------------------------------------------------------------------- files
def check_files(ds: Dataset, frames: Frames, rows: Iterable[int]) -> Iterator[int]:
    """Check the image, sweep and point-cloud files of each store row in ``rows``; yields the rows as done."""
    for n in rows:
        for c in range(len(CAMERAS)):
            check_jpeg(ds, int(frames.sd_row[n, c]), frames.filename[n, c], tuple(frames.hw[n, c]))
            for k in np.flatnonzero(frames.sweep_row[n, c] >= 0):
                check_jpeg(ds, int(frames.sweep_row[n, c, k]), frames.sweep_filename[n, c, k], None)
        point_count(ds, int(frames.sd_row[n, -1]), frames.filename[n, -1])
        yield n


def _file_error(ds: Dataset, row: int, path: Path, problem: str, fix: str, field: str = "filename") -> StageError:
    token = ds["sample_data"].records[row]["token"]
    return StageError(f"{path}: {problem} (sample_data.json record {token!r} field '{field}'); {fix}")


def check_jpeg(ds: Dataset, row: int, filename: str, hw: tuple[int, int] | None) -> None:
    """The JPEG of sample_data ``row`` exists, has SOI/EOI markers and (when given) ``hw`` = (height, width)."""
    path = ds.root / filename
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(2)
            f.seek(max(size - 2, 0))
            tail = f.read(2)
            found = _jpeg_size(f) if head == b"\xff\xd8" and tail == b"\xff\xd9" else None
    except FileNotFoundError:
        raise _file_error(ds, row, path, "image file is missing", "restore the file or fix the filename") from None
    except OSError as e:
        raise _file_error(ds, row, path, f"image file is unreadable ({e.strerror})", "fix its permissions") from None
    if found is None:
        raise _file_error(ds, row, path, f"not a complete JPEG ({size} bytes; SOI/EOI markers or frame header "
                          "missing)", "re-extract or re-render the image")
    if hw is not None and found != hw:
        raise _file_error(ds, row, path, f"JPEG is {found[0]}x{found[1]} but the table's height x width is "
                          f"{hw[0]}x{hw[1]}", "fix the table's height/width or the image", "height/width")


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(f: BinaryIO) -> tuple[int, int] | None:
    """(height, width) from the first frame header of an open JPEG (None when none is found)."""
    f.seek(2)
    for _ in range(256):
        marker = f.read(2)
        if len(marker) < 2 or marker[0] != 0xFF:
            return None
        kind = marker[1]
        if kind in (0x01, 0xFF) or 0xD0 <= kind <= 0xD8:
            continue
        length = f.read(2)
        if len(length) < 2 or kind == 0xDA:
            return None
        if kind in _SOF:
            body = f.read(5)
            return (int.from_bytes(body[1:3], "big"), int.from_bytes(body[3:5], "big")) if len(body) == 5 else None
        f.seek(int.from_bytes(length, "big") - 2, 1)
    return None


def point_count(ds: Dataset, row: int, filename: str) -> int:
    """Points in the ``.pcd.bin`` of sample_data ``row`` (file exists, non-empty, whole 5-float32 points)."""
    path = ds.root / filename
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise _file_error(ds, row, path, "point-cloud file is missing",
                          "restore the file or fix the filename") from None
    if size == 0 or size % POINT_BYTES:
        raise _file_error(ds, row, path, f"corrupt point cloud: {size} bytes is not a positive multiple of "
                          f"{POINT_BYTES} (5 float32 per point)", "re-extract the file")
    return size // POINT_BYTES


def read_points(ds: Dataset, row: int, filename: str) -> np.ndarray:
    """``[P, 3]`` float32 x, y, z (LIDAR_TOP sensor frame) of a key-frame ``.pcd.bin``."""
    point_count(ds, row, filename)
    try:
        scan = np.fromfile(ds.root / filename, dtype=np.float32)
    except OSError as e:
        raise _file_error(ds, row, ds.root / filename, f"point-cloud file is unreadable ({e})",
                          "fix its permissions") from None
    return scan.reshape(-1, 5)[:, :3]
