"""The exported graphs run by ONNX Runtime against the torch runtime, on a trained pair: the same keyframes streamed by
both (``sfcli detect`` and ``sfcli detect --runtime onnx``, after ``sfcli export``), their metrics and the largest
box differences.

    python benchmarks/ablate_onnx.py --workdir W [--fusion F] [--out benchmarks/results/onnx-vs-torch.json]

``W`` is a demo work directory (``ingest.zarr``, ``encoder.pt``, ``fusion.pt``); the export and both detections are
written under ``W/onnx-vs-torch/``. Boxes are compared per keyframe: their count, and each ONNX box matched to the
nearest torch box of its class, the largest difference of each field; ``score_above`` repeats it for the boxes
scored above the decode threshold by a margin (where a rounding cannot move a box across it).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core.contract import StageRun
from pipelines.stages.detect import detect
from pipelines.stages.export import export

FIELDS = ("center", "size", "yaw", "velocity", "score")
MARGIN = 0.02  # score margin above the 0.1 threshold for the "clear" boxes


def run(workdir: Path, fusion: Path, out: Path) -> dict:
    """Export, then both detections; wall seconds and outputs of each."""
    runs, walls = {}, {}
    t = time.perf_counter()
    export(workdir / "encoder.pt", fusion, out / "onnx", overwrite=True, run=StageRun("export", True))
    walls["export"] = time.perf_counter() - t
    for runtime in ("torch", "onnx"):
        t = time.perf_counter()
        kw = {"runtime": "onnx", "model": out / "onnx"} if runtime == "onnx" else {}
        runs[runtime] = detect(str(workdir / "ingest.zarr"), None if kw else workdir / "encoder.pt",
                               None if kw else fusion, out / f"detect-{runtime}", device="cpu",
                               overwrite=True, run=StageRun(f"detect ({runtime})", True), **kw)
        walls[runtime] = time.perf_counter() - t
    return {"runs": runs, "walls": walls}


def box_differences(a: list[dict], b: list[dict], clear: float) -> dict:
    """Per keyframe, each box of ``a`` scored above ``clear`` matched to the nearest box of ``b`` of its class (the
    two runtimes may order boxes of near-equal scores differently); the largest difference of each field over the
    matched pairs, and the keyframes whose box counts differ."""
    worst = {f: 0.0 for f in FIELDS}
    changed = 0
    for x, y in zip(a, b):
        changed += int(len(x["score"]) != len(y["score"]))
        for i in np.flatnonzero(x["score"] > clear):
            same = np.flatnonzero(y["label"] == x["label"][i])
            if not len(same):
                continue
            j = same[np.argmin(np.linalg.norm(y["center"][same] - x["center"][i], axis=1))]
            for f in FIELDS:
                d = np.asarray(x[f][i]) - np.asarray(y[f][j])
                d = np.abs(np.angle(np.exp(1j * d)) if f == "yaw" else d)  # yaw: the wrapped angle
                worst[f] = max(worst[f], float(np.max(d)))
    return {"max_abs": worst, "frames_with_other_box_count": changed}


def frames_boxes(folder: Path) -> list[dict]:
    """Per keyframe, the boxes of ``results_nusc.json`` as arrays (decode order)."""
    results = json.loads((folder / "results_nusc.json").read_text())["results"]
    out = []
    for boxes in results.values():
        out.append({"center": np.array([b["translation"] for b in boxes]).reshape(-1, 3),
                    "size": np.array([b["size"] for b in boxes]).reshape(-1, 3),
                    "yaw": np.array([np.arctan2(2 * (b["rotation"][0] * b["rotation"][3]),
                                                1 - 2 * b["rotation"][3] ** 2) for b in boxes]),
                    "velocity": np.array([b["velocity"] for b in boxes]).reshape(-1, 2),
                    "score": np.array([b["detection_score"] for b in boxes]),
                    "label": np.array([b["detection_name"] for b in boxes])})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, required=True)
    p.add_argument("--fusion", type=Path, default=None, help="the phase-2 checkpoint (default WORKDIR/fusion.pt)")
    args = add_out(p).parse_args()
    folder = args.workdir / "onnx-vs-torch"
    fusion = args.fusion or args.workdir / "fusion.pt"
    done = run(args.workdir, fusion, folder)
    m = {r: done["runs"][r]["metrics"] for r in ("torch", "onnx")}
    torch_boxes, onnx_boxes = frames_boxes(folder / "detect-torch"), frames_boxes(folder / "detect-onnx")
    timing = {r: done["runs"][r]["timing"]["total_ms"] for r in ("torch", "onnx")}
    result = {"benchmark": "ablate_onnx", "workdir": str(args.workdir), "fusion": str(fusion),
              "torch": torch.__version__,
              "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
              "frames": len(torch_boxes), "history_frames": done["runs"]["onnx"]["timing"]["history_frames"],
              "metrics": {r: {k: m[r][k] for k in ("mean_ap", "nd_score")} for r in m},
              "delta": {k: abs(m["onnx"][k] - m["torch"][k]) for k in ("mean_ap", "nd_score")},
              "boxes": {"all": box_differences(onnx_boxes, torch_boxes, -1.0),
                        "score_above": {"threshold": 0.1 + MARGIN,
                                        **box_differences(onnx_boxes, torch_boxes, 0.1 + MARGIN)}},
              "latency_ms": timing, "wall_s": {k: round(v, 1) for k, v in done["walls"].items()}}
    emit(result, args.out, precision="float32")


if __name__ == "__main__":
    main()
