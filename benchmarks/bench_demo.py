"""`sfcli demo W` from nothing, timed, as a JSON record: its world, budget, wall time, held-out curves, final
metrics with per-class AP and orientation error, and how the heading errors split.

    python benchmarks/bench_demo.py --workdir W [--recipe demo|long] [--name RUN] [--out OUT.json]
    python benchmarks/bench_demo.py --workdir W --collect --wall-s SECONDS [--out OUT.json]   # a finished run

Runs the demo in a fresh ``W`` (refused if ``W`` exists), timing the whole process, then reads what it left there
(``budget.json`` when budgeted, ``encoder.log.jsonl``, ``fusion.log.jsonl``, ``eval/metrics_summary.json``,
``eval/heading_errors.json``, ``encoder.pt.config.toml``). ``--collect`` only reads a finished run, with its wall
time as measured around it. The provenance (commit, CPU, torch) is this checkout's and this machine's: collect on
the machine and code that ran it.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import torch
from common import add_out, emit

from pipelines.core.precision import resolve_precision


def heldout(log: Path) -> list[dict]:
    """The held-out evaluations a training log recorded: ``[{"step", metrics...}]``."""
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.exists() else []
    return [{"step": r["step"], **{k: round(v, 4) for k, v in r["eval"].items()}} for r in rows if "eval" in r]


def per_class(summary: dict) -> dict:
    """Per class: AP and orientation error (None where the class has no TP to measure it on)."""
    aoe = {c: e["orient_err"] for c, e in summary["label_tp_errors"].items()}
    return {c: {"ap": round(ap, 4), "aoe": None if math.isnan(aoe[c]) else round(aoe[c], 3)}
            for c, ap in summary["mean_dist_aps"].items()}


def collect(w: Path, *, wall_s: float | None) -> dict:
    summary = json.loads((w / "eval" / "metrics_summary.json").read_text())
    cfg = tomllib.loads((w / "encoder.pt.config.toml").read_text())
    budget = w / "budget.json"
    return {
        "workdir": str(w), "wall_s": wall_s, "world": cfg["synth"]["world"], "seed": cfg["synth"]["seed"],
        "scenes": cfg["synth"]["scenes"], "val_scenes": cfg["synth"]["val_scenes"],
        "budget": json.loads(budget.read_text()) if budget.exists() else None,
        "mAP": round(summary["mean_ap"], 4), "NDS": round(summary["nd_score"], 4),
        "tp_errors": {k: round(v, 3) for k, v in summary["tp_errors"].items()},
        "classes": per_class(summary),
        "heading_errors": json.loads((w / "eval" / "heading_errors.json").read_text()),
        "phase1_heldout": heldout(w / "encoder.log.jsonl"), "phase2_heldout": heldout(w / "fusion.log.jsonl"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, required=True)
    ap.add_argument("--name", default=None, help="the run's key in the output (default: the workdir's name)")
    ap.add_argument("--recipe", choices=("demo", "long"), default="demo")
    ap.add_argument("--collect", action="store_true", help="read a finished run instead of running one")
    ap.add_argument("--wall-s", type=float, default=None, help="with --collect: the run's measured wall time")
    args = add_out(ap).parse_args()
    if not args.collect:
        if args.workdir.exists():
            sys.exit(f"{args.workdir} exists: give a new work directory, or --collect a finished run")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "sfcli", "demo", str(args.workdir), "--recipe", args.recipe], check=True)
        args.wall_s = round(time.perf_counter() - t0, 1)
    requested = tomllib.loads((args.workdir / "encoder.pt.config.toml").read_text())["train_encoder"]["precision"]
    emit({"runs": {args.name or args.workdir.name: collect(args.workdir, wall_s=args.wall_s)}}, args.out,
         precision=resolve_precision(requested, torch.device("cpu")))


if __name__ == "__main__":
    main()
