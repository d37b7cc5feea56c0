"""Our nuScenes detection metric vs nuscenes-devkit 1.2.0 on the same random submission, side by side.

Both sides do the whole evaluation after loading: centre distances, filters (class range, zero-point GT,
bike racks) for GT and predictions, accumulate for 10 classes x 4 thresholds, calc_ap and calc_tp.
Prints one JSON object: sizes, seconds for each side, the speed-up and the largest metric difference.

    python benchmarks/bench_eval.py [--samples 1000] [--gt 40] [--preds 100] [--repeats 3] [--out JSON]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import numpy as np
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.evaluation import metrics as M


def load_test_helpers():
    """The devkit adapters and random splits of tests/evaluation/test_metrics.py (one definition of both)."""
    path = Path(__file__).resolve().parents[1] / "tests" / "evaluation" / "test_metrics.py"
    spec = importlib.util.spec_from_file_location("sfcli_test_metrics", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def max_difference(a: object, b: object) -> float:
    """Largest absolute difference over nested dicts of numbers (NaN vs NaN counts as 0)."""
    if isinstance(a, dict):
        return max((max_difference(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, (str, list)):
        return 0.0
    x, y = float(a), float(b)
    return 0.0 if np.isnan(x) and np.isnan(y) else abs(x - y)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--gt", type=int, default=40, help="mean GT boxes per sample")
    parser.add_argument("--preds", type=int, default=100, help="mean predictions per sample (approximate)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of ours (best is reported)")
    parser.add_argument("--seed", type=int, default=0)
    args = add_out(parser).parse_args()
    t = load_test_helpers()
    fp = max(0, args.preds - int(0.8 * args.gt))
    gt, racks, pred, ego = t.random_case(args.seed, args.samples, args.gt, fp, crowd=500)

    ours_s = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ours, _ = M.score_detections(gt, racks, pred, ego, t.CFG)
        ours_s.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    theirs, _ = t.devkit_evaluate(gt, racks, pred, ego)
    devkit_s = time.perf_counter() - t0

    a, b = ours.serialize(), json.loads(json.dumps(theirs.serialize()))
    a.pop("eval_time"), b.pop("eval_time")
    emit({
        "samples": args.samples, "gt_boxes": len(gt), "pred_boxes": len(pred), "racks": len(racks),
        "ours_s": round(min(ours_s), 4), "ours_runs_s": [round(s, 4) for s in ours_s],
        "devkit_s": round(devkit_s, 3), "speedup": round(devkit_s / min(ours_s), 1),
        "max_abs_metric_diff": max_difference(json.loads(json.dumps(a)), b),
        "mAP": ours.mean_ap, "NDS": ours.nd_score,
    }, args.out)


if __name__ == "__main__":
    main()
