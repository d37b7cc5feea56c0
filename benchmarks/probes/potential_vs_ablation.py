"""Check `sfcli potential`'s prediction against the frames ablation: matched translation error by distance and camera.

    python benchmarks/probes/potential_vs_ablation.py --workdir W [--frames 0 16] [--out JSON]

``W`` is the ablation's work directory (``benchmarks/ablate_frames.py --workdir W``): GT from ``W/ingest.zarr``
(the held-out ``*val`` split), predictions from ``W/ablation/eval-T<T>-seed0/results_nusc.json``. Matching is the
project's metric exactly (``pipelines.evaluation.metrics``: class-range, zero-point and rack filters, the devkit's
score order and greedy centre-distance matching) at the TP threshold (2 m). For every matched pair the
translation error (xy centre distance) is binned by the GT's distance from the ego (0-20, 20-30, 30-40, 40+ m;
classes are cut at their range, 50 m at most) and by the camera sector the GT centre lies in (the camera whose
optical axis is nearest in azimuth, in the sample's BEV frame). Per bin: matched pairs, GT boxes, recall at 2 m and
mean / median translation error, and the mean error over the GT boxes matched in every run (paired). This is the
error of all matches, not the devkit's ATE (which is interpolated above 10 % recall), so bins can be compared
between runs. Prints JSON; ``--out`` also writes it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: common
from common import add_out, emit  # noqa: E402

from pipelines.core import stores  # noqa: E402
from pipelines.core.geometry import apply_transform, invert_transform  # noqa: E402
from pipelines.core.vocabulary import CAMERAS, DETECTION_CLASSES  # noqa: E402
from pipelines.evaluation.heldout import HeldOutSplit, devkit_box_order  # noqa: E402
from pipelines.evaluation.metrics import DetectionConfig, EvalBoxes, center_distance, class_matches, filtered  # noqa: E402
from pipelines.evaluation.submission import load_submission  # noqa: E402

BANDS = ((0.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, np.inf))


def band_label(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f"{lo:g}+ m"


def matches(gt: EvalBoxes, pred: EvalBoxes, cfg: DetectionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Matched (GT row, prediction row) pairs ``[M]`` each at the TP threshold, class by class, as the metric does."""
    gt_rows, pred_rows = [np.zeros(0, int)], [np.zeros(0, int)]
    for label in range(len(DETECTION_CLASSES)):
        rows, gt_match = class_matches(gt, pred, label, (cfg.dist_th_tp,))
        gt_rows.append(gt_match[0][gt_match[0] >= 0])
        pred_rows.append(rows[gt_match[0] >= 0])
    return np.concatenate(gt_rows), np.concatenate(pred_rows)


def camera_sector(gt: EvalBoxes, ingest, rows: np.ndarray) -> np.ndarray:
    """Index into CAMERAS ``[G]`` of the camera whose optical axis is nearest in azimuth to each GT centre."""
    e2g = np.asarray(ingest["samples/lidar_ego2global"].oindex[rows], dtype=np.float64)[gt.sample]      # G x 4 x 4
    c2b = np.asarray(ingest["samples/cam2bev"].oindex[rows], dtype=np.float64)[gt.sample]             # G x 6 x 4 x 4
    xy = apply_transform(invert_transform(e2g), gt.translation)[:, :2]
    axis = np.arctan2(c2b[:, :, 1, 2], c2b[:, :, 0, 2])                                                # G x 6
    diff = np.angle(np.exp(1j * (np.arctan2(xy[:, 1], xy[:, 0])[:, None] - axis)))
    return np.argmin(np.abs(diff), axis=1)


def run_matches(split: HeldOutSplit, eval_dir: Path, cfg: DetectionConfig) -> tuple[EvalBoxes, np.ndarray]:
    """The filtered GT of the split and the translation error of each GT box's match in one run (NaN: none)."""
    pred = devkit_box_order(load_submission(eval_dir / "results_nusc.json", tuple(split.tokens))[0], split.name)
    gt, pred = filtered(split.gt, split.racks, pred, split.ego, cfg)
    g, p = matches(gt, pred, cfg)
    err = np.full(len(gt), np.nan)
    err[g] = center_distance(gt.translation[g, :2], pred.translation[p, :2])
    return gt, err


def bins(gt: EvalBoxes, sector: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """GT masks ``[G]`` of every distance band and camera sector (and of all)."""
    dist = gt.ego_dist
    return {"all": {"all": np.ones(len(gt), bool)},
            "by_distance": {band_label(lo, hi): (dist >= lo) & (dist < hi) for lo, hi in BANDS},
            "by_camera": {name: sector == c for c, name in enumerate(CAMERAS)}}


def bin_stats(err: np.ndarray, mask: np.ndarray, common: np.ndarray) -> dict:
    """One run in one bin: GT, matches, recall at 2 m, mean / median error of its matches and mean error over
    the GT boxes every run matched (``common``; a paired comparison between runs)."""
    e, c = err[mask & np.isfinite(err)], err[mask & common]
    return {"gt": int(mask.sum()), "matched": len(e), "recall_2m": round(len(e) / max(int(mask.sum()), 1), 4),
            "mean_trans_err": round(float(e.mean()), 4) if len(e) else None,
            "median_trans_err": round(float(np.median(e)), 4) if len(e) else None,
            "matched_by_all_runs": len(c),
            "mean_trans_err_matched_by_all": round(float(c.mean()), 4) if len(c) else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, required=True)
    ap.add_argument("--frames", type=int, nargs="+", default=[0, 16])
    ap.add_argument("--seed", type=int, default=0)
    a = add_out(ap).parse_args(argv)
    ingest = a.workdir / "ingest.zarr"
    if not stores.exists(str(ingest)):
        print(f"error: {ingest}: no ingest store (run benchmarks/ablate_frames.py --workdir {a.workdir})",
              file=sys.stderr)
        return 2
    split, cfg = HeldOutSplit(stores.open_store(str(ingest))), DetectionConfig.cvpr_2019()
    runs = {}
    for t in a.frames:
        eval_dir = a.workdir / "ablation" / f"eval-T{t}-seed{a.seed}"
        if not (eval_dir / "results_nusc.json").is_file():
            print(f"error: {eval_dir}/results_nusc.json missing (run the frames ablation first)", file=sys.stderr)
            return 2
        gt, runs[f"T{t}"] = run_matches(split, eval_dir, cfg)
    common = np.logical_and.reduce([np.isfinite(e) for e in runs.values()])
    masks = bins(gt, camera_sector(gt, split.ingest, split.rows))
    runs = {name: {group: {b: bin_stats(err, m, common) for b, m in ms.items()} for group, ms in masks.items()}
            for name, err in runs.items()}
    result = {"workdir": str(a.workdir), "split": split.name, "samples": len(split.rows), "seed": a.seed,
              "match_threshold_m": cfg.dist_th_tp, "runs": runs}
    emit(result, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
