"""``sfcli costvolume`` throughput, write speed, warp cost and memory, at paper sizes (prints JSON).

Inputs are written first under ``--workdir``: an ingest-layout store of ``--scenes`` scenes x ``--scene-frames``
keyframes (the nuScenes rig, ego driving 2.2 m per keyframe while turning), a features store of random context
(C = 80) and softmax depth (112 bins) at 16 x 44 for a 256 x 704 input, and an encoder checkpoint holding randomly
initialised per-frame BEV layers. Then:

- ``stage``: one full ``run_costvolume`` at ``--frames`` (samples/s, MB/s stored and uncompressed, phases);
- ``disk``: the raw sequential write speed of the same folder in the same run (incompressible 8 MB blocks,
  with and without a final fsync; the stage does not fsync);
- ``warp``: the per-sample cost of :func:`pipelines.stages.costvolume.assemble_volume` (warps + float16 cast) for T = 16
  vs T = 1 at 80 x 128 x 128, median over ``--repeats``, interleaved;
- ``rss``: peak RSS (VmHWM) of the stage in a fresh subprocess for 2 vs 8 scenes (should be flat; the first
  few samples still grow the allocator's per-thread arenas, so 2 scenes of 4 keyframes read a little lower).

    python benchmarks/bench_costvolume.py [--frames 16] [--scenes 1] [--scene-frames 20] [--device cpu]
"""
from __future__ import annotations

import argparse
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipelines.core.checkpoint import save_checkpoint  # noqa: E402
from pipelines.core.config import Config, config_to_dict  # noqa: E402
from pipelines.core.contract import StageRun, peak_rss_bytes  # noqa: E402
from pipelines.core.geometry import BevGrid, make_transform, yaw_to_quat  # noqa: E402
from pipelines.core.stores import create_store, empty, finalize, open_store, provenance, put  # noqa: E402
from pipelines.data.rig import rig_inputs  # noqa: E402
from pipelines.data.vocabulary import CAMERAS  # noqa: E402
from pipelines.model.bev import FrameBevLayers  # noqa: E402
from pipelines.stages import costvolume as cv  # noqa: E402

IMAGE, FEAT = (256, 704), (16, 44)
ENCODER_FP = "bench-encoder"


# ----------------------------------------------------------------------------- inputs
def rig() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intrinsics ``[6, 3, 3]``, sensor2ego ``[6, 4, 4]`` and the test-time ida ``[6, 3, 3]`` float32 at 256 x 704
    (:func:`pipelines.data.rig.rig_inputs`)."""
    k, s2e, ida = rig_inputs(IMAGE)
    return k, s2e, ida.astype(np.float32)


def write_ingest(out: Path, scenes: int, frames: int) -> str:
    """An ingest-layout store (only the columns costvolume reads), cameras synchronous with LIDAR_TOP."""
    n = scenes * frames
    k, s2e, _ = rig()
    frame = np.tile(np.arange(frames), scenes)
    yaw = 0.04 * frame + np.repeat(np.arange(scenes), frames)
    xy = np.stack([2.2 * frame * np.cos(yaw), 2.2 * frame * np.sin(yaw)], -1) + np.repeat(
        np.arange(scenes), frames)[:, None] * 1000.0
    ego = make_transform(np.concatenate([xy, np.zeros((n, 1))], -1), yaw_to_quat(yaw))
    g = create_store(out, "ingest", config_to_dict(Config()), {"dataset": {"bench": True}}, num_samples=n,
                     cameras=list(CAMERAS))
    cols = {"scene": np.repeat(np.arange(scenes), frames).astype(np.int32), "frame": frame.astype(np.int32),
            "scene_start": frame == 0, "prev": np.where(frame == 0, -1, np.arange(n) - 1).astype(np.int64),
            "timestamp": (10**15 + np.arange(n) * 500_000).astype(np.int64), "lidar_ego2global": ego,
            "cam_intrinsic": np.broadcast_to(k, (n, 6, 3, 3)), "cam2bev": np.broadcast_to(s2e, (n, 6, 4, 4)),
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
def run_stage(inputs: dict, out: Path, frames: int, device: str) -> dict:
    """One complete stage run; its report plus the wall time and peak RSS of this process."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    report = cv.run_costvolume(inputs["features"], inputs["ingest"], Path(inputs["checkpoint"]), frames, str(out),
                               cfg=Config(), run=StageRun("costvolume", quiet=True), mode="new", device=device)
    return {**report, "total_wall_s": round(time.perf_counter() - t0, 3)}


def stage_figures(report: dict, frames: int) -> dict:
    """Samples/s, MB/s (stored and uncompressed) and phases of a stage report."""
    grid, c = BevGrid(), Config().model.context_channels
    raw, wall = report["samples"] * (frames + 1) * c * grid.ny * grid.nx * 2, report["wall_s"]
    return {"frames": frames, "samples": report["samples"], "samples_per_s": report["samples_per_s"],
            "stored_MB_per_s": round(report["bytes_stored"] / 1e6 / wall, 1),
            "uncompressed_MB_per_s": round(raw / 1e6 / wall, 1), "sample_MB": round(raw / report["samples"] / 1e6, 1),
            "compression_ratio": round(raw / report["bytes_stored"], 2), "wall_s": wall, "phases_s": report["phases_s"]}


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
    """Median ms of assembling one sample (T warps + float16 copy to host) for T = 16 and T = 1."""
    grid, c = BevGrid(), Config().model.context_channels
    gen = torch.Generator().manual_seed(0)
    ring = deque(torch.randn(17, c, grid.ny, grid.nx, generator=gen).to(device).unbind(0), maxlen=17)
    motion = np.stack([make_transform([-2.2 * j, 0.1 * j, 0], yaw_to_quat(-0.04 * j)) for j in range(1, 17)])
    times: dict[int, list[float]] = {16: [], 1: []}
    for _ in range(repeats + 1):
        for frames in times:
            t0 = time.perf_counter()
            cv.assemble_volume(ring, frames, frames, motion[:frames], grid).to(torch.float16).cpu()
            times[frames].append(time.perf_counter() - t0)
    ms = {f"T{t}_ms": round(1e3 * statistics.median(v[1:]), 2) for t, v in times.items()}
    return {**ms, "ratio": round(ms["T16_ms"] / ms["T1_ms"], 2)}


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--scenes", type=int, default=1)
    ap.add_argument("--scene-frames", type=int, default=20, help="keyframes per scene (> T: full histories)")
    ap.add_argument("--rss-frames", type=int, default=8, help="history frames T of the RSS runs")
    ap.add_argument("--rss-scenes", default="2,8", help="scene counts of the RSS runs (4 keyframes each)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--rss-child", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rss_child:
        rss_child(args.rss_child, args.frames, args.device)
        return
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-costvolume-"))
    inputs = write_inputs(work / "inputs", args.scenes, args.scene_frames, Config())
    stage = stage_figures(run_stage(inputs, work / "cv.zarr", args.frames, args.device), args.frames)
    disk = disk_speed(work, 1024)
    shutil.rmtree(work / "cv.zarr")
    result = {"device": args.device, "torch_threads": torch.get_num_threads(), "load_avg_1min": os.getloadavg()[0],
              "stage": stage, "disk": disk, "warp": warp_cost(args.repeats, args.device),
              "rss": rss_flatness(work, tuple(int(x) for x in args.rss_scenes.split(",")), 4, args.rss_frames,
                                  args.device)}
    print(json.dumps(result, indent=2))
    if args.workdir is None:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
