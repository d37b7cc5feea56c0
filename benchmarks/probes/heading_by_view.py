"""Which heading a phase-1 detector gives a class, by where the box is and which end the ego sees of it
(``pipelines.evaluation.heading.end_views``), for one or more encoder checkpoints (finished, or ``.resume`` states
copied during a run) on the same held-out split.

    python benchmarks/probes/heading_by_view.py --ingest W/ingest.zarr --encoder W/encoder.pt [more.pt ...] \\
        [--classes car truck bus] [--out OUT.json]

A detector that reads a vehicle's ends is right in every cell. One that gives the class a single heading in the
ego's frame is right in two cells and flipped in the other two (docs/experiments/heading.md).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: common
from common import add_out, emit  # noqa: E402

from pipelines.core import stores  # noqa: E402
from pipelines.core.checkpoint import load_checkpoint  # noqa: E402
from pipelines.core.geometry import yaw_of_matrix  # noqa: E402
from pipelines.data.pairs import PairDataset  # noqa: E402
from pipelines.data.reader import IngestReader  # noqa: E402
from pipelines.evaluation.heading import end_views  # noqa: E402
from pipelines.evaluation.heldout import HeldOutSplit, devkit_box_order, predict_frames, predictions_to_boxes  # noqa: E402
from pipelines.evaluation.metrics import DetectionConfig, filtered, score_detections  # noqa: E402
from pipelines.model.checkpoints import encoder_model  # noqa: E402
from pipelines.model.encoder import STRIDE  # noqa: E402


def checkpoint_views(path: Path, split: HeldOutSplit, ingest_url: str, classes: list[str]) -> dict:
    """The held-out mAOE and the end-view cells of each class for one phase-1 checkpoint (a finished one or a
    ``.resume`` state: a point of the curve)."""
    ckpt = load_checkpoint(path)
    if ckpt.get("stage") != "encoder":
        sys.exit(f"{path}: a {ckpt.get('stage')!r} checkpoint, not a phase-1 encoder")
    cfg, model = encoder_model(ckpt)
    ds = PairDataset(IngestReader(ingest_url), split.rows, cfg.data, STRIDE, train=False)
    pred = devkit_box_order(predictions_to_boxes(predict_frames(model, ds, 2, torch.device("cpu")), split.ingest,
                                                 split.rows), split.name)
    dc = DetectionConfig.cvpr_2019()
    metrics, _ = score_detections(split.gt, split.racks, pred, split.ego, dc)
    gt, pr = filtered(split.gt, split.racks, pred, split.ego, dc)
    e2g = np.asarray(split.ingest["samples/lidar_ego2global"].oindex[split.rows], dtype=np.float64)  # S x 4 x 4
    yaws = yaw_of_matrix(e2g[:, :3, :3])
    return {"checkpoint": str(path), "step": ckpt.get("step"), "mean_ap": metrics.mean_ap,
            "orient_err": metrics.tp_errors["orient_err"],
            "classes": {c: end_views(gt, pr, c, dist_th=dc.dist_th_tp, ego_translations=split.ego, ego_yaws=yaws)
                        for c in classes}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ingest", required=True)
    ap.add_argument("--encoder", type=Path, nargs="+", required=True, help="phase-1 checkpoints (or .resume states)")
    ap.add_argument("--classes", nargs="+", default=["car", "truck", "bus"])
    ap.add_argument("--split")
    args = add_out(ap).parse_args()
    split = HeldOutSplit(stores.open_store(args.ingest), args.split)
    emit({"ingest": args.ingest, "split": split.name,
          "runs": [checkpoint_views(p, split, args.ingest, args.classes) for p in args.encoder]}, args.out,
         precision="float32")


if __name__ == "__main__":
    main()
