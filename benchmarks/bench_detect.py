"""Streaming detection latency with long-term history (T = 16) against none (T = 0), side by side in one run.

The paper's claim: long-term fusion costs almost nothing (17.6 -> 15.9 FPS, 1.11x per frame). Two
:class:`pipelines.stages.detect.StreamingDetector` share the encoder checkpoint and walk the same keyframes, one
frame each in turn (their order swapped every frame), each doing its whole per-frame work: images, encoder +
stereo, lift, history warp, head, decode. Reported per detector: median / p90 ms per phase and in total (the first
frame of each pass, which builds the splat plan, left out), FPS, and ``t16_over_t0``, the ratio of the median
per-frame latencies.

With ``--onnx`` the T = 16 pair is also exported (``sfcli export``'s code, into a temporary folder) and its graphs,
run by ONNX Runtime on the CPU with the same thread count (``sfcli detect --runtime onnx``), walk the same frames
in the same rotation: ``onnx_over_torch`` is the ratio of its median per-frame latency to the torch runtime's.

Heads: trained phase-2 checkpoints (``--fusion T0.pt T16.pt``), or with ``--random-heads`` random-initialised
``FusionDetector`` s of the encoder's config for ``--frames`` (the latency does not depend on the weights).

    python benchmarks/bench_detect.py --ingest /tmp/abl/w/ingest.zarr --encoder /tmp/abl/w/encoder.pt \\
        --fusion /tmp/abl/w/ablation/fusion-T0-seed0.pt /tmp/abl/w/ablation/fusion-T16-seed0.pt [--device cuda] [--onnx]
        [--out JSON]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from common import add_out, cpu_name, emit  # (benchmarks/, the script's folder)

from pipelines.core import stores
from pipelines.core.checkpoint import save_checkpoint
from pipelines.core.config import (
    config_from_dict,
    config_to_dict,
    load_config,
    stored_config,
)
from pipelines.data.reader import IngestReader
from pipelines.inference.export import Sources, export_model
from pipelines.inference.onnx_runtime import build_onnx_detector
from pipelines.inference.streaming import PHASES, StreamingLoop, build_detector, timing_report
from pipelines.model.checkpoints import load_encoder_checkpoint
from pipelines.model.encoder import EncoderModel
from pipelines.model.fusion import FusionDetector
from pipelines.stages.common import pick_device
from pipelines.stages.detect import walked_scenes

PAPER = {"fps_t0": 17.6, "fps_t16": 15.9, "t16_over_t0": round(17.6 / 15.9, 3)}


def random_head(checkpoint: Path, frames: int, seed: int = 0) -> FusionDetector:
    """A random-initialised phase-2 model of the encoder checkpoint's config for T = ``frames``."""
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    torch.manual_seed(seed)
    return FusionDetector(config_from_dict(ckpt["config"], "encoder config"), frames).eval()


def random_encoder(config: Path, out: Path, seed: int = 0) -> Path:
    """A random-initialised phase-1 checkpoint of ``config`` at ``out`` (``--config``: e.g. the paper's sizes)."""
    cfg = load_config(config)
    torch.manual_seed(seed)
    save_checkpoint(out, {"stage": "encoder", "complete": True, "config": config_to_dict(cfg),
                          "model": EncoderModel(cfg).state_dict(), "fingerprint": "random", "upstream": {}})
    return out


def detectors(args: argparse.Namespace, device: torch.device, tmp: Path) -> dict[str, StreamingLoop]:
    """``T<frames>`` -> torch detector, from ``--fusion`` or ``--random-heads``; with ``--onnx`` also
    ``T<frames> onnx``, the longest-history pair exported into ``tmp`` and run by ONNX Runtime."""
    heads = [random_head(args.encoder, t) for t in args.frames] if args.random_heads else args.fusion
    made = {f"T{d.frames}": d for d in (build_detector(args.encoder, h, device) for h in heads)}
    if args.onnx:
        longest = max(made.values(), key=lambda d: d.frames)
        (tmp / "onnx").mkdir()
        cfg = stored_config(load_encoder_checkpoint(args.encoder)["config"])
        export_model(longest, tmp / "onnx", cfg=cfg, sources=Sources(str(args.encoder), "-", "-", "-"))
        for module in (longest.encoder, longest.lifter.layers, longest.fusion):  # the export ran them on the CPU
            module.to(device)
        made[f"T{longest.frames} onnx"] = build_onnx_detector(tmp / "onnx", args.ingest,
                                                              threads=torch.get_num_threads())
    return made


def exported(folder: Path) -> dict:
    """The export's graph sizes (bytes) and its largest ONNX Runtime vs torch difference on its example inputs."""
    manifest = json.loads((folder / "manifest.json").read_text())
    return {"onnx_graph_bytes": {name: (folder / g["file"]).stat().st_size for name, g in manifest["graphs"].items()},
            "onnx_verified_max_abs_difference": manifest["verified_max_abs_difference"]}


def rows_to_walk(ingest: str, split: str | None, max_frames: int) -> list[np.ndarray]:
    """The split's scenes, cut to ``max_frames`` keyframes in all (whole scenes first, then part of the next)."""
    scenes, left = [], max_frames
    for rows in walked_scenes(stores.open_store(ingest), ingest, split, None):
        if left <= 0:
            break
        scenes.append(rows[:left])
        left -= len(scenes[-1])
    return scenes


def interleaved(dets: dict[str, StreamingLoop], reader: IngestReader, scenes: list[np.ndarray],
                passes: int) -> dict[str, list[dict[str, float]]]:
    """Per detector the per-frame phase times (ms); each pass walks every scene, detectors alternating first."""
    times: dict[str, list[dict[str, float]]] = {t: [] for t in dets}
    order = list(dets)
    for p in range(passes):
        for rows in scenes:
            for d in dets.values():
                d.reset()
            for k, row in enumerate(rows):
                for t in (order if k % 2 == 0 else order[::-1]):
                    times[t].append(dets[t].step(reader, int(row))[0].ms)
            print(f"pass {p + 1}/{passes}: scene of {len(rows)} frames: " + ", ".join(
                f"{t} {np.median([sum(m.values()) for m in times[t]]):.0f} ms" for t in order), file=sys.stderr)
    return times


def summary(times: dict[str, list[dict[str, float]]], dets: dict[str, StreamingLoop], device: torch.device,
            scene_lengths: list[int]) -> dict:
    """Per-detector timing reports (warm-up = the first frame of each pass), the T16 / T0 ratios of the torch
    runtime and, with an ONNX detector, its ratio to the torch one of the same T."""
    per_pass = sum(scene_lengths)
    reports = {}
    for t, ms in times.items():
        warm = {i for i in range(0, len(ms), per_pass)}
        kept = [m for i, m in enumerate(ms) if i not in warm]
        runtime = "onnx" if t.endswith("onnx") else "torch"
        rep = timing_report(kept, frames=dets[t].frames, device=device, runtime=runtime, phases=dets[t].phases,
                            warmup=0)
        rep.pop("per_frame_ms")
        rep["warmup_frames"] = len(warm)
        reports[t] = rep
    torch_t = sorted(dets[t].frames for t in dets if not t.endswith("onnx"))
    lo, hi = torch_t[0], torch_t[-1]
    out = {"reports": reports, **ratios(reports[f"T{hi}"], reports[f"T{lo}"], f"t{hi}_over_t{lo}")}
    if f"T{hi} onnx" in reports:
        out.update(ratios(reports[f"T{hi} onnx"], reports[f"T{hi}"], "onnx_over_torch", parts=PARTS))
    return out


# The runtimes time their phases differently; compared part by part: phases of (torch, onnx).
PARTS = {"images": (("images",), ("images",)),
         "encoder, stereo, splat, BEV layers + host geometry": (("encoder + stereo", "lift"), ("host", "frame graph")),
         "history warp, fusion, BEV encoder, head": (("history warp", "head"), ("fusion graph",)),
         "decode": (("decode",), ("decode",))}


def ratios(b: dict, a: dict, name: str, *, parts: dict | None = None) -> dict:
    """Median (and mean) per-frame latency of report ``b`` over ``a``, per phase (``parts``: per part, the sums of
    each runtime's phases), and the extra milliseconds."""
    median = lambda r, phases: sum(r["phases_ms"][p]["median"] for p in phases)  # noqa: E731
    parts = parts or {p: ((p,), (p,)) for p in PHASES}
    per_part = {k: round(median(b, nb) / max(median(a, na), 1e-9), 3) for k, (na, nb) in parts.items()}
    return {name: round(b["total_ms"]["median"] / a["total_ms"]["median"], 4),
            f"{name}_mean": round(b["total_ms"]["mean"] / a["total_ms"]["mean"], 4),
            f"{name}_phase_ratio_median": per_part,
            f"{name}_extra_ms_median": round(b["total_ms"]["median"] - a["total_ms"]["median"], 3)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ingest", default="/tmp/abl/w/ingest.zarr")
    p.add_argument("--encoder", type=Path, default=Path("/tmp/abl/w/encoder.pt"), help="the phase-1 checkpoint")
    p.add_argument("--fusion", type=Path, nargs=2, default=[Path("/tmp/abl/w/ablation/fusion-T0-seed0.pt"),
                                                            Path("/tmp/abl/w/ablation/fusion-T16-seed0.pt")])
    p.add_argument("--random-heads", action="store_true", help="random-initialised heads for --frames instead")
    p.add_argument("--config", type=Path, default=None, help="a random encoder and random heads of this config "
                   "(e.g. configs/nuscenes-r50.toml, the paper's sizes) instead of --encoder / --fusion")
    p.add_argument("--frames", type=int, nargs=2, default=[0, 16])
    p.add_argument("--split", default=None)
    p.add_argument("--max-frames", type=int, default=40)
    p.add_argument("--passes", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--onnx", action="store_true", help="also the longest-history pair exported to ONNX and run by "
                   "ONNX Runtime (needs the export extra)")
    args = add_out(p).parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    with tempfile.TemporaryDirectory(prefix="bench-detect-") as tmp:
        if args.config is not None:  # everything random, at the config's sizes
            args.encoder, args.random_heads = random_encoder(args.config, Path(tmp) / "encoder.pt"), True
        dets = detectors(args, device, Path(tmp))
        scenes = rows_to_walk(args.ingest, args.split, args.max_frames)
        times = interleaved(dets, IngestReader(args.ingest), scenes, args.passes)
        export = exported(Path(tmp) / "onnx") if args.onnx else {}
    cfg = next(d for d in dets.values() if hasattr(d, "fusion")).fusion.cfg
    result = {"benchmark": "bench_detect", "device": str(device),
              "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name(),
              "threads": torch.get_num_threads(), "torch": torch.__version__,
              "ingest": args.ingest, "encoder": "random" if args.config else str(args.encoder),
              "config": str(args.config) if args.config else "of the encoder checkpoint",
              "heads": "random" if args.random_heads else [str(h) for h in args.fusion],
              "image_size": list(cfg.data.image_size), "grid": [cfg.grid.ny, cfg.grid.nx],
              "context_channels": cfg.model.context_channels, "frames_per_pass": int(sum(len(r) for r in scenes)),
              "passes": args.passes, **summary(times, dets, device, [len(r) for r in scenes]), **export,
              "paper": PAPER}
    emit(result, args.out, precision="float32")


if __name__ == "__main__":
    main()
