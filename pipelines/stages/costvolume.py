"""``sfcli costvolume --frames T``: per sample, its BEV map and the T previous ones warped into its frame.

Inputs: ``features.zarr`` (per frame and camera: context ``C x h x w`` and depth probabilities ``D x h x w``
at stride 16, plus the test-time image transform ``ida``), ``ingest.zarr`` (LIDAR_TOP ego poses, camera
calibration, scene boundaries) and the encoder checkpoint (the per-frame BEV layers, ``bev_layers.*``).

- Per frame: lift-splat context x depth into the BEV grid (:mod:`pipelines.model.splat`) and apply the encoder's
  :class:`pipelines.model.bev.FrameBevLayers` -> map ``C x H x W`` (float32), computed once per frame.
- Per sample (row ``r`` of a scene starting at row ``s``): slot ``j`` (0..T) holds the map of row
  ``max(r - j, s)`` warped into ``r``'s BEV frame by ``bev_prev <- bev_curr = inv(ego2global_prev) @
  ego2global_curr`` (:func:`warp_bev`), with age ``(t_r - t_prev) / 1e6`` seconds. So at a scene start the
  missing slots repeat the scene's first frame with its true age (the reference behaviour); scenes never mix.

Store (stage ``"costvolume"``, zstd): ``volume [N, T+1, C, H, W]`` float16 and ``done [N]`` bool, one chunk per
sample (shards write disjoint chunks); ``ages [N, T+1]`` float32 (slot 0 = 0), ``history [N]`` int32 (real history
frames, ``min(r - s, T)``) and ``rows [N]`` int64 (ingest rows), written whole when the store is created; attributes
``frames``, ``grid``, ``C``, ``upstream`` {features, ingest, encoder}, ``config``, and ``complete`` (last) +
``fingerprint``.

Scenes are processed one at a time through a ring buffer of the last T+1 maps, so memory does not grow with
the dataset. Rows marked done are skipped on resume (a partly done scene recomputes its maps from its start).
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import time
from collections import deque
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
import torch.nn.functional as F
import zarr
from torch import Tensor

from pipelines.core import stores
from pipelines.core.config import Config, config_from_dict, config_to_dict
from pipelines.core.contract import StageError, StageRun
from pipelines.core.distributed import shard_scenes
from pipelines.core.geometry import BevGrid, invert_transform
from pipelines.model.bev import FrameBevLayers
from pipelines.model.splat import depth_bin_centres, plan_splat, splat
from pipelines.stages.common import (
    claim_shared_output,
    data_shard,
    load_stage_checkpoint,
    pick_device,
    save_config_beside,
    stored_config,
)

STAGE = "costvolume"
PREFIX = "bev_layers."
FRAME_BATCH = 4                                      # frames lifted together (one splat plan, one forward)
WRITERS = max(1, min(8, (os.cpu_count() or 2) // 2))  # threads compressing + writing volumes (zstd drops the GIL)


# ----------------------------------------------------------------------------- the history schedule
def scene_first_rows(scene_start: np.ndarray) -> np.ndarray:
    """Row of each row's scene start ``[N]`` (int64) from the start-of-scene flags ``[N]``."""
    rows = np.arange(len(scene_start), dtype=np.int64)
    return np.maximum.accumulate(np.where(scene_start, rows, 0))


def history_slots(scene_start: np.ndarray, frames: int) -> np.ndarray:
    """Ingest row shown in each slot ``[N, T+1]``: slot ``j`` of row ``r`` is ``max(r - j, scene start)``."""
    rows = np.arange(len(scene_start), dtype=np.int64)
    return np.maximum(rows[:, None] - np.arange(frames + 1), scene_first_rows(scene_start)[:, None])


def history_counts(scene_start: np.ndarray, frames: int) -> np.ndarray:
    """Real history frames per row ``[N]`` (int32): ``min(r - scene start, T)``."""
    rows = np.arange(len(scene_start), dtype=np.int64)
    return np.minimum(rows - scene_first_rows(scene_start), frames).astype(np.int32)


def slot_ages(timestamp: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Age of every slot in seconds ``[N, T+1]`` (float32) from timestamps ``[N]`` (us) and slots ``[N, T+1]``."""
    t = np.asarray(timestamp, dtype=np.int64)
    return ((t[slots[:, :1]] - t[slots]) / 1e6).astype(np.float32)


def prev_from_curr(ego2global_prev: np.ndarray, ego2global_curr: np.ndarray) -> np.ndarray:
    """``bev_prev <- bev_curr`` ``[..., 4, 4]`` = ``inv(ego2global_prev) @ ego2global_curr`` (LIDAR_TOP poses)."""
    return invert_transform(ego2global_prev) @ np.asarray(ego2global_curr, dtype=np.float64)


# ----------------------------------------------------------------------------- warping
def normalised_from_metres(grid: BevGrid) -> np.ndarray:
    """``3 x 3`` map from BEV metres (x, y, 1) to grid_sample coordinates (align_corners=False).

    ``gx = 2 u / W - 1`` with ``u = (x - x_min) / cell`` (:class:`BevGrid`), likewise ``gy`` from y and H.
    """
    sx, sy = 2.0 / (grid.nx * grid.cell), 2.0 / (grid.ny * grid.cell)
    return np.array([[sx, 0.0, -sx * grid.x_min - 1.0], [0.0, sy, -sy * grid.y_min - 1.0], [0.0, 0.0, 1.0]])


def sampling_affine(bev_prev_from_curr: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Per map ``[B, 2, 3]``: current-frame grid coordinates -> previous-frame grid coordinates.

    The 4x4 transforms ``[B, 4, 4]`` act on the z = 0 plane of the (z-collapsed) BEV map.
    """
    m = np.asarray(bev_prev_from_curr, dtype=np.float64)
    planar = np.zeros(m.shape[:-2] + (3, 3))
    planar[..., :2, :2], planar[..., :2, 2], planar[..., 2, 2] = m[..., :2, :2], m[..., :2, 3], 1.0
    norm = normalised_from_metres(grid)
    return (norm @ planar @ np.linalg.inv(norm))[..., :2, :]


def warp_bev(maps: Tensor, bev_prev_from_curr: np.ndarray | Tensor, grid: BevGrid) -> Tensor:
    """Resample previous-frame maps ``[B, C, H, W]`` into the current BEV frame -> ``[B, C, H, W]``.

    ``bev_prev_from_curr`` ``[B, 4, 4]`` maps current BEV-frame points to the previous frame; every output cell
    centre is carried there and the previous map is sampled bilinearly (zeros outside, align_corners=False).
    """
    m = bev_prev_from_curr.detach().cpu().double().numpy() if isinstance(bev_prev_from_curr, Tensor) \
        else bev_prev_from_curr
    theta = torch.as_tensor(sampling_affine(m, grid), dtype=maps.dtype, device=maps.device)  # B x 2 x 3
    coords = F.affine_grid(theta, list(maps.shape), align_corners=False)  # B x H x W x 2 (gx, gy)
    return F.grid_sample(maps, coords, mode="bilinear", padding_mode="zeros", align_corners=False)


# ----------------------------------------------------------------------------- per-frame maps
def load_bev_layers(ckpt: dict, checkpoint: Path) -> tuple[FrameBevLayers, Config, str]:
    """The per-frame BEV layers (eval mode) of a loaded encoder checkpoint
    (:func:`pipelines.stages.common.load_stage_checkpoint`), its resolved config and its fingerprint."""
    cfg = config_from_dict(ckpt["config"], f"{checkpoint} config")
    weights = {k[len(PREFIX):]: v for k, v in ckpt["model"].items() if k.startswith(PREFIX)}
    layers = FrameBevLayers(cfg.model.context_channels)
    try:
        layers.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise StageError(f"{checkpoint}: model '{PREFIX}*' weights do not fit FrameBevLayers("
                         f"{cfg.model.context_channels}): {str(e).splitlines()[0]}; "
                         f"rerun `sfcli train --stage encoder`") from None
    return layers.eval(), cfg, str(ckpt["fingerprint"])


@dataclasses.dataclass(frozen=True)
class FrameLifter:
    """Splat + per-frame BEV layers for batches of frames (geometry from the stores, weights from the encoder)."""

    layers: FrameBevLayers
    grid: BevGrid
    depths: Tensor                  # [D] bin centres (metres)
    z_range: tuple[float, float]
    image_size: tuple[int, int]     # network input (H_in, W_in)
    feature_hw: tuple[int, int]     # (h, w), stride 16
    device: torch.device

    @torch.inference_mode()
    def __call__(self, context: np.ndarray, depth: np.ndarray, cam2bev: np.ndarray, intrinsic: np.ndarray,
                 ida: np.ndarray) -> Tensor:
        """Context ``[B, N, C, h, w]``, depth probs ``[B, N, D, h, w]``, cam2bev ``[B, N, 4, 4]``, intrinsics and
        ida ``[B, N, 3, 3]`` -> BEV maps ``[B, C, H, W]`` float32 (on ``device``)."""
        as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)  # noqa: E731
        plan = plan_splat(as_t(cam2bev), as_t(intrinsic), as_t(ida), image_size=self.image_size,
                          feat_size=self.feature_hw, depths=self.depths,
                          grid=self.grid, z_range=self.z_range)
        return self.layers(splat(as_t(depth), as_t(context), plan))


def make_lifter(layers: FrameBevLayers, cfg: Config, features: zarr.Group, device: torch.device) -> FrameLifter:
    """A :class:`FrameLifter` on ``device`` for the features store's sizes and the encoder config ``cfg``."""
    a, m = features.attrs, cfg.model
    return FrameLifter(layers.to(device), cfg.grid, depth_bin_centres(m.depth_min, m.depth_max, m.depth_step,
                       device), (m.z_min, m.z_max), tuple(a["image_size"]), tuple(a["feature_hw"]), device)


def scene_maps(lifter: FrameLifter, features: zarr.Group, ingest: zarr.Group, start: int, stop: int,
               run: StageRun) -> Iterator[Tensor]:
    """The BEV map ``[C, H, W]`` of every row in ``[start, stop)``, in order, lifted ``FRAME_BATCH`` at a time."""
    f, s = features["frames"], ingest["samples"]
    for a in range(start, stop, FRAME_BATCH):
        b = min(a + FRAME_BATCH, stop)
        with run.phase("read"):
            fr, ir = "sfcli features --overwrite", "sfcli ingest --overwrite"
            inputs = (read_rows(f, "context", a, b, fr), read_rows(f, "depth", a, b, fr),
                      read_rows(s, "cam2bev", a, b, ir), read_rows(s, "cam_intrinsic", a, b, ir),
                      read_rows(f, "ida", a, b, fr))
        with run.phase("splat + bev layers"):
            maps = lifter(*inputs)
        yield from maps


def read_rows(group: zarr.Group, name: str, start: int, stop: int, rerun: str) -> np.ndarray:
    """Rows ``[start, stop)`` of ``group[name]``; a chunk that fails to decode (truncated, corrupt) is a StageError."""
    try:
        return group[name][start:stop]
    except (RuntimeError, ValueError, OSError) as e:
        raise StageError(f"{group[name].store_path}: rows {start}..{stop - 1} are unreadable ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else 'corrupt chunk'}); rerun `{rerun}`") from None


# ----------------------------------------------------------------------------- volumes
def assemble_volume(ring: deque, history: int, frames: int, transforms: np.ndarray, grid: BevGrid) -> Tensor:
    """One sample's ``[T+1, C, H, W]`` from the ring (oldest .. current maps ``[C, H, W]``).

    Slot ``j`` warps ``ring[-1 - min(j, history)]`` by ``transforms[j - 1]`` (``[T, 4, 4]`` bev_prev <- bev_curr);
    slots past the real history repeat the last warped one (the scene's first frame).
    """
    current = ring[-1]
    if frames == 0:
        return current[None]
    n = max(history, 1)
    prev = torch.stack([ring[-1 - min(j, history)] for j in range(1, n + 1)])  # n x C x H x W
    warped = warp_bev(prev, transforms[:n], grid)
    return torch.cat([current[None], warped, warped[-1:].expand(frames - n, *warped.shape[1:])])


def scene_volumes(maps: Iterator[Tensor], rows: range, todo: np.ndarray, *, slots: np.ndarray, history: np.ndarray,
                  ego2global: np.ndarray, grid: BevGrid, run: StageRun) -> Iterator[tuple[int, np.ndarray]]:
    """``(row, volume [T+1, C, H, W] float16)`` for the rows of one scene (``rows``) flagged in ``todo`` ``[N]``.

    ``maps`` yields each row's map once, in order; a ring buffer keeps the last T+1 of them. ``slots`` ``[N, T+1]``
    and ``history`` ``[N]`` are the schedule (:func:`history_slots`), ``ego2global`` ``[len(rows), 4, 4]`` the
    scene's LIDAR_TOP poses.
    """
    frames = slots.shape[1] - 1
    ring: deque = deque(maxlen=frames + 1)
    for row, bev in zip(rows, maps):
        ring.append(bev)
        if not todo[row]:
            continue
        with run.phase("warp"):
            transforms = prev_from_curr(ego2global[slots[row, 1:] - rows.start], ego2global[row - rows.start])
            volume = assemble_volume(ring, int(history[row]), frames, transforms, grid)
            out = volume.to(torch.float16).cpu().numpy()
        yield row, out


def write_sample(group: zarr.Group, row: int, volume: np.ndarray) -> None:
    """Write one sample's volume chunk, then flag the row done."""
    group["volume"][row] = volume
    stores.mark_done(group, [row])


# ----------------------------------------------------------------------------- inputs and the store
def scene_bounds(ingest: zarr.Group, url: str) -> np.ndarray:
    """Per scene ``[S, 2]`` (first row, end row) from the explicit scene columns, checked for consistency."""
    s = ingest["samples"]
    scene, start, prev = np.asarray(s["scene"][:]), np.asarray(s["scene_start"][:]), np.asarray(s["prev"][:])
    t = np.asarray(s["timestamp"][:])
    rows = np.arange(len(scene))
    if len(scene) == 0:
        raise StageError(f"{url}: ingest store holds no samples; rerun `sfcli ingest`")
    changed = np.concatenate([[True], scene[1:] != scene[:-1]])
    if not start[0] or np.any(changed & ~start) or np.any(start & ~changed):
        raise StageError(f"{url}: samples/scene_start disagrees with samples/scene; rerun `sfcli ingest`")
    if np.any(prev != np.where(start, -1, rows - 1)) or np.any(np.diff(t)[~start[1:]] <= 0):
        raise StageError(f"{url}: samples/prev or samples/timestamp out of (scene, time) order; rerun `sfcli ingest`")
    first = np.flatnonzero(start)
    return np.stack([first, np.append(first[1:], len(scene))], -1)


def require_same_section(name: str, ours: object, encoder: object, checkpoint: Path) -> None:
    """Refuse when a config section differs from the encoder checkpoint's (names the first differing key)."""
    a, b = dataclasses.asdict(ours), dataclasses.asdict(encoder)
    for key in a:
        if a[key] != b[key]:
            raise StageError(f"config [{name}] {key} = {a[key]!r} but encoder {checkpoint} was trained with "
                             f"{b[key]!r}; pass the config the encoder was trained with")


def check_features(features: zarr.Group, url: str, ingest: zarr.Group, ingest_url: str, enc_fp: str,
                   checkpoint: Path, cfg: Config) -> None:
    """Refuse a features store built from another ingest store / encoder, or with other sizes."""
    a = features.attrs
    up = a.get("upstream", {})
    got, want = up.get("ingest", {}).get("fingerprint"), ingest.attrs.get("fingerprint")
    if got != want:
        raise StageError(f"{url}: features were built from ingest fingerprint {got}, but {ingest_url} has {want}; "
                         f"rerun `sfcli features` on {ingest_url} (--overwrite)")
    got = up.get("encoder", {}).get("fingerprint")
    if got != enc_fp:
        raise StageError(f"{url}: features were built with encoder fingerprint {got}, but {checkpoint} has "
                         f"{enc_fp}; rerun `sfcli features` with {checkpoint} (--overwrite)")
    m = cfg.model
    sizes = {"num_frames": (a.get("num_frames"), ingest.attrs.get("num_samples")),
             "context_channels": (a.get("context_channels"), m.context_channels),
             "depth_bins": ({k: a.get("depth_bins", {}).get(k) for k in ("min", "max", "step")},
                            {"min": m.depth_min, "max": m.depth_max, "step": m.depth_step}),
             "frames/depth bins": (features["frames/depth"].shape[2], m.depth_bins)}
    for key, (have, need) in sizes.items():
        if have != need:
            raise StageError(f"{url}: {key} is {have!r}, expected {need!r} (ingest/encoder); rerun `sfcli features`")


def open_inputs(features: str, ingest: str, encoder: dict, checkpoint: Path,
                cfg: Config) -> tuple[zarr.Group, zarr.Group, FrameBevLayers, str]:
    """Open and cross-check the upstream stores and the encoder; returns features, ingest, layers, fingerprint."""
    feat = stores.require_complete(features, "features", "sfcli features")
    ing = stores.require_complete(ingest, "ingest", "sfcli ingest")
    layers, enc_cfg, enc_fp = load_bev_layers(encoder, checkpoint)
    require_same_section("model", cfg.model, enc_cfg.model, checkpoint)
    require_same_section("grid", cfg.grid, enc_cfg.grid, checkpoint)
    check_features(feat, features, ing, ingest, enc_fp, checkpoint, cfg)
    return feat, ing, layers, enc_fp


def upstream_record(features: zarr.Group, ingest: zarr.Group, enc_fp: str) -> dict:
    """Provenance of the inputs, as stored in the output's ``upstream`` attribute."""
    return {"features": stores.provenance(features), "ingest": stores.provenance(ingest),
            "encoder": {"fingerprint": enc_fp}}


def create_volume_store(out: str, n: int, frames: int, cfg: Config, upstream: dict, scene_start: np.ndarray,
                        timestamp: np.ndarray) -> zarr.Group:
    """The empty output store with its schedule arrays (rows, history, ages) written, ``complete = False``."""
    grid, c = cfg.grid, cfg.model.context_channels
    group = stores.create_store(out, STAGE, config_to_dict(cfg), upstream, frames=frames,
                                grid=config_to_dict(cfg.grid), C=c, num_samples=n)
    stores.empty(group, "volume", (n, frames + 1, c, grid.ny, grid.nx), np.float16, fill_value=0)
    stores.put(group, "ages", slot_ages(timestamp, history_slots(scene_start, frames)), chunk_rows=n)
    stores.put(group, "history", history_counts(scene_start, frames), chunk_rows=n)
    stores.put(group, "rows", np.arange(n, dtype=np.int64), chunk_rows=n)
    stores.empty(group, "done", (n,), bool, fill_value=False)
    return group


def reopen_volume_store(out: str, frames: int, cfg: Config, upstream: dict) -> zarr.Group:
    """The interrupted output store, refused unless it was started with the same frames, inputs and config."""
    group = stores.open_store(out, mode="r+")
    a = group.attrs
    same = {"stage": (a.get("stage"), STAGE), "frames": (a.get("frames"), frames),
            "config": (a.get("config"), config_to_dict(cfg)), "upstream": (a.get("upstream"), upstream)}
    for key, (have, want) in same.items():
        if have != want:
            raise StageError(f"{out}: cannot resume or join: its {key} differs from this run's; rerun "
                             f"`sfcli costvolume --frames {frames} --overwrite` (shards: remove the store first)")
    return group


def finalize_costvolume(out: str) -> str:
    """Mark a costvolume store complete once every row is done (after sharded runs); returns its fingerprint."""
    group = stores.open_store(out, mode="r+")
    done = stores.rows_done(group)
    if not done.all():
        raise StageError(f"{out}: {int((~done).sum())} of {len(done)} samples are not written yet; "
                         f"run the remaining `sfcli costvolume --shard i/n --resume` shards first")
    return stores.finalize(group, {"frames": int(group.attrs["frames"]), "num_samples": len(done)})


# ----------------------------------------------------------------------------- the stage
def run_costvolume(features: str, ingest: str, checkpoint: Path, frames: int, out: str, *, cfg: Config, run: StageRun,
                   mode: str, shard: tuple[int, int] = (0, 1), device: str = "auto",
                   encoder: dict | None = None) -> dict:
    """Write ``out``: per ingest row, the ``[T+1, C, H, W]`` history volume (T = ``frames``) and its ages.

    ``mode`` is a :func:`pipelines.core.stores.open_output` mode. ``shard = (i, n)`` processes only the scenes with
    ordinal ``% n == i``; the store is marked complete by whichever process finds every row done after its own
    (:func:`finalize_costvolume`). ``encoder``: the checkpoint already loaded (else it is loaded and checked here).
    Returns counts and speeds.
    """
    if frames < 0:
        raise StageError(f"--frames {frames}: must be 0 or more")
    encoder = encoder or load_stage_checkpoint(Path(checkpoint), "encoder", "sfcli train --stage encoder")
    feat, ing, layers, enc_fp = open_inputs(features, ingest, encoder, Path(checkpoint), cfg)
    bounds = scene_bounds(ing, ingest)
    s = ing["samples"]
    scene_start, timestamp = np.asarray(s["scene_start"][:]), np.asarray(s["timestamp"][:])
    n, upstream = len(scene_start), upstream_record(feat, ing, enc_fp)
    mine = shard_rows(bounds, n, shard)
    group = stores.open_output(out, mode, lambda loc: create_volume_store(loc, n, frames, cfg, upstream, scene_start,
                                                                        timestamp),
                               lambda: reopen_volume_store(out, frames, cfg, upstream), shard[0])
    todo = mine & ~stores.rows_done(group)
    say_size(run, n, frames, cfg, int(todo.sum()))
    lifter = make_lifter(layers, cfg, feat, pick_device(device))
    t0 = time.perf_counter()
    written = write_volumes(group, volumes(lifter, feat, ing, bounds, todo, frames, run), int(todo.sum()), run)
    wall = time.perf_counter() - t0
    stores.close_output(out, mode, lambda: finalize_costvolume(out), shard, run.say)
    return report(run, stores.open_store(out), written, frames, wall)


def shard_rows(bounds: np.ndarray, n: int, shard: tuple[int, int]) -> np.ndarray:
    """``[N]`` bool: the rows of shard ``shard``'s scenes (:func:`pipelines.core.distributed.shard_scenes` of ``bounds``
    ``[S, 2]``)."""
    mine = np.zeros(n, dtype=bool)
    for start, stop in shard_scenes(bounds, shard):
        mine[start:stop] = True
    return mine


def say_size(run: StageRun, n: int, frames: int, cfg: Config, todo: int) -> None:
    """Print the uncompressed size of the store (``costvolume: 320 samples x 17.8 MB = 5.7 GB``; run.say adds the
    stage name)."""
    grid = cfg.grid
    mb = (frames + 1) * cfg.model.context_channels * grid.ny * grid.nx * 2 / 1e6
    run.say(f"{n} samples x {mb:.1f} MB = {n * mb / 1e3:.1f} GB"
            + (f" ({todo} to write)" if todo != n else ""))


def volumes(lifter: FrameLifter, features: zarr.Group, ingest: zarr.Group, bounds: np.ndarray, todo: np.ndarray,
            frames: int, run: StageRun) -> Iterator[tuple[int, np.ndarray]]:
    """``(row, volume)`` for every row flagged in ``todo``, scene by scene; scenes with nothing to do are skipped,
    a scene with something to do is lifted from its start (so its frame batches never depend on what is done)."""
    scene_start = np.asarray(ingest["samples/scene_start"][:])
    slots, history = history_slots(scene_start, frames), history_counts(scene_start, frames)
    for start, stop in bounds:
        if not todo[start:stop].any():
            continue
        ego2global = np.asarray(ingest["samples/lidar_ego2global"][start:stop])
        maps = scene_maps(lifter, features, ingest, start, stop, run)
        yield from scene_volumes(maps, range(start, stop), todo, slots=slots, history=history, ego2global=ego2global,
                                 grid=lifter.grid, run=run)


def write_volumes(group: zarr.Group, items: Iterator[tuple[int, np.ndarray]], total: int, run: StageRun) -> int:
    """Write ``(row, volume)`` items through ``WRITERS`` background threads (compression overlaps the next samples'
    compute; at most ``WRITERS + 1`` volumes pending); returns the number written. A failed write is raised here."""
    pending: deque = deque()
    count = 0
    with concurrent.futures.ThreadPoolExecutor(max_workers=WRITERS) as writer:
        for row, volume in run.track(items, total, "samples"):
            with run.phase("write (waiting)"):
                while len(pending) > WRITERS:
                    pending.popleft().result()
            pending.append(writer.submit(write_sample, group, row, volume))
            count += 1
        with run.phase("write (waiting)"):
            for future in pending:
                future.result()
    return count


def report(run: StageRun, group: zarr.Group, written: int, frames: int, wall_s: float) -> dict:
    """Counts and speeds of the run (``wall_s``: compute + write); also put into ``run``'s summary."""
    run.items, run.item_name = written, "samples"
    run.bytes_written = stores.stored_bytes(group)
    run.extra["history frames"] = str(frames)
    return {"samples": written, "frames": frames, "complete": bool(group.attrs.get("complete", False)),
            "bytes_stored": run.bytes_written, "wall_s": round(wall_s, 3),
            "samples_per_s": round(written / wall_s, 3) if wall_s > 0 else None,
            "phases_s": {k: round(v, 3) for k, v in run.phases.items()}}


def costvolume(features_url: str, ingest_url: str, checkpoint: Path, frames: int, out: str, *, overwrite: bool,
               resume: bool, device: str, run: StageRun, shard: str | None = None) -> dict:
    """``sfcli costvolume --frames T``: per sample the current BEV map plus T warped previous ones.

    ``shard`` ``"i/n"``: only scenes ``i, i + n, ...`` (torchrun ranks split the scenes by themselves); the process
    finishing last marks the store complete.
    """

    ckpt = load_stage_checkpoint(Path(checkpoint), "encoder", "sfcli train --stage encoder")
    cfg = stored_config(ckpt["config"])
    part, world, dev = data_shard(shard, device, run)
    mode = claim_shared_output(out, overwrite, resume, part, world)
    run_costvolume(features_url, ingest_url, Path(checkpoint), frames, out, cfg=cfg, run=run, mode=mode, shard=part,
                   device=str(dev), encoder=ckpt)
    if world.main:
        save_config_beside(out, cfg)
    return run.print_summary()
