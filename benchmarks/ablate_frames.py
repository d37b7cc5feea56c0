"""The frames ablation, from nothing: one world, one encoder, one phase-2 detector per history length T.

    python benchmarks/ablate_frames.py --workdir W --out W/ablation.json [--recipe long] [--frames 0 1 4 16]
        [--seeds 0] [--draws 200] [--config FILE]

Runs the demo's upstream stages on the recipe's config (synth, ingest, phase 1, features: `sfcli demo W
--recipe long` runs the same ones into the same files), then for every T and seed: costvolume, phase 2
(the recipe's steps), eval on the held-out split. Completed stages are reused, so an interrupted run is
rerun with the same command. The row of T = 16 with the config's seed is the long recipe's detector.

Noise: a paired scene bootstrap over the held-out scenes (the same draws for every run) gives 90 % intervals of
each metric and of each run's difference from T = 0. Depth: mono vs mono + stereo abs-rel of the same encoder.
Writes JSON: ``{"rows": [{"frames", "stereo", "seed", "mean_ap", "nd_score", "trans_err", "vel_err", "orient_err",
"steps", "wall_s", "interval"}], "vs_frames_0": ..., "depth": ..., "upstream_wall_s", "wall_s", ..., "provenance"}``;
prints tables.
Wall times are this invocation's: a stage reused from an earlier one costs nothing here.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from common import add_out, cpu_name, emit  # (benchmarks/, the script's folder)

from pipelines.core import stores
from pipelines.core.checkpoint import load_stage_checkpoint
from pipelines.core.config import Config, config_to_dict, load_config
from pipelines.core.contract import StageRun
from pipelines.core.precision import cpu_capability, resolve_precision
from pipelines.evaluation import bootstrap
from pipelines.evaluation.depth import depth_report
from pipelines.evaluation.heldout import HeldOutSplit, devkit_box_order
from pipelines.evaluation.submission import load_submission
from pipelines.stages.common import pick_device
from pipelines.stages.demo import Workdir, detector_steps, evaluate_fusion, recipe_config, run_steps, upstream_steps

ROW_KEYS = ("mean_ap", "nd_score", "trans_err", "vel_err")


def run_name(frames: int, seed: int) -> str:
    return f"T{frames}-seed{seed}"


def detector(w: Workdir, cfg: Config, frames: int, seed: int, quiet: bool) -> dict:
    """costvolume (shared by the seeds of a T), phase 2 and eval of one run; its metrics and wall time."""
    t0 = time.perf_counter()
    c = dataclasses.replace(cfg, train_fusion=dataclasses.replace(cfg.train_fusion, seed=seed))
    fusion, out = w.detector / f"fusion-{run_name(frames, seed)}.pt", w.detector / f"eval-{run_name(frames, seed)}"
    run_steps(detector_steps(w, c, frames, fusion), quiet)
    evaluate_fusion(w, frames, fusion, out, quiet)
    s = json.loads((out / "metrics_summary.json").read_text())
    return {"frames": frames, "stereo": c.model.stereo, "seed": seed, "mean_ap": s["mean_ap"],
            "nd_score": s["nd_score"], "trans_err": s["tp_errors"]["trans_err"],
            "vel_err": s["tp_errors"]["vel_err"], "orient_err": s["tp_errors"]["orient_err"],
            "steps": c.train_fusion.steps,
            "wall_s": round(time.perf_counter() - t0, 1), "eval": str(out)}


def held_out(ingest_url: str) -> tuple[bootstrap.Split, tuple[str, ...], str]:
    """The held-out split for the bootstrap, its sample tokens and name."""
    ing = stores.open_store(ingest_url)
    h = HeldOutSplit(ing)
    scenes = np.asarray(ing["samples/scene"][:])[h.rows]
    return bootstrap.Split(h.gt, h.racks, h.ego, scenes), tuple(h.tokens), h.name


def intervals(rows: list[dict], split: bootstrap.Split, tokens: tuple[str, ...], name: str, *,
              draws: int) -> dict:
    """Bootstrap intervals of every row's metrics (added to the rows) and of each row's difference from the
    T = 0 row of its seed."""
    keyed = {run_name(r["frames"], r["seed"]): r for r in rows}
    base = {k: run_name(0, r["seed"]) for k, r in keyed.items() if run_name(0, r["seed"]) in keyed
            and run_name(0, r["seed"]) != k}
    own, diffs = paired_intervals(keyed, split, tokens, name, base=base, draws=draws)
    for k, r in keyed.items():
        r["interval"] = own[k]
    return diffs


def paired_intervals(rows: dict[str, dict], split: bootstrap.Split, tokens: tuple[str, ...], name: str, *,
                     base: dict[str, str], draws: int) -> tuple[dict, dict]:
    """90 % intervals of a paired scene bootstrap (the same draws for every run) of each run's metrics (``rows``:
    run -> a row with its ``eval`` folder and ``sfcli eval``'s ``mean_ap``, which the full split must give) and of
    each ``base`` pair's difference (run -> the run it is taken against)."""
    preds = {k: devkit_box_order(load_submission(Path(r["eval"]) / "results_nusc.json", tokens)[0], name)
             for k, r in rows.items()}
    full = {k: bootstrap.scores(split, p) for k, p in preds.items()}
    samples = bootstrap.paired_bootstrap(split, preds, draws=draws)
    for k, r in rows.items():
        if abs(full[k]["mean_ap"] - r["mean_ap"]) > 1e-9:
            raise RuntimeError(f"{k}: the bootstrap's full-split mAP {full[k]['mean_ap']} is not sfcli eval's "
                               f"{r['mean_ap']}")
    own = {k: {m: bootstrap.interval(full[k][m], [d[k][m] for d in samples]).to_dict() for m in ROW_KEYS}
           for k in rows}
    diffs = {k: {m: bootstrap.interval(full[k][m] - full[b][m], [d[k][m] - d[b][m] for d in samples]).to_dict()
                 for m in ROW_KEYS} for k, b in base.items()}
    return own, diffs


def depth_table(w: Workdir, quiet: bool) -> dict:
    """Mono vs mono + stereo depth of the encoder on the held-out split (``sfcli features --depth-report``)."""
    ckpt = load_stage_checkpoint(w.encoder, "encoder", "sfcli train --stage encoder")
    return depth_report(w.ingest, ckpt, pick_device("auto"), StageRun("depth report", quiet))


def ablate(workdir: Path, cfg: Config, *, frames: list[int], seeds: list[int], draws: int, quiet: bool) -> dict:
    """Everything the module docstring lists, on ``cfg``; the JSON document."""
    t0 = time.perf_counter()
    w = Workdir(workdir, workdir / "ablation")
    run_steps(upstream_steps(w, cfg), quiet)
    upstream_s = time.perf_counter() - t0
    rows = [detector(w, cfg, t, s, quiet) for t in frames for s in seeds]
    split, tokens, name = held_out(w.ingest)
    diffs = intervals(rows, split, tokens, name, draws=draws)
    depth = depth_table(w, quiet)
    return {"rows": rows, "vs_frames_0": diffs, "depth": depth, "draws": draws,
            "held_out": {"split": name, "scenes": int(len(np.unique(split.scenes))), "samples": len(tokens)},
            "upstream_wall_s": round(upstream_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
            "machine": machine(), "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "config": config_to_dict(cfg)}


def machine() -> dict:
    return {"cpu": cpu_name(), "cpu_capability": cpu_capability(),
            "threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None, "torch": torch.__version__}


def precision_of(cfg: Config) -> str:
    """The precision both phases train at on this machine (``auto`` resolved), or each phase's when they differ."""
    device = pick_device("auto")
    got = {k: resolve_precision(getattr(cfg, k).precision, device) for k in ("train_encoder", "train_fusion")}
    return got["train_encoder"] if len(set(got.values())) == 1 else ", ".join(f"{k} {v}" for k, v in got.items())


def _ci(iv: dict, fmt: str) -> str:
    return f"{iv['value']:{fmt}} [{iv['low']:{fmt}}, {iv['high']:{fmt}}]"


def tables(doc: dict) -> str:
    """Markdown: the rows with their intervals, the differences from T = 0, the depth bands."""
    lines = ["| T | seed | mAP [90 % CI] | NDS [90 % CI] | mATE (m) [90 % CI] | mAVE | steps | wall (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        iv = r["interval"]
        lines.append(f"| {r['frames']} | {r['seed']} | {_ci(iv['mean_ap'], '.4f')} | {_ci(iv['nd_score'], '.4f')} | "
                     f"{_ci(iv['trans_err'], '.3f')} | {r['vel_err']:.3f} | {r['steps']} | {r['wall_s']:.0f} |")
    lines += ["", "| run − T0 | ΔmAP [90 % CI] | ΔNDS [90 % CI] | ΔmATE (m) [90 % CI] |", "|---|---|---|---|"]
    for k, d in doc["vs_frames_0"].items():
        lines.append(f"| {k} | {_ci(d['mean_ap'], '+.4f')} | {_ci(d['nd_score'], '+.4f')} | "
                     f"{_ci(d['trans_err'], '+.3f')} |")
    lines += ["", "| depth | band | abs-rel | δ<1.25 |", "|---|---|---|---|"]
    for model, bands in doc["depth"].items():
        lines += [f"| {model} | {b} | {m['abs_rel']:.3f} | {m['delta_1.25']:.3f} |" for b, m in bands.items()]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, required=True, help="work directory (created; completed stages reused)")
    add_out(p, required=True, help="the JSON document")
    p.add_argument("--recipe", default="long", help="the shipped recipe whose config runs (demo or long)")
    p.add_argument("--config", type=Path, default=None, help="a config file instead of the recipe's")
    p.add_argument("--frames", type=int, nargs="+", default=[0, 1, 4, 16])
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="phase-2 seeds per T")
    p.add_argument("--draws", type=int, default=200, help="scene bootstrap draws")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args()
    if 0 not in a.frames:
        p.error("--frames must include 0 (the differences are taken against it)")
    cfg = load_config(a.config) if a.config else recipe_config(a.recipe)
    doc = ablate(a.workdir, cfg, frames=a.frames, seeds=a.seeds, draws=a.draws, quiet=a.quiet)
    doc["recipe"] = str(a.config) if a.config else f"--recipe {a.recipe}"
    doc = emit(doc, a.out, precision=precision_of(cfg), echo=False)
    print(tables(doc))
    print(f"wrote {a.out} ({doc['wall_s'] / 60:.1f} min)")


if __name__ == "__main__":
    main()
