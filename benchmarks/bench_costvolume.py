"""``sfcli costvolume`` at the paper's sizes: both layouts' size and throughput, the disk, the warp, the codecs,
a phase-2 step reading the compact store, and memory (prints JSON; ``--out JSON`` also writes it).

Inputs are written first under ``--workdir``: an ingest-layout store of ``--scenes`` scenes x ``--scene-frames``
keyframes (the nuScenes rig, ego driving 2.2 m per keyframe while turning; each camera fires at its own time in
the LiDAR sweep, so ``cam2bev`` changes every frame as in real nuScenes), a features store of random context
(C = 80) and softmax depth (112 bins) at 16 x 44 for a 256 x 704 input, and an encoder checkpoint holding randomly
initialised per-frame BEV layers. Then, in one run:

- ``stage``: one full ``run_costvolume`` per layout (dense, shared) at ``--frames``: samples/s, MB/s stored and
  uncompressed, MB per sample, phases, splat-plan cache hits;
- ``disk``: the raw sequential write speed of the same folder (incompressible 8 MB blocks, buffered and fsync'd);
- ``warp``: the per-sample cost of :func:`pipelines.data.history.assemble_volume` for T = 16 vs T = 1 at
  80 x 128 x 128 (medians, interleaved), and its floor: a float16 copy of the same output;
- ``codecs``: compression ratio and single-thread MB/s of candidate codecs on one full-history dense sample
  (``--codec-sample STORE``: a sample of a real costvolume store instead);
- ``step``: a phase-2 training step (bf16 autocast, batch ``--step-batch``) on volumes assembled from the shared
  store vs on the same tensors already in memory, interleaved (``compact_step_over_memory``);
- ``rss``: peak RSS (VmHWM) of the stage in a fresh subprocess for 2 vs 8 scenes (should be flat).

    python benchmarks/bench_costvolume.py [--frames 16] [--scenes 1] [--scene-frames 20] [--out JSON]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
import zarr
import zarr.codecs
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core.checkpoint import save_checkpoint
from pipelines.core.config import Config, config_to_dict
from pipelines.core.contract import StageRun, peak_rss_bytes
from pipelines.core.geometry import BevGrid, make_transform, yaw_to_quat
from pipelines.core.stores import create_store, empty, finalize, open_store, provenance, put
from pipelines.core.trainer import make_optimizer, train_step
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.history import assemble_volume
from pipelines.data.history_store import CODEC, WRITERS, HistoryReader
from pipelines.data.rig import load_rig, rig_inputs
from pipelines.model.bev import FrameBevLayers
from pipelines.model.fusion import FusionDetector, phase2_loss
from pipelines.stages import costvolume as cv
from pipelines.stages.train import train_plan

IMAGE, FEAT = (256, 704), (16, 44)
ENCODER_FP = "bench-encoder"


# ----------------------------------------------------------------------------- inputs
def rig() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intrinsics ``[6, 3, 3]``, sensor2ego ``[6, 4, 4]`` and the test-time ida ``[6, 3, 3]`` float32 at 256 x 704
    (:func:`pipelines.data.rig.rig_inputs`)."""
    k, s2e, ida = rig_inputs(IMAGE)
    return k, s2e, ida.astype(np.float32)


def write_ingest(out: Path, scenes: int, frames: int) -> str:
    """An ingest-layout store (only the columns costvolume reads). The ego's speed varies (1.5-2.9 m per keyframe)
    and each camera fires at its own time in the sweep, so every frame has its own ``cam2bev``."""
    n = scenes * frames
    k, s2e, _ = rig()
    frame = np.tile(np.arange(frames), scenes)
    step = 2.2 * (1.0 + 0.3 * np.sin(0.7 * frame))                       # metres per keyframe (0.5 s)
    yaw = 0.04 * frame + np.repeat(np.arange(scenes), frames)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xy = np.cumsum(step[:, None] * heading, 0) + np.repeat(np.arange(scenes), frames)[:, None] * 1000.0
    ego = make_transform(np.concatenate([xy, np.zeros((n, 1))], -1), yaw_to_quat(yaw))
    offsets = np.array([c.time_offset for c in load_rig(1.0).cameras])  # s, camera vs LiDAR timestamp
    shift = (step[:, None] / 0.5) * offsets[None]                        # N x 6 metres along the heading
    lag = make_transform(np.stack([shift, np.zeros_like(shift), np.zeros_like(shift)], -1),
                         yaw_to_quat(0.08 * offsets[None].repeat(n, 0)))  # lidar ego <- camera ego, N x 6 x 4 x 4
    g = create_store(out, "ingest", config_to_dict(Config()), {"dataset": {"bench": True}}, num_samples=n,
                     cameras=list(CAMERAS))
    cols = {"scene": np.repeat(np.arange(scenes), frames).astype(np.int32), "frame": frame.astype(np.int32),
            "scene_start": frame == 0, "prev": np.where(frame == 0, -1, np.arange(n) - 1).astype(np.int64),
            "timestamp": (10**15 + np.arange(n) * 500_000).astype(np.int64), "lidar_ego2global": ego,
            "cam_intrinsic": np.broadcast_to(k, (n, 6, 3, 3)), "cam2bev": lag @ s2e,
            "image_hw": np.broadcast_to(np.array([900, 1600], np.int32), (n, 6, 2))}
    for name, data in cols.items():
        put(g, f"samples/{name}", np.ascontiguousarray(data))
    finalize(g, {"bench": n})
    return str(out)


def write_features(out: Path, ingest: str, cfg: Config) -> str:
    """A complete features store of random context and depth probabilities."""
    ing = open_store(ingest)
    n, m = int(ing.attrs["num_samples"]), cfg.model
    g = create_store(out, "features", config_to_dict(cfg), {"ingest": provenance(ing),
                                                            "encoder": {"fingerprint": ENCODER_FP}},
                     num_frames=n, image_size=list(IMAGE), feature_hw=list(FEAT), context_channels=m.context_channels,
                     depth_bins={"min": m.depth_min, "max": m.depth_max, "step": m.depth_step})
    gen = torch.Generator().manual_seed(0)
    ctx = empty(g, "frames/context", (n, 6, m.context_channels, *FEAT), np.float16)
    dep = empty(g, "frames/depth", (n, 6, m.depth_bins, *FEAT), np.float16)
    for i in range(n):
        ctx[i] = torch.randn(6, m.context_channels, *FEAT, generator=gen).numpy().astype(np.float16)
        dep[i] = (3 * torch.randn(6, m.depth_bins, *FEAT, generator=gen)).softmax(1).numpy().astype(np.float16)
    put(g, "frames/ida", np.broadcast_to(rig()[2], (n, 6, 3, 3)).copy())
    put(g, "done", np.ones(n, bool))
    finalize(g, {"num_frames": n})
    return str(out)


def write_inputs(root: Path, scenes: int, frames: int, cfg: Config) -> dict:
    """Ingest + features stores and an encoder checkpoint under ``root``; their paths."""
    root.mkdir(parents=True, exist_ok=True)
    ingest = write_ingest(root / "ingest.zarr", scenes, frames)
    model = {f"bev_layers.{k}": v for k, v in FrameBevLayers(cfg.model.context_channels).state_dict().items()}
    ckpt = root / "encoder.pt"
    save_checkpoint(ckpt, {"stage": "encoder", "model": model, "config": config_to_dict(cfg),
                           "fingerprint": ENCODER_FP, "complete": True})
    return {"ingest": ingest, "features": write_features(root / "features.zarr", ingest, cfg), "checkpoint": str(ckpt)}


# ----------------------------------------------------------------------------- measurements
def run_stage(inputs: dict, out: Path, frames: int, device: str, layout: str = "dense") -> dict:
    """One complete stage run; its report plus the wall time of this process."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    report = cv.run_costvolume(inputs["features"], inputs["ingest"], Path(inputs["checkpoint"]), frames, str(out),
                               cfg=Config(), run=StageRun("costvolume", quiet=True), mode="new", device=device,
                               layout=layout)
    return {**report, "total_wall_s": round(time.perf_counter() - t0, 3)}


def stage_figures(report: dict, frames: int) -> dict:
    """Samples/s, MB/s (stored and uncompressed), MB per sample and phases of a stage report."""
    raw = report["samples"] * cv.sample_bytes(frames, Config(), report["layout"])
    wall = report["wall_s"]
    return {"layout": report["layout"], "frames": frames, "samples": report["samples"],
            "samples_per_s": report["samples_per_s"], "stored_MB_per_s": round(report["bytes_stored"] / 1e6 / wall, 1),
            "uncompressed_MB_per_s": round(raw / 1e6 / wall, 1),
            "sample_MB": round(raw / report["samples"] / 1e6, 2),
            "stored_MB_per_sample": round(report["bytes_stored"] / report["samples"] / 1e6, 2),
            "compression_ratio": round(raw / report["bytes_stored"], 2), "wall_s": wall,
            "splat_plans": report["splat_plans"], "phases_s": report["phases_s"]}


def disk_speed(folder: Path, megabytes: int, repeats: int = 3) -> dict:
    """Sequential write MB/s of incompressible 8 MB blocks into ``folder``, buffered and with a final fsync
    (median of ``repeats`` alternating runs)."""
    block = np.random.default_rng(0).integers(0, 256, 8 << 20, dtype=np.uint8).tobytes()
    speeds: dict[str, list[float]] = {"buffered_MB_per_s": [], "fsync_MB_per_s": []}
    for _ in range(repeats):
        for name, values in speeds.items():
            path = folder / "disk-speed.bin"
            t0 = time.perf_counter()
            with open(path, "wb") as f:
                for _ in range(max(1, megabytes // 8)):
                    f.write(block)
                if name.startswith("fsync"):
                    f.flush()
                    os.fsync(f.fileno())
            values.append(megabytes / (time.perf_counter() - t0))
            path.unlink()
    return {k: round(statistics.median(v), 1) for k, v in speeds.items()}


def warp_cost(repeats: int, device: str) -> dict:
    """Median ms of assembling one sample (T warps, float16 volume on the host) for T = 16 and T = 1, and of a
    plain float16 copy of the T = 16 volume's slots (the bytes any assembly writes)."""
    grid, c = BevGrid(), Config().model.context_channels
    gen = torch.Generator().manual_seed(0)
    ring = deque(torch.randn(17, c, grid.ny, grid.nx, generator=gen).half().to(device).unbind(0), maxlen=17)
    motion = np.stack([make_transform([-2.2 * j, 0.1 * j, 0], yaw_to_quat(-0.04 * j)) for j in range(1, 17)])
    steps = {"T16_ms": lambda: assemble_volume(ring, 16, 16, motion, grid).cpu(),
             "T1_ms": lambda: assemble_volume(ring, 1, 1, motion[:1], grid).cpu(),
             "T16_copy_ms": lambda: torch.stack(list(ring)).cpu()}
    times: dict[str, list[float]] = {k: [] for k in steps}
    for _ in range(repeats + 1):
        for name, fn in steps.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    ms = {k: round(1e3 * statistics.median(v[1:]), 2) for k, v in times.items()}
    return {**ms, "ratio": round(ms["T16_ms"] / ms["T1_ms"], 2),
            "copy_floor_ratio": round(ms["T16_copy_ms"] / ms["T1_ms"], 2)}


CODECS = {"none": None, "zstd-1": zarr.codecs.ZstdCodec(level=1), "zstd-3": zarr.codecs.ZstdCodec(level=3),
          "zstd-9": zarr.codecs.ZstdCodec(level=9),
          "blosc-lz4-shuffle": zarr.codecs.BloscCodec(cname="lz4", clevel=5, shuffle="shuffle", typesize=2),
          "blosc-zstd-1-bitshuffle": zarr.codecs.BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle",
                                                            typesize=2)}


def codec_figures(sample: np.ndarray, folder: Path, repeats: int = 4) -> dict:
    """Per codec: compression ratio, write and read MB/s (medians, one chunk per sample) of ``sample``."""
    out = {}
    for name, codec in CODECS.items():
        group = zarr.open_group(str(folder / f"codec-{name}"), mode="w")
        arr = group.create_array("v", shape=(repeats, *sample.shape), dtype=sample.dtype,
                                 chunks=(1, *sample.shape), compressors=codec)
        write, read = [], []
        for i in range(repeats):
            t0 = time.perf_counter()
            arr[i] = sample
            write.append(time.perf_counter() - t0)
        for i in range(repeats):
            t0 = time.perf_counter()
            arr[i]
            read.append(time.perf_counter() - t0)
        mb = sample.nbytes / 1e6
        out[name] = {"ratio": round(sample.nbytes * repeats / arr.nbytes_stored(), 2),
                     "write_MB_per_s": round(mb / statistics.median(write), 1),
                     "read_MB_per_s": round(mb / statistics.median(read), 1)}
        shutil.rmtree(folder / f"codec-{name}")
    return out


def codec_sample(store: str | None, dense: Path) -> tuple[np.ndarray, str]:
    """One full-history sample: from a real history store (dense, or assembled from shared maps) or the bench's."""
    group = open_store(store or dense)
    history = np.asarray(group["history"][:])
    full = np.flatnonzero(history == history.max())
    row = int(full[len(full) // 2])
    return HistoryReader(group, BevGrid(**group.attrs["grid"])).volume(row).numpy(), str(store or "bench volumes")


def random_boxes(count: int, seed: int) -> dict:
    """GT boxes of one sample in the BEV frame (the dataset's dict) for a loss to train against."""
    rng = np.random.default_rng(seed)
    size = rng.uniform(1.5, 5.0, (count, 3)).astype(np.float32)
    return {"center": np.c_[rng.uniform(-40, 40, (count, 2)), np.zeros(count)].astype(np.float32),
            "size": size, "yaw": rng.uniform(-np.pi, np.pi, count).astype(np.float32),
            "velocity": rng.normal(0, 2, (count, 2)).astype(np.float32), "label": rng.integers(0, 10, count)}


def step_figures(shared_store: Path, batch: int, repeats: int) -> dict:
    """Seconds of a phase-2 step (bf16 autocast) on volumes read + assembled from the shared store (no map cache:
    every map decoded again) vs on the same samples' tensors already in memory (medians, interleaved), and their
    ratio."""
    group, cfg = open_store(shared_store), Config()
    cfg = dataclasses.replace(cfg, train_fusion=dataclasses.replace(cfg.train_fusion, precision="bfloat16"))
    reader, ages = HistoryReader(group, cfg.grid, cache_bytes=0), torch.from_numpy(np.asarray(group["ages"][:]))
    frames, rows = int(group.attrs["frames"]), np.flatnonzero(np.asarray(group["history"][:]) == group.attrs["frames"])
    boxes = [{k: torch.from_numpy(v) for k, v in random_boxes(20, i).items()} for i in range(batch)]
    model, plan = FusionDetector(cfg, frames).train(), train_plan(cfg.train_fusion)
    opt = make_optimizer(model, plan)

    def read(rs) -> dict:
        return {"volume": torch.stack([reader.volume(int(r)).float() for r in rs]), "ages": ages[rs], "boxes": boxes}

    picks = [np.roll(rows, -i * batch)[:batch] for i in range(repeats + 1)]  # the same samples for both
    memory = [read(p) for p in picks]
    steps = {"memory_s": lambda i: train_step(model, opt, memory[i], phase2_loss, plan),
             "compact_s": lambda i: train_step(model, opt, read(picks[i]), phase2_loss, plan)}
    times: dict[str, list[float]] = {k: [] for k in steps}
    for i in range(repeats + 1):
        for name, fn in steps.items():
            t0 = time.perf_counter()
            fn(i)
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v[1:]) for k, v in times.items()}
    return {"batch": batch, "precision": "bfloat16", **{k: round(v, 3) for k, v in med.items()},
            "ratio": round(med["compact_s"] / med["memory_s"], 3)}


def peak_rss_mb() -> float:
    """This process's RSS high-water mark (``VmHWM``; unlike ``ru_maxrss`` it is not inherited across exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1e3
    return peak_rss_bytes() / 1e6


def rss_child(root: Path, frames: int, device: str) -> None:
    """Subprocess body: run the stage on the inputs under ``root``, print peak RSS (MB) as JSON."""
    inputs = {"ingest": str(root / "ingest.zarr"), "features": str(root / "features.zarr"),
              "checkpoint": str(root / "encoder.pt")}
    base = peak_rss_mb()
    report = run_stage(inputs, root / "cv.zarr", frames, device)
    print(json.dumps({"peak_rss_mb": round(peak_rss_mb(), 1), "before_stage_mb": round(base, 1),
                      "samples": report["samples"]}))
    shutil.rmtree(root / "cv.zarr")


def rss_flatness(work: Path, scene_counts: tuple[int, ...], scene_frames: int, frames: int, device: str) -> dict:
    """Peak RSS of a fresh stage subprocess per scene count (inputs written here, outside the measured process)."""
    out = {}
    for scenes in scene_counts:
        root = work / f"rss-{scenes}"
        write_inputs(root, scenes, scene_frames, Config())
        cmd = [sys.executable, __file__, "--rss-child", str(root), "--frames", str(frames), "--device", device]
        out[f"{scenes}_scenes"] = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        shutil.rmtree(root)
    return out


def headline(result: dict) -> dict:
    """The issue's figures, flat: sizes per sample (stored), dense throughput, disk, warp and step ratios."""
    dense, shared = result["stage"]["dense"], result["stage"]["shared"]
    return {"dense_mb_per_sample": dense["stored_MB_per_sample"],
            "compact_mb_per_sample": shared["stored_MB_per_sample"],
            "compact_over_dense": round(shared["stored_MB_per_sample"] / dense["stored_MB_per_sample"], 4),
            "trainval_compact_gb": round(TRAINVAL_KEYFRAMES * shared["stored_MB_per_sample"] / 1e3, 1),
            "trainval_dense_gb": round(TRAINVAL_KEYFRAMES * dense["stored_MB_per_sample"] / 1e3, 1),
            "samples_per_s": dense["samples_per_s"], "compact_samples_per_s": shared["samples_per_s"],
            "stored_mb_s": dense["stored_MB_per_s"], "disk_write_mb_s": result["disk"]["buffered_MB_per_s"],
            "dense_write_over_disk": round(dense["stored_MB_per_s"] / result["disk"]["buffered_MB_per_s"], 3),
            "warp_t16_over_t1": result["warp"]["ratio"], "compact_step_over_memory": result["step"]["ratio"]}


TRAINVAL_KEYFRAMES = 34149   # nuScenes v1.0-trainval samples (28,130 train + 6,019 val)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--scenes", type=int, default=1)
    ap.add_argument("--scene-frames", type=int, default=20, help="keyframes per scene (> T: full histories)")
    ap.add_argument("--rss-frames", type=int, default=8, help="history frames T of the RSS runs")
    ap.add_argument("--rss-scenes", default="2,8", help="scene counts of the RSS runs (4 keyframes each)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--step-batch", type=int, default=2)
    ap.add_argument("--step-repeats", type=int, default=3)
    ap.add_argument("--codec-sample", default=None, help="history store to take the codecs' sample from")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--rss-child", type=Path, default=None, help=argparse.SUPPRESS)
    args = add_out(ap).parse_args()
    if args.rss_child:
        rss_child(args.rss_child, args.frames, args.device)
        return
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-costvolume-"))
    inputs = write_inputs(work / "inputs", args.scenes, args.scene_frames, Config())
    stage = {layout: stage_figures(run_stage(inputs, work / f"cv-{layout}.zarr", args.frames, args.device, layout),
                                   args.frames) for layout in ("dense", "shared")}
    sample, source = codec_sample(args.codec_sample, work / "cv-dense.zarr")
    result = {"device": args.device, "torch_threads": torch.get_num_threads(), "writers": WRITERS,
              "codec": str(CODEC), "load_avg_1min": os.getloadavg()[0], "stage": stage,
              "disk": disk_speed(work, 1024), "warp": warp_cost(args.repeats, args.device),
              "codecs": {"sample": source, "shape": list(sample.shape), **codec_figures(sample, work)},
              "step": step_figures(work / "cv-shared.zarr", args.step_batch, args.step_repeats)}
    shutil.rmtree(work / "cv-dense.zarr")
    shutil.rmtree(work / "cv-shared.zarr")
    result["rss"] = rss_flatness(work, tuple(int(x) for x in args.rss_scenes.split(",")), 4, args.rss_frames,
                                 args.device)
    result = {**headline(result), **result}
    emit(result, args.out, precision="bfloat16")
    if args.workdir is None:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
