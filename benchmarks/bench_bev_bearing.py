"""What ``[model] bev_bearing`` costs a phase-1 step: the demo config's step with the switch off and on, the two
models alternating step by step on the same batch of a one-scene world (``bench_train_step.world``).

    python benchmarks/bench_bev_bearing.py [--steps 8] [--json OUT]

Prints JSON: median seconds per step of each, their ratio, and the CPU's capability.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import torch
from bench_train_step import batches, world  # (benchmarks/, the script's folder)
from jsonout import emit

from pipelines.core.config import load_config
from pipelines.core.precision import convolutions_channels_last, cpu_capability
from pipelines.core.trainer import make_optimizer, train_step
from pipelines.model.encoder import EncoderModel, phase1_loss
from pipelines.stages.train import train_plan


def stepper(cfg, on: bool, pairs: dict):
    """A callable running one phase-1 step of the demo model with the switch ``on`` (after a warm-up step)."""
    c = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, bev_bearing=on))
    torch.manual_seed(0)
    model = convolutions_channels_last(EncoderModel(c).train())
    plan = train_plan(c.train_encoder)
    opt = make_optimizer(model, plan)
    train_step(model, opt, pairs, phase1_loss, plan)

    def step() -> float:
        t0 = time.perf_counter()
        train_step(model, opt, pairs, phase1_loss, plan)
        return time.perf_counter() - t0
    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    cfg = load_config(None)
    with tempfile.TemporaryDirectory() as tmp:
        pairs, _ = batches(world(Path(tmp), cfg), cfg, 2)
        steps = {on: stepper(cfg, on, pairs) for on in (False, True)}
        times = {on: [] for on in steps}
        for _ in range(args.steps):
            for on, step in steps.items():
                times[on].append(step())
    med = {on: statistics.median(t) for on, t in times.items()}
    emit({"cpu_capability": cpu_capability(), "precision": train_plan(cfg.train_encoder).precision,
          "bearing_off_s": round(med[False], 4), "bearing_on_s": round(med[True], 4),
          "ratio": round(med[True] / med[False], 3), "steps_each": args.steps}, args.json)


if __name__ == "__main__":
    main()
