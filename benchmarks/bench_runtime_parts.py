"""Where a frame's time goes, part by part, in the torch runtime and in the torch-free ONNX runtime, on the same
keyframes in one run: image encoder (backbone, neck, depth net), stereo (matching features, hypotheses,
correlation, cost head), lift + splat (with the per-frame BEV layers), history warp, fusion + BEV encoder + head,
host (images, the runtime's numpy geometry) and decode.

The torch parts are timed by wrapping the modules' calls (``forward``, the stereo's ``features``); the ONNX ones
from ONNX Runtime's per-node profile, each node given to a part by the module it was exported from (its
``namespace``); the host's and the decode's from the runtime's own phases. Profiling slows the graphs a little:
compare the parts' shares, and take whole-frame latency from ``bench_detect.py``.

    python benchmarks/bench_runtime_parts.py --workdir W [--frames 24] [--threads 1] [--out JSON]
"""
from __future__ import annotations

import argparse
import collections
import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import torch
from common import add_out, cpu_name, emit  # (benchmarks/, the script's folder)

from pipelines.core.contract import StageRun
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.reader import IngestReader
from pipelines.inference.streaming import build_detector
from pipelines.stages.export import export
from sfcli_runtime import Runtime
from sfcli_runtime.ingest import IngestSource

SUFFIXES = re.compile(r"(_nchwc|_token_\d+|_output_\d+)+$")  # what ONNX Runtime appends to a rewritten node's name

PARTS = ("image encoder", "stereo", "lift + splat", "history warp", "fusion, BEV encoder, head", "host", "decode",
         "layout reorders")  # the last: ONNX Runtime's own NCHWc conversions, between the exported nodes
# ONNX node namespace (the exporting module) -> part; the first match wins, the rest of a graph is its own part
NODE_PARTS = {"frame": (("/encoder.stereo", "stereo"), ("/stereo", "stereo"), ("/encoder.", "image encoder"),
                        ("", "lift + splat")),
              "fusion": (("/fusion/", "fusion, BEV encoder, head"), ("", "history warp"))}


def timed(ms: collections.Counter, part: str, fn):
    """``fn`` adding its wall milliseconds to ``ms[part]``."""
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        ms[part] += 1e3 * (time.perf_counter() - t)
        return out
    return wrapper


def torch_parts(workdir: Path, rows: list[int]) -> list[dict[str, float]]:
    """Per frame the torch runtime's milliseconds per part (its modules' calls wrapped)."""
    det = build_detector(workdir / "encoder.pt", workdir / "fusion.pt", torch.device("cpu"))
    enc, ms = det.encoder, collections.Counter()
    for module in (enc.backbone, enc.neck, enc.depthnet):
        module.forward = timed(ms, "image encoder", module.forward)
    enc.stereo.features = timed(ms, "stereo", enc.stereo.features)
    enc.stereo.forward = timed(ms, "stereo", enc.stereo.forward)
    det.lift = timed(ms, "lift + splat", det.lift)
    det.remember = timed(ms, "history warp", det.remember)
    det.fusion.forward = timed(ms, "fusion, BEV encoder, head", det.fusion.forward)
    reader, out = IngestReader(str(workdir / "ingest.zarr")), []
    for row in rows:
        ms.clear()
        result, _ = det.step(reader, row)
        out.append({**ms, "host": result.ms["images"], "decode": result.ms["decode"]})
    return out


def onnx_parts(model: Path, ingest: str, rows: list[int], threads: int) -> list[dict[str, float]]:
    """Per frame the ONNX runtime's milliseconds per part: its graphs profiled node by node, its host phases."""
    runtime = Runtime(model, threads=threads, profile=True)
    source = IngestSource(ingest, cameras=runtime.settings.cameras)
    host = []
    for r in rows:
        frame, read_ms = source.timed_frame(r)
        host.append({**(ms := runtime.step(frame).ms), "images": ms["images"] + read_ms})
    nodes = {name: node_parts(model / f"{name}.onnx", NODE_PARTS[name]) for name in NODE_PARTS}
    per_frame = [collections.Counter() for _ in rows]
    for name, session in (("frame", runtime.model.frame), ("fusion", runtime.model.fusion)):
        for k, run in enumerate(profiled_runs(session.end_profiling())):
            for node, us in run.items():
                per_frame[k][nodes[name].get(SUFFIXES.sub("", node), "layout reorders")] += us / 1e3
    return [{**c, "host": h["images"] + h["host"], "decode": h["decode"]} for c, h in zip(per_frame, host)]


def node_parts(path: Path, rules: tuple[tuple[str, str], ...]) -> dict[str, str]:
    """Node name and its outputs' names (ONNX Runtime names the nodes it rewrites after them) -> part, from each
    node's ``namespace`` metadata (the module path it was exported from)."""
    out = {}
    for node in onnx.load(str(path)).graph.node:
        space = next((p.value for p in node.metadata_props if p.key == "namespace"), "")
        path_only = "/".join(s.split(":")[0].strip() for s in space.split("/"))
        part = next(part for prefix, part in rules if prefix in path_only)
        out.update({name: part for name in (node.name, *node.output)})
    return out


def profiled_runs(path: str) -> list[dict[str, float]]:
    """ONNX Runtime's profile -> per run, microseconds per node."""
    runs, current = [], None
    events = json.loads(Path(path).read_text())
    Path(path).unlink()
    for event in events:
        if event.get("name") == "model_run":
            runs.append(current or {})
            current = None
        elif event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            current = current or {}
            name = event["name"].removesuffix("_kernel_time")
            current[name] = current.get(name, 0.0) + event["dur"]
    return runs


def medians(per_frame: list[dict[str, float]]) -> dict[str, float]:
    return {p: round(float(np.median([f.get(p, 0.0) for f in per_frame])), 3) for p in PARTS}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, required=True, help="a demo work directory (ingest, encoder, fusion)")
    p.add_argument("--frames", type=int, default=24, help="keyframes of the val split's first scenes")
    p.add_argument("--threads", type=int, default=1)
    args = add_out(p).parse_args()
    torch.set_num_threads(args.threads)
    ingest = str(args.workdir / "ingest.zarr")
    rows = [int(r) for s in IngestSource(ingest, cameras=CAMERAS).split_scenes(None) for r in s]
    rows = rows[:args.frames]
    with tempfile.TemporaryDirectory(prefix="bench-parts-") as tmp:
        model = Path(tmp) / "model"
        export(args.workdir / "encoder.pt", args.workdir / "fusion.pt", model, run=StageRun("export", True))
        ours, theirs = onnx_parts(model, ingest, rows, args.threads), torch_parts(args.workdir, rows)
    warm = slice(1, None)  # the first frame builds the plans and allocates
    torch_ms, onnx_ms = medians(theirs[warm]), medians(ours[warm])
    emit({"benchmark": "bench_runtime_parts", "device_name": cpu_name(), "threads": args.threads,
          "frames": len(rows) - 1, "torch_ms": torch_ms, "onnx_ms": onnx_ms,
          "onnx_over_torch": {p: round(onnx_ms[p] / torch_ms[p], 3) if torch_ms[p] else None for p in PARTS},
          "torch_total_ms": round(sum(torch_ms.values()), 3), "onnx_total_ms": round(sum(onnx_ms.values()), 3)},
         args.out, precision="float32")


if __name__ == "__main__":
    main()
