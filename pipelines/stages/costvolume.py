"""``sfcli costvolume --frames T``: per sample, its BEV map and the T previous ones warped into its frame.

Inputs: ``features.zarr`` (per frame and camera: context ``C x h x w`` and depth probabilities ``D x h x w``
at stride 16, plus the test-time image transform ``ida``), ``ingest.zarr`` (LIDAR_TOP ego poses, camera
calibration, scene boundaries) and the encoder checkpoint (the per-frame BEV layers, ``bev_layers.*``).

- Per frame: lift-splat context x depth into the BEV grid (:mod:`pipelines.model.splat`, the plan cached per
  geometry) and apply the encoder's :class:`pipelines.model.bev.FrameBevLayers` -> map ``C x H x W``, rounded to
  float16, computed once per frame.
- Per sample: the history plan, ages and warps of :mod:`pipelines.data.history` (slot ``j`` of row ``r`` in a
  scene starting at ``s`` shows row ``max(r - j, s)``; scenes never mix).

The history store's layouts (``--layout shared|dense``), plan, writer and reader are
:mod:`pipelines.data.history_store`'s; this stage lifts the maps and runs the loop. Rows marked done are skipped on
resume: the shared layout lifts only those rows; the dense one goes through a scene's frames from its start with a
ring of the last T+1 maps (assembled here), so memory does not grow with the dataset.
"""
from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
import zarr
from torch import Tensor

from pipelines.core import stores
from pipelines.core.config import Config, require_same_sections, stored_config
from pipelines.core.contract import StageError, StageRun
from pipelines.core.distributed import shard_scenes
from pipelines.core.geometry import BevGrid
from pipelines.data.history import assemble_volume
from pipelines.data.history_store import (
    DEFAULT_LAYOUT,
    LAYOUTS,
    HistoryPlan,
    create_history_store,
    finalize_history_store,
    make_history_plan,
    reopen_history_store,
    store_layout,
    write_rows,
)
from pipelines.data.scenes import scene_bounds
from pipelines.model.bev import FrameBevLayers
from pipelines.model.checkpoints import load_bev_layers, load_encoder_checkpoint, weights_name
from pipelines.model.lifter import FrameLifter, make_lifter
from pipelines.stages.common import claim_shared_output, data_shard, pick_device, save_config_beside

FRAME_BATCH = 4                                      # frames lifted together (one splat plan, one forward)


# ----------------------------------------------------------------------------- per-frame maps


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


# ----------------------------------------------------------------------------- what is written per row
def scene_volumes(maps: Iterator[Tensor], rows: range, todo: np.ndarray, plan: HistoryPlan, grid: BevGrid,
                  run: StageRun) -> Iterator[tuple[int, np.ndarray]]:
    """Dense layout: ``(row, volume [T+1, C, H, W] float16)`` for the rows of one scene (``rows``) flagged in
    ``todo`` ``[N]``. ``maps`` yields each row's map once, in order; a ring keeps the last T+1 (float16, as stored)."""
    ring: deque = deque(maxlen=plan.frames + 1)
    for row, bev in zip(rows, maps):
        ring.append(bev.to(torch.float16))
        if not todo[row]:
            continue
        with run.phase("warp"):
            volume = assemble_volume(ring, int(plan.history[row]), plan.frames, plan.transforms[row], grid)
            out = volume.cpu().numpy()
        yield row, out


def dense_items(lifter: FrameLifter, features: zarr.Group, ingest: zarr.Group, bounds: np.ndarray, todo: np.ndarray,
                plan: HistoryPlan, run: StageRun) -> Iterator[tuple[int, np.ndarray]]:
    """``(row, volume)`` for every row flagged in ``todo``, scene by scene; scenes with nothing to do are skipped,
    a scene with something to do is lifted from its start (so its frame batches never depend on what is done)."""
    for start, stop in bounds:
        if todo[start:stop].any():
            maps = scene_maps(lifter, features, ingest, start, stop, run)
            yield from scene_volumes(maps, range(start, stop), todo, plan, lifter.grid, run)


def shared_items(lifter: FrameLifter, features: zarr.Group, ingest: zarr.Group, todo: np.ndarray,
                 run: StageRun) -> Iterator[tuple[int, np.ndarray]]:
    """Shared layout: ``(row, map [C, H, W] float16)`` for every row flagged in ``todo`` ``[N]`` (only those are
    lifted: a row's map depends on its own frame alone)."""
    for start, stop in true_runs(todo):
        for row, bev in zip(range(start, stop), scene_maps(lifter, features, ingest, start, stop, run)):
            yield row, bev.to(torch.float16).cpu().numpy()


def true_runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of every run of True in ``flags`` ``[N]``."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


# ----------------------------------------------------------------------------- inputs and the store


def require_encoder_config(cfg: Config, encoder: Config, checkpoint: Path) -> None:
    """Refuse a config whose ``[model]`` or ``[grid]`` differs from the encoder checkpoint's (names the first key)."""
    require_same_sections(cfg, encoder, lambda name, key, ours, theirs: (
        f"config [{name}] {key} = {ours!r} but encoder {checkpoint} was trained with {theirs!r}; "
        f"pass the config the encoder was trained with"))


def check_features(features: zarr.Group, url: str, ingest: zarr.Group, ingest_url: str, enc_fp: str,
                   checkpoint: Path, cfg: Config) -> None:
    """Refuse a features store built from another ingest store / encoder, or with other sizes."""
    a = features.attrs
    stores.require_upstream(features, url, "ingest", ingest.attrs.get("fingerprint"), source=ingest_url,
                            fix=f"rerun `sfcli features` on {ingest_url} (--overwrite)")
    stores.require_upstream(features, url, "encoder", enc_fp, source=str(checkpoint),
                            fix=f"rerun `sfcli features` with {checkpoint} (--overwrite)")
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
    require_encoder_config(cfg, enc_cfg, checkpoint)
    check_features(feat, features, ing, ingest, enc_fp, checkpoint, cfg)
    return feat, ing, layers, enc_fp


def upstream_record(features: zarr.Group, ingest: zarr.Group, enc_fp: str) -> dict:
    """Provenance of the inputs, as stored in the output's ``upstream`` attribute."""
    return {"features": stores.provenance(features), "ingest": stores.provenance(ingest),
            "encoder": {"fingerprint": enc_fp}}


# ----------------------------------------------------------------------------- the stage
def run_costvolume(features: str, ingest: str, checkpoint: Path, frames: int, out: str, *, cfg: Config, run: StageRun,
                   mode: str, shard: tuple[int, int] = (0, 1), device: str = "auto", layout: str = DEFAULT_LAYOUT,
                   encoder: dict | None = None) -> dict:
    """Write ``out``: per ingest row its history (T = ``frames``) in ``layout`` ("shared": the row's map once plus
    its slots and warps; "dense": the assembled ``[T+1, C, H, W]`` volume), and its ages.

    ``mode`` is a :func:`pipelines.core.stores.open_output` mode. ``shard = (i, n)`` processes only the scenes with
    ordinal ``% n == i``; the store is marked complete by whichever process finds every row done after its own
    (:func:`pipelines.data.history_store.finalize_history_store`). ``encoder``: the checkpoint already loaded (else
    it is loaded and checked here). Returns counts and speeds.
    """
    check_arguments(frames, layout)
    encoder = encoder or load_encoder_checkpoint(Path(checkpoint))
    feat, ing, layers, enc_fp = open_inputs(features, ingest, encoder, Path(checkpoint), cfg)
    bounds, plan = scene_bounds(ing, ingest), make_history_plan(ing, frames)
    n, upstream = len(plan.history), upstream_record(feat, ing, enc_fp)
    mine = shard_rows(bounds, n, shard)
    group = stores.open_output(out, mode, lambda loc: create_history_store(loc, frames, cfg, upstream, plan, layout),
                               lambda: reopen_history_store(out, frames, cfg, upstream, layout), shard[0])
    todo = mine & ~stores.rows_done(group)
    say_size(run, n, frames, cfg, int(todo.sum()), layout)
    lifter = make_lifter(layers, cfg, image_size=feat.attrs["image_size"], feature_hw=feat.attrs["feature_hw"],
                         device=pick_device(device))
    run.extra["weights"] = weights_name(encoder)
    items = dense_items(lifter, feat, ing, bounds, todo, plan, run) if layout == "dense" \
        else shared_items(lifter, feat, ing, todo, run)
    t0 = time.perf_counter()
    written = write_rows(group, "volume" if layout == "dense" else "maps", items, int(todo.sum()), run)
    wall = time.perf_counter() - t0
    stores.close_output(out, mode, lambda: finalize_history_store(out), shard, run.say)
    return {**report(run, stores.open_store(out), written, frames, wall),
            "splat_plans": {"built": lifter.plans.misses, "reused": lifter.plans.hits}}


def check_arguments(frames: int, layout: str) -> None:
    """Refuse a negative T or an unknown layout."""
    if frames < 0:
        raise StageError(f"--frames {frames}: must be 0 or more")
    if layout not in LAYOUTS:
        raise StageError(f"--layout {layout}: must be one of {', '.join(LAYOUTS)}")


def shard_rows(bounds: np.ndarray, n: int, shard: tuple[int, int]) -> np.ndarray:
    """``[N]`` bool: the rows of shard ``shard``'s scenes (:func:`pipelines.core.distributed.shard_scenes` of ``bounds``
    ``[S, 2]``)."""
    mine = np.zeros(n, dtype=bool)
    for start, stop in shard_scenes(bounds, shard):
        mine[start:stop] = True
    return mine


def sample_bytes(frames: int, cfg: Config, layout: str) -> int:
    """Uncompressed bytes stored per sample: one map (shared) or T+1 of them (dense), float16."""
    grid = cfg.grid
    return (frames + 1 if layout == "dense" else 1) * cfg.model.context_channels * grid.ny * grid.nx * 2


def say_size(run: StageRun, n: int, frames: int, cfg: Config, todo: int, layout: str) -> None:
    """Print the uncompressed size of the store (``costvolume: 320 samples x 2.6 MB = 0.8 GB (shared layout)``;
    run.say adds the stage name)."""
    mb = sample_bytes(frames, cfg, layout) / 1e6
    run.say(f"{n} samples x {mb:.1f} MB = {n * mb / 1e3:.1f} GB ({layout} layout)"
            + (f" ({todo} to write)" if todo != n else ""))


def report(run: StageRun, group: zarr.Group, written: int, frames: int, wall_s: float) -> dict:
    """Counts and speeds of the run (``wall_s``: compute + write); also put into ``run``'s summary."""
    run.items, run.item_name = written, "samples"
    run.bytes_written = stores.stored_bytes(group)
    run.extra["history frames"] = str(frames)
    run.extra["layout"] = store_layout(group)
    return {"samples": written, "frames": frames, "layout": store_layout(group),
            "complete": bool(group.attrs.get("complete", False)), "bytes_stored": run.bytes_written,
            "wall_s": round(wall_s, 3), "samples_per_s": round(written / wall_s, 3) if wall_s > 0 else None,
            "phases_s": {k: round(v, 3) for k, v in run.phases.items()}}


def costvolume(features_url: str, ingest_url: str, checkpoint: Path, frames: int, out: str, *, overwrite: bool,
               resume: bool, device: str, run: StageRun, shard: str | None = None,
               layout: str = DEFAULT_LAYOUT) -> dict:
    """``sfcli costvolume --frames T``: per sample the current BEV map plus T warped previous ones (stored as
    ``layout``).

    ``shard`` ``"i/n"``: only scenes ``i, i + n, ...`` (torchrun ranks split the scenes by themselves); the process
    finishing last marks the store complete.
    """

    check_arguments(frames, layout)
    ckpt = load_encoder_checkpoint(Path(checkpoint))
    cfg = stored_config(ckpt["config"])
    part, ranks, dev = data_shard(shard, device, run)
    mode = claim_shared_output(out, overwrite, resume, part, ranks)
    run_costvolume(features_url, ingest_url, Path(checkpoint), frames, out, cfg=cfg, run=run, mode=mode, shard=part,
                   device=str(dev), layout=layout, encoder=ckpt)
    if ranks.main:
        save_config_beside(out, cfg)
    return run.print_summary()
