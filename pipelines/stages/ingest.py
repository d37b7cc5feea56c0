"""``sfcli ingest``: a nuScenes-format dataroot -> ``ingest.zarr`` (frames, calibration, poses, GT, depth targets).

The tables are loaded and validated once (:mod:`pipelines.data.tables`, which documents every check and how
splits are found); every referenced file is checked before anything is written; the store is marked complete
as its last write, so an interrupted (or resumed, which simply redoes everything) run never looks finished.

Splits (:mod:`pipelines.data.tables`): a ``splits.json`` ({split: [scene names]}, the devkit's custom-split format)
in ``DATAROOT/VERSION/`` or ``DATAROOT/`` gives the split names (synth writes one); without it the devkit's official
lists, embedded in ``pipelines/data/nuscenes_splits.json``, give v1.0-trainval ``train`` / ``val``, v1.0-test
``test`` and v1.0-mini ``mini_train`` / ``mini_val``; any other version puts all scenes in one split "all".
``--split NAME`` keeps only that split's scenes; an unknown name lists the others.

Store layout (zarr v3; ``N`` samples, ``M`` boxes, ``R`` bicycle racks, ``S`` = ``[ingest] cam_sweeps``;
cameras in ``pipelines.core.vocabulary.CAMERAS`` order; "BEV frame" = the ego frame at the sample's LIDAR_TOP key frame)

attributes: ``stage`` = "ingest", ``package_version``, ``config`` (resolved), ``upstream`` =
  {"dataset": {"dataroot", "version", "tables_sha256"}}, ``complete``, ``fingerprint``, ``identity``,
  ``splits`` (split names of the dataset), ``split_counts`` {name: rows in this store}, ``split_selected``
  (the ``--split`` name or null), ``splits_source``, ``cameras``, ``classes`` (DETECTION_CLASSES),
  ``attributes`` (ATTRIBUTE_NAMES), ``version``, ``dataroot`` (absolute), ``num_samples``.

``samples/`` -- one row per key-frame sample, ordered by (scene order in scene.json, timestamp); one row per chunk:
  token [N] str; scene [N] int32 (row in scene.json); scene_name [N] str; frame [N] int32 (index in its scene);
  scene_start [N] bool; prev [N] int64 (row of the previous key frame, -1 at a scene start);
  timestamp [N] int64 (us); split [N] int8 (index into attrs.splits, -1 in none);
  lidar_ego2global [N,4,4] f64; lidar2ego [N,4,4] f64; lidar_path [N] str (relative to dataroot);
  lidar_timestamp [N] int64; cam_intrinsic [N,6,3,3] f64 (original image pixels);
  cam_sensor2ego [N,6,4,4] f64; cam_ego2global [N,6,4,4] f64 (each camera's own ego pose);
  cam_timestamp [N,6] int64; cam2bev [N,6,4,4] f64 (``geometry.cam2bev``); image_path [N,6] str;
  image_hw [N,6,2] int32 (height, width);
  with S > 0 only: sweep_path [N,6,S] str ('' if missing), sweep_cam2bev [N,6,S,4,4] f64 (NaN if missing),
  sweep_timestamp [N,6,S] int64 (-1 if missing). Sweeps are the camera's non-key-frame images before the key
  frame back to the previous key frame, most recent first.

``boxes/<field>/values`` + ``boxes/<field>/offsets`` [N+1] -- GT ragged by sample (``stores.read_ragged``),
  detection classes only (``nusc.CATEGORY_TO_DETECTION``), in sample_annotation.json order within a sample:
  center [M,3], size [M,3] (w, l, h), yaw [M], velocity [M,2] -- BEV frame; center_global [M,3],
  rotation_global [M,4] (w, x, y, z), velocity_global [M,2] -- global frame, velocities by the devkit's
  ``NuScenes.box_velocity`` rule (centred difference, max_time_diff 1.5 s; NaN where it gives NaN);
  label [M] int8 (DETECTION_CLASSES index); attribute [M] int8 (ATTRIBUTE_NAMES index, -1 none);
  num_pts [M] int32 (num_lidar_pts + num_radar_pts); visibility [M] int8 (1..4 = v0-40 .. v80-100, 0 none);
  instance [M] int32 (row in instance.json); token [M] str (sample_annotation token).
  A v1.0-test dataset (no annotations) gives empty boxes and racks.

``racks/<field>/...`` -- bicycle racks ragged by sample: center_global [R,3], size [R,3], rotation_global [R,4],
  center [R,3], yaw [R] (BEV frame).

``depth/uvd/values`` [P,3] float32 + ``depth/uvd/offsets`` [6N+1] -- LiDAR depth targets ragged by
  (sample, camera) row = sample * 6 + cam: u, v in the camera's original image pixels (pixel centres at
  integer coordinates, so ``round(u), round(v)`` index the pixel; -0.5 <= u < width - 0.5) and depth = camera
  z in metres, only points inside the image with ``min_depth <= depth <= max_depth``. The key-frame LIDAR_TOP
  points are moved lidar -> ego (lidar time) -> global -> ego (camera time) -> camera with each sensor's own
  ego pose, which compensates the ego motion between the lidar and camera timestamps; the motion of other
  objects during those tens of milliseconds is not compensated.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import zarr

from pipelines.core import stores
from pipelines.core.config import Config, config_to_dict
from pipelines.core.contract import StageError, StageRun, claim_output, human_bytes
from pipelines.core.geometry import apply_transform, cam2bev, invert_transform, quat_to_matrix, yaw_of_matrix
from pipelines.core.stores import STRING, RaggedAppender, create_store, finalize, put, put_ragged, stored_bytes
from pipelines.core.vocabulary import ATTRIBUTE_NAMES, CAMERAS, CATEGORY_TO_DETECTION, CLASS_INDEX, DETECTION_CLASSES
from pipelines.data.tables import (
    Annotations,
    Dataset,
    Frames,
    annotations,
    check_files,
    is_rack,
    key_frames,
    load_dataset,
    read_points,
    select_scenes,
)
from pipelines.stages.common import save_config_beside


def run_ingest(dataroot: Path, version: str, split: str | None, out: str, cfg: Config, run: StageRun) -> dict:
    """Validate the dataset at ``dataroot`` (``version`` tables, optionally one ``split``) and write ``out``.

    Returns the counts and speeds of the run (also in ``run``'s summary: items = frames).
    """
    start = time.perf_counter()
    with run.phase("load tables"):
        ds = load_dataset(dataroot, version)
    with run.phase("validate"):
        scene_rows, scene_split = select_scenes(ds, split)
        frames = key_frames(ds, scene_rows, scene_split, cfg.ingest.cam_sweeps)
        anns = annotations(ds, frames)
    with run.phase("check files"):
        for _ in run.track(check_files(ds, frames, range(len(frames))), len(frames), "checking files"):
            pass
    boxes, racks = anns.select(_detection_mask(anns)), anns.select(is_rack(anns.category))
    columns = sample_columns(frames)
    raw = sum(v.nbytes for v in columns.values() if v.dtype.kind not in "UO")
    run.say(f"{len(frames)} samples of {len(scene_rows)} scenes ({human_bytes(raw)} of poses and calibration), "
            f"{len(boxes.row)} boxes, {len(racks.row)} racks, {len(frames) * len(CAMERAS)} depth maps -> {out}")
    with run.phase("write tables"):
        group = _create(out, ds, split, frames, cfg)
        write_samples(group.require_group("samples"), columns)
        write_boxes(group.require_group("boxes"), frames, boxes)
        write_racks(group.require_group("racks"), frames, racks)
    t0 = time.perf_counter()
    with run.phase("depth"):
        points = write_depth(group.require_group("depth"), ds, frames, cfg, run)
    depth_s = time.perf_counter() - t0
    finalize(group, {"version": version, "tables_sha256": ds.sha256, "split": split, "num_samples": len(frames)})
    return _report(run, group, len(boxes.row), len(racks.row), points, time.perf_counter() - start, depth_s)


def _report(run: StageRun, group: zarr.Group, boxes: int, racks: int, points: int, wall_s: float,
            depth_s: float) -> dict:
    """Counts and speeds of a finished ingest; also puts them in ``run``'s summary."""
    n = int(group.attrs["num_samples"])
    run.items, run.item_name = n, "frames"
    run.bytes_written = stored_bytes(group)
    run.extra["depth targets"] = f"{n / max(depth_s, 1e-9):.1f} frames/s"
    return {"num_samples": n, "num_boxes": boxes, "num_racks": racks, "depth_points": points,
            "split_counts": dict(group.attrs["split_counts"]), "frames_per_s": round(n / max(wall_s, 1e-9), 3),
            "depth_frames_per_s": round(n / max(depth_s, 1e-9), 3), "bytes_written": run.bytes_written}


def _detection_mask(anns: Annotations) -> np.ndarray:
    """``[A]`` bool: annotations of one of the ten detection classes."""
    return np.isin(anns.category, list(CATEGORY_TO_DETECTION))


def _create(out: str, ds: Dataset, split: str | None, frames: Frames, cfg: Config) -> zarr.Group:
    """The empty store stamped with provenance and the dataset's vocabulary (``complete`` = False)."""
    names = list(ds.splits)
    counts = {name: int((frames.split == i).sum()) for i, name in enumerate(names)}
    upstream = {"dataset": {"dataroot": str(ds.root), "version": ds.version, "tables_sha256": ds.sha256}}
    return create_store(out, "ingest", config_to_dict(cfg), upstream, splits=names, split_counts=counts,
                        split_selected=split, splits_source=ds.splits_source, cameras=list(CAMERAS),
                        classes=list(DETECTION_CLASSES), attributes=list(ATTRIBUTE_NAMES), version=ds.version,
                        dataroot=str(ds.root), num_samples=len(frames))


# ----------------------------------------------------------------------------- samples
def sample_columns(frames: Frames) -> dict[str, np.ndarray]:
    """The ``samples/`` arrays (see module docstring) from validated key frames."""
    cams = slice(0, len(CAMERAS))
    lidar_ego2global = frames.ego2global[:, -1]                                       # N x 4 x 4
    start = frames.frame == 0
    cols = {
        "token": frames.token, "scene": frames.scene.astype(np.int32), "scene_name": frames.scene_name,
        "frame": frames.frame.astype(np.int32), "scene_start": start,
        "prev": np.where(start, -1, np.arange(len(frames)) - 1).astype(np.int64),
        "timestamp": frames.timestamp, "split": frames.split.astype(np.int8),
        "lidar_ego2global": lidar_ego2global, "lidar2ego": frames.sensor2ego[:, -1],
        "lidar_path": frames.filename[:, -1], "lidar_timestamp": frames.sensor_timestamp[:, -1],
        "cam_intrinsic": frames.intrinsic, "cam_sensor2ego": frames.sensor2ego[:, cams],
        "cam_ego2global": frames.ego2global[:, cams], "cam_timestamp": frames.sensor_timestamp[:, cams],
        "cam2bev": cam2bev(lidar_ego2global[:, None], frames.ego2global[:, cams], frames.sensor2ego[:, cams]),
        "image_path": frames.filename[:, cams], "image_hw": frames.hw.astype(np.int32),
    }
    if frames.sweep_row.shape[-1]:
        cols["sweep_path"] = frames.sweep_filename
        cols["sweep_cam2bev"] = cam2bev(lidar_ego2global[:, None, None], frames.sweep_ego2global,
                                        frames.sweep_sensor2ego)
        cols["sweep_timestamp"] = frames.sweep_timestamp
    return cols


def write_samples(group: zarr.Group, columns: dict[str, np.ndarray]) -> None:
    """Write the ``samples/`` columns of :func:`sample_columns`, one sample per chunk."""
    for name, data in columns.items():
        put(group, name, data, chunk_rows=1)


# ----------------------------------------------------------------------------- boxes
def to_bev(frames: Frames, anns: Annotations) -> dict[str, np.ndarray]:
    """Centres ``[A, 3]``, headings ``[A]`` and xy velocities ``[A, 2]`` of global boxes in their sample's BEV frame.

    The velocity is the global ``[vx, vy, 0]`` rotated into the BEV frame (NaN stays NaN).
    """
    global2bev = invert_transform(frames.ego2global[anns.row, -1])                     # A x 4 x 4
    rot = global2bev[:, :3, :3]
    vel = np.concatenate([anns.velocity[:, :2], np.zeros((len(anns.row), 1))], 1)
    return {"center": apply_transform(global2bev, anns.translation),
            "yaw": yaw_of_matrix(rot @ quat_to_matrix(anns.rotation)),
            "velocity": np.einsum("aij,aj->ai", rot, vel)[:, :2]}


def _put_by_row(group: zarr.Group, rows: int, row: np.ndarray, columns: dict[str, np.ndarray]) -> None:
    """Write each column ragged by store row (``row`` ``[A]`` sorted ascending)."""
    cuts = np.cumsum(np.bincount(row, minlength=rows))[:-1]
    for name, data in columns.items():
        dtype = STRING if data.dtype.kind in "UO" else data.dtype
        put_ragged(group, name, np.split(data, cuts), trailing=data.shape[1:], dtype=dtype)


def write_boxes(group: zarr.Group, frames: Frames, boxes: Annotations) -> None:
    """Write ``boxes/`` (detection-class annotations) ragged by sample."""
    bev = to_bev(frames, boxes)
    label = np.array([CLASS_INDEX[CATEGORY_TO_DETECTION[c]] for c in boxes.category], dtype=np.int8)
    _put_by_row(group, len(frames), boxes.row, {
        "center": bev["center"], "size": boxes.size, "yaw": bev["yaw"], "velocity": bev["velocity"],
        "center_global": boxes.translation, "rotation_global": boxes.rotation,
        "velocity_global": boxes.velocity[:, :2], "label": label, "attribute": boxes.attribute,
        "num_pts": boxes.num_pts, "visibility": boxes.visibility, "instance": boxes.instance,
        "token": boxes.token,
    })


def write_racks(group: zarr.Group, frames: Frames, racks: Annotations) -> None:
    """Write ``racks/`` (bicycle racks, for the eval's bike-rack filter) ragged by sample."""
    bev = to_bev(frames, racks)
    _put_by_row(group, len(frames), racks.row, {
        "center_global": racks.translation, "size": racks.size, "rotation_global": racks.rotation,
        "center": bev["center"], "yaw": bev["yaw"],
    })


# ----------------------------------------------------------------------------- depth
def lidar_to_cameras(frames: Frames) -> np.ndarray:
    """``[N, 6, 4, 4]`` LIDAR_TOP sensor -> camera: lidar -> ego(t_lidar) -> global -> ego(t_cam) -> camera."""
    cams = slice(0, len(CAMERAS))
    lidar2global = frames.ego2global[:, -1] @ frames.sensor2ego[:, -1]
    global2cam = invert_transform(frames.ego2global[:, cams] @ frames.sensor2ego[:, cams])
    return global2cam @ lidar2global[:, None]


def lidar_pixels(points: np.ndarray, lidar2cam: np.ndarray, intrinsic: np.ndarray, hw: np.ndarray,
                  min_depth: float, max_depth: float) -> np.ndarray:
    """LiDAR points ``[P, 3]`` (sensor frame) -> ``[P', 3]`` float32 (u, v, depth) inside one camera's image.

    One float32 matmul with ``intrinsic @ lidar2cam[:3]`` (3 x 4) gives (u z, v z, z): intrinsics end in
    (0, 0, 1), which the table validation enforces.
    """
    proj = (np.asarray(intrinsic) @ np.asarray(lidar2cam)[:3]).astype(np.float32)     # 3 x 4
    uvz = points.astype(np.float32, copy=False) @ proj[:, :3].T + proj[:, 3]           # P x 3
    depth = uvz[:, 2]
    keep = (depth >= min_depth) & (depth <= max_depth)
    uvz = uvz[keep]
    uv = uvz[:, :2] / uvz[:, 2:]
    h, w = hw
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    return np.concatenate([uv[inside], uvz[inside, 2:]], 1)


def write_depth(group: zarr.Group, ds: Dataset, frames: Frames, cfg: Config, run: StageRun) -> int:
    """Write ``depth/uvd`` ragged by sample * 6 + camera; returns the number of depth points."""
    lidar2cam = lidar_to_cameras(frames)
    writer = RaggedAppender(group, "uvd", len(frames) * len(CAMERAS), (3,), np.float32)
    for n in run.track(range(len(frames)), len(frames), "depth targets"):
        points = read_points(ds, int(frames.sd_row[n, -1]), frames.filename[n, -1])
        for c in range(len(CAMERAS)):
            writer.add(lidar_pixels(points, lidar2cam[n, c], frames.intrinsic[n, c], frames.hw[n, c],
                                     cfg.ingest.min_depth, cfg.ingest.max_depth))
    return writer.close()


def present_versions(dataroot: Path) -> list[str]:
    """The table versions under ``dataroot`` (folders holding scene.json), sorted; a missing root is an error."""
    if not dataroot.is_dir():
        raise StageError(f"{dataroot}: dataset root not found")
    return sorted(p.name for p in dataroot.iterdir() if (p / "scene.json").is_file())


def require_version(dataroot: Path, version: str) -> None:
    """Refuse (one line naming the versions present) a dataroot without ``version``."""
    found = present_versions(Path(dataroot))
    if version not in found:
        have = ", ".join(found) if found else "no table folder (<version>/scene.json)"
        raise StageError(f"{dataroot}: no {version} tables there (it has: {have}); pass --table-version with one of "
                         "them")


def detect_version(dataroot: Path) -> str:
    """The one table version under ``dataroot`` (a folder holding scene.json); several or none is an error."""
    found = present_versions(dataroot)
    if len(found) != 1:
        what = "no table folder (<version>/scene.json)" if not found else f"several versions {found}"
        raise StageError(f"{dataroot}: {what}; pass --table-version")
    return found[0]


def ingest(dataroot: Path, *, version: str | None, split: str | None, out: str, cfg: Config, overwrite: bool,
           resume: bool, run: StageRun) -> dict:
    """``sfcli ingest``: index a nuScenes-format dataset into ``out`` (a zarr store)."""
    dataroot = Path(dataroot)
    version = version or detect_version(dataroot)
    claim_output(out, overwrite, resume, stores.state(out))

    stats = run_ingest(dataroot, version, split, out, cfg, run)
    save_config_beside(out, cfg)
    run.bytes_written = stores.stored_bytes(stores.open_store(out))
    run.extra.update({k: v for k, v in stats.items() if isinstance(v, (int, float, str, dict))})
    return run.print_summary()
