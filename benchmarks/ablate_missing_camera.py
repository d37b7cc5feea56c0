"""What a dropped camera costs: ``sfcli detect --runtime onnx --missing-camera skip`` on the demo's held-out split
with no image dropped, with one camera's image unreadable on a seeded fraction of the keyframes, and with
CAM_FRONT unreadable on every keyframe; the metrics of each against no drop.

Unreadable images are real files cut to their first 64 bytes in a linked copy of the images root (``--images-root``),
the way a truncated JPEG reaches a deployed loop.

    python benchmarks/ablate_missing_camera.py --workdir W [--fraction 0.1] [--seed 0] [--out JSON]
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from common import add_out, cpu_name, emit  # (benchmarks/, the script's folder)

from pipelines.core import stores
from pipelines.core.contract import StageRun
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.reader import IngestReader
from pipelines.stages.detect import detect, walked_scenes
from pipelines.stages.export import export

KEYS = ("mAP", "NDS", "mATE", "mAOE")


def figures(summary: dict) -> dict[str, float]:
    """mAP, NDS, mATE and mAOE of a ``metrics_summary.json``."""
    tp = summary["tp_errors"]
    return dict(zip(KEYS, (round(summary["mean_ap"], 4), round(summary["nd_score"], 4), round(tp["trans_err"], 4),
                           round(tp["orient_err"], 4))))


def unreadable_copy(root: Path, paths: np.ndarray, drops: list[tuple[int, int]], out: Path) -> Path:
    """``root`` as links under ``out``, the images of ``drops`` ((row, camera) pairs) cut to 64 bytes."""
    shutil.copytree(root, out, copy_function=os.symlink)
    for row, camera in drops:
        target = out / str(paths[row, camera])
        data = target.read_bytes()[:64]
        target.unlink()
        target.write_bytes(data)
    return out


def drop_plans(rows: np.ndarray, fraction: float, seed: int) -> dict[str, list[tuple[int, int]]]:
    """No drop; one random camera on a seeded ``fraction`` of ``rows``; CAM_FRONT on every row."""
    rng = np.random.default_rng(seed)
    picked = rng.choice(rows, size=int(round(fraction * len(rows))), replace=False)
    return {"none": [], f"one camera on {fraction:.0%} of frames": [(int(r), int(rng.integers(len(CAMERAS))))
                                                                  for r in sorted(picked)],
            "CAM_FRONT on every frame": [(int(r), CAMERAS.index("CAM_FRONT")) for r in rows]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, required=True, help="a demo work directory (ingest, encoder, fusion)")
    p.add_argument("--fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    args = add_out(p).parse_args()
    ingest = str(args.workdir / "ingest.zarr")
    store = stores.open_store(ingest)
    rows = np.concatenate(walked_scenes(store, ingest, None, None))
    paths = IngestReader(ingest).column("image_path")
    results = {}
    with tempfile.TemporaryDirectory(prefix="ablate-missing-") as tmp:
        model = Path(tmp) / "model"
        export(args.workdir / "encoder.pt", args.workdir / "fusion.pt", model, run=StageRun("export", True))
        for k, (name, drops) in enumerate(drop_plans(rows, args.fraction, args.seed).items()):
            images = unreadable_copy(Path(store.attrs["dataroot"]), paths, drops, Path(tmp) / f"images-{k}")
            out = detect(ingest, None, None, Path(tmp) / f"detect-{k}", runtime="onnx", model=model,
                         dataroot=str(images), missing_camera="skip", run=StageRun(f"detect ({name})", True))
            results[name] = {"dropped_images": len(out["timing"]["dropped_images"]), **figures(out["metrics"])}
    base = results["none"]
    deltas = {name: {key: round(r[key] - base[key], 4) for key in KEYS} for name, r in results.items()}
    emit({"benchmark": "ablate_missing_camera", "device_name": cpu_name(), "workdir": str(args.workdir),
          "keyframes": len(rows), "fraction": args.fraction, "seed": args.seed, "runtime": "onnx (sfcli-runtime)",
          "results": results, "against_no_drop": deltas}, args.out, precision="float32")


if __name__ == "__main__":
    main()
