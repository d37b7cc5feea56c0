"""Where a phase-1 encoder loses a car's front/back cue: linear probes of its features at each car seen end-on.

    python benchmarks/probes/heading_probe.py --ingest W/ingest.zarr --encoder W/encoder.pt [more.pt ...] \\
        [--train-every 3] [--max-range 40] [--out OUT.json]

For every car with LiDAR points within ``--max-range`` metres that the ego sees end-on (its heading within 45° of
the ray from the camera: its back towards the camera, or its front), the label is which end shows. The feature
vectors are read at the car: the image context (``C`` channels at the stride-16 cell its centre projects to, one
sample per camera that sees it), the per-frame BEV map after the BEV layers, and the BEV encoder's output (the
head's input), both at the car's BEV cell and (``_face``) at the cell of the end the ego sees, half a length
nearer along the ray, where the splat puts what the camera saw of it. A logistic regression fitted on every
``--train-every``-th training keyframe is scored on the held-out split. A probe at chance says the cue is gone by
that point; the majority share is what a constant answer scores (docs/experiments/heading.md).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: common
from common import add_out, emit  # noqa: E402

from pipelines.analysis.localization import project  # noqa: E402
from pipelines.core import stores  # noqa: E402
from pipelines.core.checkpoint import load_checkpoint  # noqa: E402
from pipelines.core.geometry import apply_transform, invert_transform  # noqa: E402
from pipelines.core.vocabulary import CLASS_INDEX  # noqa: E402
from pipelines.data.pairs import PairDataset, collate_pairs  # noqa: E402
from pipelines.data.reader import IngestReader  # noqa: E402
from pipelines.data.splits import split_rows  # noqa: E402
from pipelines.evaluation.heading import SIDE_VIEW, relative_yaw  # noqa: E402
from pipelines.model.checkpoints import encoder_model  # noqa: E402
from pipelines.model.encoder import STRIDE  # noqa: E402

LAYERS = ("context", "frame_bev", "bev_encoder", "frame_bev_face", "bev_encoder_face")


def end_on(boxes: dict, origin: np.ndarray, *, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Cars seen end-on from ``origin [2]`` (not a side view, ``heading.SIDE_VIEW``): their indices ``[n]`` and
    labels ``[n]`` (1: its back shows)."""
    view = relative_yaw(boxes["yaw"], boxes["center"][:, :2], origin)  # M
    near = np.hypot(*(boxes["center"][:, :2] - origin).T) < max_range
    idx = np.flatnonzero((boxes["label"] == CLASS_INDEX["car"]) & near & (np.abs(np.sin(view)) <= SIDE_VIEW))
    return idx, (np.abs(view[idx]) < np.pi / 2).astype(np.int64)


def image_cells(center: np.ndarray, cam2bev: np.ndarray, intrinsic: np.ndarray, ida: np.ndarray,
                feat_hw: tuple[int, int]) -> np.ndarray:
    """Stride-16 cell (row, col) ``[n, 2]`` each BEV point ``[n, 3]`` projects to in one camera (-1: not seen)."""
    uv, depth = project(ida @ intrinsic, apply_transform(invert_transform(cam2bev), center))  # n x 2, n
    ok = depth > 1.0
    rc = np.floor(np.where(ok[:, None], uv, -1.0)[:, ::-1] / STRIDE).astype(np.int64)  # n x 2
    ok &= (rc >= 0).all(1) & (rc[:, 0] < feat_hw[0]) & (rc[:, 1] < feat_hw[1])
    return np.where(ok[:, None], rc, -1)


@torch.no_grad()
def layer_maps(model, batch: dict) -> dict[str, torch.Tensor]:
    """context ``B x N x C x h x w``, frame_bev ``B x C x H x W`` and bev_encoder ``B x C' x H x W``."""
    out = model.encode(batch)
    frame = model.frame_bev(out, batch)
    return {"context": out.context.float(), "frame_bev": frame.float(), "bev_encoder": model.bev_encoder(frame).float()}


def context_features(maps: dict, item: dict, boxes: dict, *, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """The image context (``[n, C]``) at the cell of each end-on car's centre, per camera that sees it; labels
    ``[n]``."""
    xs, ys = [], []
    for n in range(item["cam2bev"].shape[0]):
        cam2bev = item["cam2bev"][n].double().numpy()
        idx, lab = end_on(boxes, cam2bev[:2, 3], max_range=max_range)
        rc = image_cells(boxes["center"][idx], cam2bev, item["intrinsics"][n].double().numpy(),
                         item["ida"][n].double().numpy(), tuple(maps["context"].shape[-2:]))
        seen = rc[:, 0] >= 0
        xs.append(maps["context"][0, n][:, rc[seen, 0], rc[seen, 1]].T.numpy())  # k x C
        ys.append(lab[seen])
    return np.concatenate(xs), np.concatenate(ys)


def sample_features(model, item: dict, boxes: dict, *, max_range: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per layer: feature vectors ``[n, C]`` and labels ``[n]`` of the end-on cars among one keyframe's ``boxes``
    (BEV frame)."""
    maps = layer_maps(model, collate_pairs([item]))
    got = {"context": context_features(maps, item, boxes, max_range=max_range)}
    idx, lab = end_on(boxes, np.zeros(2), max_range=max_range)
    xy = boxes["center"][idx, :2]  # n x 2
    face = xy - 0.5 * boxes["size"][idx, 1:2] * xy / np.linalg.norm(xy, axis=1, keepdims=True).clip(1e-6)
    grid = model.grid
    for suffix, at in (("", xy), ("_face", face)):  # the centre's cell, and the cell of the end the ego sees
        uv = np.floor(grid.to_cell(at)).astype(np.int64)  # n x 2 (column, row)
        col, row = np.clip(uv[:, 0], 0, grid.nx - 1), np.clip(uv[:, 1], 0, grid.ny - 1)
        for name in ("frame_bev", "bev_encoder"):
            got[name + suffix] = (maps[name][0][:, row, col].T.numpy(), lab)  # n x C
    return got


def collect(model, ds: PairDataset, *, max_range: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every keyframe of ``ds``: per layer ``X [n, C]`` and ``y [n]``."""
    per_row = [sample_features(model, ds[(i, 0)], ds.reader.boxes(int(ds.rows[i]), seen_only=True),
                               max_range=max_range) for i in range(len(ds))]  # a car with no LiDAR point: no cue
    return {k: (np.concatenate([r[k][0] for r in per_row]).astype(np.float64),
                np.concatenate([r[k][1] for r in per_row])) for k in LAYERS}


def fit_probe(x: np.ndarray, y: np.ndarray, *, l2: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """L2-regularised logistic regression on standardised features: mean, scale, weights ``[C + 1]``."""
    mean, scale = x.mean(0), x.std(0) + 1e-6
    z = torch.as_tensor((x - mean) / scale)
    t = torch.as_tensor(y, dtype=torch.float64)
    w = torch.zeros(z.shape[1] + 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=300, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(z @ w[:-1] + w[-1], t) + l2 * (w[:-1] ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return mean, scale, w.detach().numpy()


def accuracy(probe, x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Accuracy, balanced accuracy (mean of the two classes' recalls) and the majority share."""
    mean, scale, w = probe
    pred = (((x - mean) / scale) @ w[:-1] + w[-1]) > 0
    recalls = [float((pred[y == k] == k).mean()) for k in (0, 1) if (y == k).any()]
    return {"n": int(len(y)), "accuracy": round(float((pred == y).mean()), 4),
            "balanced_accuracy": round(float(np.mean(recalls)), 4),
            "majority": round(float(max(y.mean(), 1 - y.mean())), 4)}


def probe_checkpoint(path: Path, reader: IngestReader, train_rows, val_rows, *, max_range: float) -> dict:
    ckpt = load_checkpoint(path)
    if ckpt.get("stage") != "encoder":
        sys.exit(f"{path}: a {ckpt.get('stage')!r} checkpoint, not a phase-1 encoder")
    cfg, model = encoder_model(ckpt)
    model.eval()
    data = {name: collect(model, PairDataset(reader, rows, cfg.data, STRIDE, train=False), max_range=max_range)
            for name, rows in (("train", train_rows), ("val", val_rows))}
    layers = {}
    for name in LAYERS:
        (x, y), (xv, yv) = data["train"][name], data["val"][name]
        if len(np.unique(y)) < 2 or not len(yv):  # nothing to separate, or nothing to score
            layers[name] = {"train": {"n": int(len(y))}, "val": {"n": int(len(yv))}}
            continue
        probe = fit_probe(x, y)
        layers[name] = {"train": accuracy(probe, x, y), "val": accuracy(probe, xv, yv)}
    return {"checkpoint": str(path), "step": ckpt.get("step"), "layers": layers}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ingest", required=True)
    ap.add_argument("--encoder", type=Path, nargs="+", required=True, help="phase-1 checkpoints (or .resume states)")
    ap.add_argument("--train-every", type=int, default=3, help="fit on every k-th training keyframe")
    ap.add_argument("--max-range", type=float, default=40.0)
    args = add_out(ap).parse_args()
    ingest = stores.open_store(args.ingest)
    reader = IngestReader(args.ingest)
    train_rows, val_rows = split_rows(ingest, None, "train")[:: args.train_every], split_rows(ingest, None, "val")
    emit({"ingest": args.ingest, "max_range_m": args.max_range, "train_every": args.train_every,
          "runs": [probe_checkpoint(p, reader, train_rows, val_rows, max_range=args.max_range)
                   for p in args.encoder]}, args.out, precision="float32")


if __name__ == "__main__":
    main()
