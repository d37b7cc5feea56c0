"""What training budget a target needs, extrapolated from a run's measured held-out curve.

    python benchmarks/probes/extrapolate_budget.py --log W/encoder.log.jsonl [--metric mean_ap] [--targets 0.10 0.25]
        [--from-step 1000] [--out JSON]
Fits ``metric = c * samples ** k`` (least squares in log-log) to the held-out points (``{"step", "eval"}``
records of ``--eval-every``) from ``--from-step`` on, and prints JSON: the points, the fit, and for each target
the samples, steps and hours of this run's measured seconds per step that the fit asks for. A power law fitted
on a few noisy points is a rough guide, not a promise: under a cosine schedule the last points also carry the
decay of the learning rate, which a longer run would reach later.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: common
from common import add_out, emit  # noqa: E402


def held_out_points(records: list[dict], metric: str) -> tuple[np.ndarray, np.ndarray]:
    """Steps ``[P]`` and the metric ``[P]`` of the log's held-out records."""
    evals = [r for r in records if "eval" in r]
    return np.array([r["step"] for r in evals], float), np.array([r["eval"][metric] for r in evals], float)


def power_fit(samples: np.ndarray, values: np.ndarray) -> tuple[float, float]:
    """``(c, k)`` of ``values = c * samples ** k`` over the positive points (``[P]`` each)."""
    ok = (values > 0) & (samples > 0)
    if ok.sum() < 2:
        raise SystemExit("need at least two held-out points above 0 to fit")
    k, log_c = np.polyfit(np.log(samples[ok]), np.log(values[ok]), 1)
    return float(np.exp(log_c)), float(k)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--log", type=Path, required=True, help="a training run's <stem>.log.jsonl")
    p.add_argument("--metric", default="mean_ap")
    p.add_argument("--targets", type=float, nargs="+", default=[0.10, 0.25])
    p.add_argument("--from-step", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=2, help="samples per step of the run")
    p.add_argument("--wall-s", type=float, default=None, help="the run's measured wall time (s); default: from "
                   "its last record's samples/s")
    a = add_out(p).parse_args()
    records = [json.loads(line) for line in a.log.read_text().splitlines() if line.strip()]
    steps, values = held_out_points(records, a.metric)
    use = steps >= a.from_step
    c, k = power_fit(steps[use] * a.batch_size, values[use])
    last = [r for r in records if "eval" not in r][-1]
    wall = a.wall_s if a.wall_s is not None else last["step"] * a.batch_size / last["samples_per_s"]
    s_per_step = wall / last["step"]
    need = {f"{t:g}": {"samples": int((t / c) ** (1 / k)), "steps": int((t / c) ** (1 / k) / a.batch_size),
                       "hours": round((t / c) ** (1 / k) / a.batch_size * s_per_step / 3600, 1)} for t in a.targets}
    emit({"log": str(a.log), "metric": a.metric, "points": dict(zip(steps.astype(int).tolist(), values)),
          "fit": {"c": c, "k": round(k, 3), "from_step": a.from_step}, "s_per_step": round(s_per_step, 3),
          "needs": need}, a.out)


if __name__ == "__main__":
    main()
