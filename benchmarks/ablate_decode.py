"""What the reference's decoding does to a trained detector's held-out metrics: one phase-2 checkpoint's head maps,
computed once, decoded with the reference's ``[decode]`` (the default) and with each of its rules undone in turn,
then the project's earlier decoding (every rule undone), scored on the same split.

    python benchmarks/ablate_decode.py --costvolume W/costvolume-16.zarr --ingest W/ingest.zarr \\
        --fusion W/fusion.pt [--out benchmarks/results/decode-ablation.json]

Rules (issue 19, row 3): no 3x3 max-pool peak filter (``max_pool``), Scale-NMS factors per class (``nms_scale``),
IoU 0.5 for the pedestrian / traffic-cone task (``nms_iou``).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core import stores
from pipelines.core.config import DecodeConfig, config_to_dict
from pipelines.core.vocabulary import TASK_GROUPS
from pipelines.data.history_store import VolumeDataset, collate_volumes
from pipelines.data.splits import split_rows
from pipelines.evaluation.decode import decode
from pipelines.evaluation.heldout import DEFAULT_SPLIT_SUFFIX, HeldOutSplit
from pipelines.model.checkpoints import load_fusion

REFERENCE = DecodeConfig()
UNDONE = {"max_pool": True, "nms_scale": tuple((1.0,) * len(t) for t in TASK_GROUPS), "nms_iou": (0.2,) * 6}
VARIANTS = {"reference": {}, **{f"without {k}": {k: v} for k, v in UNDONE.items()}, "before (all undone)": UNDONE}


@torch.no_grad()
def head_maps(model: torch.nn.Module, ds: VolumeDataset, batch: int) -> list[list[dict[str, torch.Tensor]]]:
    """The head's maps of every row of ``ds``, in batches."""
    out = []
    for s in range(0, len(ds), batch):
        b = collate_volumes([ds[(i, 0)] for i in range(s, min(s + batch, len(ds)))])
        out.append(model({"volume": b["volume"], "ages": b["ages"]}))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--costvolume", required=True)
    p.add_argument("--ingest", required=True)
    p.add_argument("--fusion", type=Path, required=True, help="the phase-2 checkpoint")
    p.add_argument("--split", default=None)
    args = add_out(p).parse_args()
    _, model = load_fusion(args.fusion, torch.device("cpu"))
    ingest = stores.open_store(args.ingest)
    held = HeldOutSplit(ingest, args.split)
    rows = split_rows(ingest, held.name, DEFAULT_SPLIT_SUFFIX)
    maps = head_maps(model, VolumeDataset(args.costvolume, args.ingest, rows, model.cfg, train=False), 4)
    rows_out = {}
    for name, change in VARIANTS.items():
        cfg = dataclasses.replace(REFERENCE, **change)
        preds = [{k: v.numpy() for k, v in d.items()} for m in maps for d in decode(m, model.grid, cfg)]
        scores = held.scores(preds)
        rows_out[name] = {k: round(float(v), 4) for k, v in scores.items()} | {
            "boxes_per_sample": round(sum(len(d["score"]) for d in preds) / len(preds), 1)}
        print(name, rows_out[name], file=sys.stderr)
    emit({"benchmark": "ablate_decode", "fusion": str(args.fusion), "split": held.name,
          "samples": len(rows), "reference": config_to_dict(REFERENCE), "variants": rows_out}, args.out,
         precision="float32")


if __name__ == "__main__":
    main()
