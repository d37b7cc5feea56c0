"""``sfcli-runtime detect --model DIR --ingest STORE --out OUT``: walk a split's scenes frame by frame, as
``sfcli detect`` does, and write ``results_nusc.json`` (nuScenes submission form) and ``timing.json``.

Everything is written into ``OUT.partial`` and renamed onto ``OUT`` once complete, so a killed run leaves nothing
that looks complete. Bad input is refused in one line (``error: ...``, exit 2).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from sfcli_runtime.decode import submission_records
from sfcli_runtime.ingest import MISSING, IngestSource, drop_warning
from sfcli_runtime.loop import PHASE_NOTES, PHASES, Runtime
from sfcli_runtime.model import OPTIMISATION, Refused
from sfcli_runtime.timing import timing_report

META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sfcli-runtime", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("detect", help="detect over a split of an ingest store, frame by frame")
    d.add_argument("--model", required=True, type=Path, help="a folder written by `sfcli export`")
    d.add_argument("--ingest", required=True, help="an `sfcli ingest` store")
    d.add_argument("--out", required=True, type=Path, help="output folder (results_nusc.json, timing.json)")
    d.add_argument("--split", default=None, help="the split to walk (default: the store's *val split)")
    d.add_argument("--images-root", default=None, help="read images under this root instead of the ingest's")
    d.add_argument("--missing-camera", choices=MISSING, default="fail",
                   help="an unreadable image: stop (fail) or detect the frame without that camera (skip)")
    d.add_argument("--threads", type=int, default=1, help="ONNX Runtime intra-op threads")
    d.add_argument("--optimisation", choices=tuple(OPTIMISATION), default="all", help="ONNX Runtime graph level")
    d.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def walk(runtime: Runtime, source: IngestSource, scenes: list, *, quiet: bool) -> tuple[dict, list[dict]]:
    """Every scene's frames in order -> submission results by sample token, per-frame phase times."""
    results, times, n, done = {}, [], sum(len(s) for s in scenes), 0
    for rows in scenes:
        runtime.reset()
        for row in rows:
            seen = len(source.dropped)
            frame, read_ms = source.timed_frame(int(row))
            det = runtime.step(frame)
            det.ms["images"] += read_ms  # reading the files counts, as in sfcli detect
            for drop in source.dropped[seen:]:
                print(f"warning: {drop_warning(drop)}", file=sys.stderr)
            token = source.token(int(row))
            results[token] = submission_records(det.boxes, source.columns["lidar_ego2global"][row], token,
                                                runtime.settings.decode.classes, runtime.settings.attributes)
            times.append(det.ms)
            done += 1
            if not quiet and (done == n or done % max(n // 20, 1) == 0):
                print(f"detect: {done}/{n} frames", file=sys.stderr)
    return results, times


def detect(args: argparse.Namespace) -> dict:
    """The ``detect`` command; returns the timing report."""
    out, partial = Path(args.out), Path(f"{args.out}.partial")
    if out.exists() and not args.overwrite:
        raise Refused(f"--out {out}: exists; pass --overwrite to replace it")
    runtime = Runtime(args.model, threads=args.threads, optimisation=args.optimisation)
    source = IngestSource(args.ingest, cameras=runtime.settings.cameras, images_root=args.images_root,
                          missing=args.missing_camera)
    scenes = source.split_scenes(args.split)
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    results, times = walk(runtime, source, scenes, quiet=args.quiet)
    timing = timing_report(times, phases=PHASES, frames=runtime.frames, device="cpu", runtime="sfcli-runtime",
                           notes=PHASE_NOTES)
    timing.update({"threads": args.threads, "missing_camera": args.missing_camera, "dropped_images": source.dropped})
    (partial / "results_nusc.json").write_text(json.dumps({"meta": META, "results": results}))
    (partial / "timing.json").write_text(json.dumps(timing, indent=2))
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)
    return timing


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    try:
        timing = detect(args)
    except Refused as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    if not args.quiet:
        print(f"{timing['frames']} frames, median {timing['total_ms']['median']:.1f} ms/frame "
              f"({timing['fps']:.2f} FPS), {len(timing['dropped_images'])} images dropped -> {args.out}")
