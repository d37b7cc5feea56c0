"""What caching the image side costs: phase 2 on the history store alone against phase 2 trained end to end, and the
residual fusion against the reference's concat form, all from one finished demo's encoder and history store.

    python benchmarks/ablate_phase2.py --workdir W --out results.json [--steps 800] [--frames 16] [--history H]
        [--draws 200]

``W`` is a finished `sfcli demo W` (or `--recipe long`, or `benchmarks/ablate_frames.py`) folder: its ingest store,
phase-1 encoder and history store of T = ``--frames`` (``W/costvolume-T.zarr``, or ``--history``) are read, never
written. The phase-2 settings are the encoder's recorded config (its recipe's), but for the steps. Runs (into
``W/phase2/``; finished ones are reused, so an interrupted run is rerun with the same command):

- ``cached``: ``[train_fusion] encoder = "frozen"``, the residual fusion, ``--steps`` steps;
- ``end_to_end``: ``encoder = "trained"``, the same steps; scored twice: on the stale history (the phase-1 store,
  ``sfcli eval --encoder``) and on a history store rebuilt with its fine-tuned encoder (features + costvolume);
- ``cached_<N>_steps``: the cached phase 2 at about the end-to-end run's training wall-clock: ``N`` steps for each
  ``--equal-wall-steps N`` (two counts can bracket that wall), or by default ``--steps`` scaled by the two runs'
  seconds a step (its wall is recorded: check it, since the cached step cost varies with the run's length);
- ``concat``: the cached phase 2 with ``[model] fusion = "concat"`` (2 C wide, the reference's form and ratio).

Each row: mAP, NDS, mATE, mAVE, mAOE (with 90 % intervals of a paired scene bootstrap over the held-out scenes,
and each run's difference from ``cached`` on the same draws), the steps, the training wall-clock and its seconds a
step, and the depth abs-rel (mono + stereo, all depths) of the encoder its current frame goes through. Prints a
table; writes JSON. Timings are only comparable when nothing else ran on the machine meanwhile.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from ablate_frames import _ci, held_out, paired_intervals  # (benchmarks/, the script's folder)
from common import add_out, emit

from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.config import Config, config_to_dict, stored_config
from pipelines.core.contract import StageRun
from pipelines.core.precision import resolve_precision
from pipelines.evaluation.depth import depth_report
from pipelines.model.checkpoints import fine_tuned_encoder_path
from pipelines.stages.common import pick_device
from pipelines.stages.costvolume import costvolume
from pipelines.stages.demo import Workdir
from pipelines.stages.evaluate import evaluate
from pipelines.stages.features import features
from pipelines.stages.train import train_fusion


@dataclasses.dataclass(frozen=True)
class Inputs:
    """The finished demo's stores this script reads (its :class:`Workdir` layout) and where its runs go."""

    w: Workdir
    frames: int
    history_store: str | None = None

    @property
    def history(self) -> str:
        return self.history_store or self.w.costvolume(self.frames)

    @property
    def out(self) -> Path:
        return self.w.root / "phase2"


def arm_config(base: Config, steps: int, *, encoder: str = "frozen", fusion: str = "residual") -> Config:
    """The demo's phase-2 config with ``steps`` steps, its encoder mode and fusion form (no held-out scoring)."""
    t = dataclasses.replace(base.train_fusion, steps=steps, eval_every=0, encoder=encoder)
    m = dataclasses.replace(base.model, fusion=fusion, fusion_channels=2 * base.model.context_channels)
    return dataclasses.replace(base, train_fusion=t, model=m)


def train(i: Inputs, name: str, cfg: Config) -> dict:
    """Phase 2 into ``phase2/<name>.pt`` (reused when complete); its wall-clock and seconds a step."""
    out = i.out / f"{name}.pt"
    timing = out.with_name(name + ".timing.json")
    if not (out.is_file() and timing.is_file()):
        t0 = time.perf_counter()
        train_fusion(i.history, i.w.ingest, out, init=i.w.encoder, cfg=cfg, split=None, overwrite=True, resume=False,
                     device="cpu", run=StageRun(f"train {name}", quiet=True))
        wall = time.perf_counter() - t0
        timing.write_text(json.dumps({"wall_s": round(wall, 1), "s_per_step": round(wall / cfg.train_fusion.steps, 4)}))
    return {"checkpoint": str(out), **json.loads(timing.read_text()), "steady_s_per_step": steady_step_s(out)}


def steady_step_s(checkpoint: Path) -> float:
    """Seconds a step from the first quarter of a run's logged steps to its last (start-up and the first decodes
    left out): the log's ``samples_per_s`` is over the run so far."""
    log = [json.loads(line) for line in checkpoint.with_name(checkpoint.stem + ".log.jsonl").read_text().splitlines()]
    timed = [r for r in log if "samples_per_s" in r]
    batch = stored_config(load_checkpoint(checkpoint)["config"]).train_fusion.batch_size
    a, b = timed[len(timed) // 4], timed[-1]
    at = lambda r: r["step"] * batch / r["samples_per_s"]  # noqa: E731
    return round((at(b) - at(a)) / (b["step"] - a["step"]), 4)


def score(i: Inputs, name: str, fusion: str, history: str, *, encoder: Path | None = None) -> dict:
    """``sfcli eval`` of ``fusion`` on ``history`` (with ``encoder``: the current frame from the images)."""
    out = i.out / f"eval-{name}"
    if not (out / "metrics_summary.json").is_file():
        evaluate(i.w.ingest, out, split=None, costvolume_url=history, checkpoint=Path(fusion), submission=None,
                 device="cpu", run=StageRun(f"eval {name}", quiet=True), overwrite=True, encoder=encoder)
    s = json.loads((out / "metrics_summary.json").read_text())
    tp = s["tp_errors"]
    return {"mean_ap": s["mean_ap"], "nd_score": s["nd_score"], "trans_err": tp["trans_err"],
            "vel_err": tp["vel_err"], "orient_err": tp["orient_err"], "eval": str(out)}


def refreshed_history(i: Inputs, encoder: Path) -> str:
    """The history store rebuilt with ``encoder`` (features + costvolume; reused when complete)."""
    feats, cv = str(i.out / "features-fine-tuned.zarr"), str(i.out / f"costvolume-{i.frames}-fine-tuned.zarr")
    if stores.state(cv) is not True:
        features(i.w.ingest, encoder, feats, report=False, overwrite=True, resume=False, device="cpu",
                 run=StageRun("features", quiet=True))
        costvolume(feats, i.w.ingest, encoder, i.frames, cv, overwrite=True, resume=False, device="cpu",
                   run=StageRun("costvolume", quiet=True))
    return cv


def abs_rel(i: Inputs, encoder: Path) -> float:
    """Mono + stereo depth abs-rel of ``encoder`` on the held-out split, all depths."""
    report = depth_report(i.w.ingest, load_checkpoint(encoder), pick_device("cpu"), StageRun("depth", quiet=True))
    return report["mono+stereo"]["all"]["abs_rel"]


def ablate(i: Inputs, base: Config, steps: int, *, equal_wall_steps: list[int] | None = None) -> dict:
    """The four runs and their rows."""
    i.out.mkdir(exist_ok=True)
    depth0 = abs_rel(i, i.w.encoder)
    rows = {}
    cached = train(i, "cached", arm_config(base, steps))
    rows["cached"] = {**cached, "steps": steps, **score(i, "cached", cached["checkpoint"], i.history),
                      "abs_rel": depth0}
    e2e = train(i, "end_to_end", arm_config(base, steps, encoder="trained"))
    tuned = fine_tuned_encoder_path(Path(e2e["checkpoint"]))
    depth1 = abs_rel(i, tuned)
    rows["end_to_end_stale"] = {**e2e, "steps": steps, "abs_rel": depth1,
                                **score(i, "end_to_end_stale", e2e["checkpoint"], i.history, encoder=tuned)}
    rows["end_to_end_refreshed"] = {**e2e, "steps": steps, "abs_rel": depth1,
                                    **score(i, "end_to_end_refreshed", e2e["checkpoint"], refreshed_history(i, tuned))}
    for n in equal_wall_steps or [max(1, round(steps * e2e["s_per_step"] / cached["s_per_step"]))]:
        name = f"cached_{n}_steps"
        same_wall = train(i, name, arm_config(base, n))
        rows[name] = {**same_wall, "steps": n, "abs_rel": depth0, "wall_vs_end_to_end": round(
            same_wall["wall_s"] / e2e["wall_s"], 3), **score(i, name, same_wall["checkpoint"], i.history)}
    concat = train(i, "concat", arm_config(base, steps, fusion="concat"))
    rows["concat"] = {**concat, "steps": steps, "abs_rel": depth0,
                      **score(i, "concat", concat["checkpoint"], i.history)}
    return rows


def intervals(i: Inputs, rows: dict, *, draws: int) -> None:
    """Add each row's paired scene-bootstrap intervals (``interval``) and its difference from ``cached`` on the
    same draws (``vs_cached``): :func:`ablate_frames.paired_intervals`."""
    split, tokens, name = held_out(i.w.ingest)
    base = {k: "cached" for k in rows if k != "cached"}
    own, diffs = paired_intervals(rows, split, tokens, name, base=base, draws=draws)
    for k, r in rows.items():
        r["interval"] = own[k]
        if k in diffs:
            r["vs_cached"] = diffs[k]


def table(rows: dict) -> str:
    lines = ["| run | steps | mAP | NDS | mATE | mAVE | mAOE | abs-rel | s / step (steady) | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for k, r in rows.items():
        lines.append(f"| {k} | {r['steps']} | {r['mean_ap']:.4f} | {r['nd_score']:.4f} | {r['trans_err']:.3f} | "
                     f"{r['vel_err']:.3f} | {r['orient_err']:.3f} | {r['abs_rel']:.3f} | "
                     f"{r['steady_s_per_step']:.3f} | {r['wall_s']:.0f} |")
    lines += ["", "| run − cached | ΔmAP [90 % CI] | ΔNDS [90 % CI] | ΔmATE (m) [90 % CI] |", "|---|---|---|---|"]
    for k, r in rows.items():
        d = r.get("vs_cached")
        if d:
            lines.append(f"| {k} | {_ci(d['mean_ap'], '+.4f')} | {_ci(d['nd_score'], '+.4f')} | "
                         f"{_ci(d['trans_err'], '+.3f')} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, required=True, help="a finished demo's folder (read; runs go to phase2/)")
    add_out(p, required=True, help="the JSON document")
    p.add_argument("--steps", type=int, default=800, help="phase-2 steps of each run at equal steps")
    p.add_argument("--frames", type=int, default=16, help="T of the demo's history store")
    p.add_argument("--history", default=None, help="the history store (default: W/costvolume-T.zarr)")
    p.add_argument("--equal-wall-steps", type=int, nargs="+", default=None,
                   help="steps of cached runs at about the end-to-end run's wall-clock (default: by the step times)")
    p.add_argument("--draws", type=int, default=200, help="scene bootstrap draws")
    a = p.parse_args()
    i = Inputs(Workdir(a.workdir, a.workdir), a.frames, a.history)
    base = stored_config(load_checkpoint(i.w.encoder)["config"])
    t0 = time.perf_counter()
    rows = ablate(i, base, a.steps, equal_wall_steps=a.equal_wall_steps)
    intervals(i, rows, draws=a.draws)
    doc = {"rows": rows, "frames": a.frames, "workdir": str(a.workdir), "wall_s": round(time.perf_counter() - t0, 1),
           "config": config_to_dict(base)}
    doc = emit(doc, a.out, precision=resolve_precision(base.train_fusion.precision, pick_device("cpu")), echo=False)
    print(table(rows))
    print(f"wrote {a.out} ({doc['wall_s'] / 60:.1f} min)")


if __name__ == "__main__":
    main()
