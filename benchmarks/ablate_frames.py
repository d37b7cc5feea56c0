"""The frames ablation: costvolume + train + eval for T in {0, 1, 4, 16} from one encoder, one training budget.

Run after `sfcli demo` (it reuses the demo's ingest store, encoder and features):
    python benchmarks/ablate_frames.py --workdir work/demo [--frames 0 1 4 16] [--steps N]
Prints JSON (one record per T: mAP, NDS, mATE, mAVE and wall times) and a markdown table.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from pipelines.core.config import load_config
from pipelines.core.contract import StageRun
from pipelines.stages.costvolume import costvolume
from pipelines.stages.evaluate import evaluate
from pipelines.stages.train import train_fusion


def ablate(workdir: Path, frames: list[int], steps: int | None, config: str | None) -> list[dict]:
    cfg = load_config(config)
    if steps is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps))
    ingest, encoder, features = str(workdir / "ingest.zarr"), workdir / "encoder.pt", str(workdir / "features.zarr")
    out = workdir / "ablation"
    rows = []
    for t in frames:
        cv, head, ev = str(out / f"costvolume-{t}.zarr"), out / f"head-{t}.pt", out / f"eval-{t}"
        t0 = time.perf_counter()
        costvolume(features, ingest, encoder, t, cv, overwrite=True, resume=False, device="auto",
                   run=StageRun("costvolume", True))
        t1 = time.perf_counter()
        train_fusion(cv, ingest, head, init=encoder, cfg=cfg, split=None, overwrite=True, resume=False, device="auto",
                   run=StageRun("train", True))
        t2 = time.perf_counter()
        evaluate(ingest, ev, split=None, costvolume_url=cv, checkpoint=head, submission=None, device="auto",
                 run=StageRun("eval", True), overwrite=True)
        s = json.loads((ev / "metrics_summary.json").read_text())
        rows.append({"frames": t, "mAP": s["mean_ap"], "NDS": s["nd_score"], "mATE": s["tp_errors"]["trans_err"],
                     "mAVE": s["tp_errors"]["vel_err"], "costvolume_s": round(t1 - t0, 1),
                     "train_s": round(t2 - t1, 1), "steps": cfg.train.steps})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, default=Path("work/demo"))
    p.add_argument("--frames", type=int, nargs="+", default=[0, 1, 4, 16])
    p.add_argument("--steps", type=int, default=None, help="phase-2 steps per T (default: the config's)")
    p.add_argument("--config", default=None, help="config (default: the embedded synthetic one)")
    a = p.parse_args()
    rows = ablate(a.workdir, a.frames, a.steps, a.config)
    print(json.dumps({"ablation": rows}, indent=2))
    print("| T | mAP | NDS | mATE | mAVE |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['frames']} | {r['mAP']:.4f} | {r['NDS']:.4f} | {r['mATE']:.3f} | {r['mAVE']:.3f} |")


if __name__ == "__main__":
    main()
