"""``sfcli demo``: every stage end to end on the embedded default config, reusing the stages already complete.

A package: this module runs the demo; :mod:`pipelines.stages.demo.budget` sizes its training phases to a
``--budget``.

With ``--dataroot D [--table-version v1.0-mini]`` the same chain runs on a real nuScenes copy: ingest D (no
synth), train on its ``*train`` split (``mini_train``), evaluate on its ``*val`` split (``mini_val``), with the
recipe of ``configs/nuscenes-mini.toml`` unless ``--config`` names another.

The work directory's layout (``data/``, ``ingest.zarr``, ``encoder.pt``, ``features.zarr``, then one detector's
``costvolume-<T>.zarr``, ``fusion.pt``, ``eval/``) is shared with ``benchmarks/ablate_frames.py``, which runs the
same upstream stages and one detector per history length.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipelines.core import stores
from pipelines.core.config import Config, load_config, shipped_config
from pipelines.core.contract import StageError, StageRun
from pipelines.core.trainer import resume_path, training_log
from pipelines.model.checkpoints import (
    fine_tuned_encoder_path,
    history_encoder_of,
    load_encoder_checkpoint,
    load_fusion_checkpoint,
)
from pipelines.stages.common import checkpoint_state, pick_device
from pipelines.stages.costvolume import costvolume
from pipelines.stages.demo.budget import DEMO_BUDGET_S, Budget, parse_budget, probe_step_seconds
from pipelines.stages.evaluate import evaluate
from pipelines.stages.features import features, frame_seconds
from pipelines.stages.ingest import ingest, require_version
from pipelines.stages.synth import synth, synth_state
from pipelines.stages.train import phase2_state, train_encoder, train_fusion

# ``sfcli demo --recipe NAME``: the shipped config each recipe runs (docs/experiments/demo.md, long-recipe.md).
RECIPES = {"demo": "synthetic.toml", "long": "synthetic-long.toml"}
DATASET_CONFIG = "nuscenes-mini.toml"   # ``sfcli demo --dataroot D``: the recipe for a real nuScenes copy

Step = tuple[str, Callable[[], object], Callable[[StageRun, bool], dict]]  # name, state, run(run, resume)


def recipe_config(name: str) -> Config:
    """The shipped config of a ``--recipe`` name."""
    if name not in RECIPES:
        raise StageError(f"--recipe {name}: unknown; choose one of {', '.join(RECIPES)}")
    return load_config(shipped_config(RECIPES[name]))


@dataclass(frozen=True)
class Workdir:
    """Where each stage of the demo writes inside a work directory (detector outputs under ``detector``)."""

    root: Path
    detector: Path

    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def ingest(self) -> str:
        return str(self.root / "ingest.zarr")

    @property
    def encoder(self) -> Path:
        return self.root / "encoder.pt"

    @property
    def features(self) -> str:
        return str(self.root / "features.zarr")

    def costvolume(self, frames: int) -> str:
        return str(self.detector / f"costvolume-{frames}.zarr")


@dataclass(frozen=True)
class Dataset:
    """A nuScenes-format copy the demo ingests instead of rendering the synthetic world."""

    root: Path
    version: str


def choose_config(recipe: str | None, config: Path | None, dataset: Dataset | None) -> Config:
    """``--config``, else ``configs/nuscenes-mini.toml`` with a dataset, else the ``--recipe``'s (default demo)."""
    if recipe is not None and config is not None:
        raise StageError("demo: pass --recipe or --config, not both")
    if dataset is not None and recipe is not None:
        raise StageError(f"demo: --recipe picks a synthetic recipe; with --dataroot pass --config (default "
                         f"configs/{DATASET_CONFIG})")
    if config is not None:
        return load_config(config)
    return load_config(shipped_config(DATASET_CONFIG)) if dataset is not None else recipe_config(recipe or "demo")


def source_steps(w: Workdir, cfg: Config, dataset: Dataset | None) -> list[Step]:
    """synth + ingest of the synthetic world into ``w``, or ingest of ``dataset``."""
    root, version = (w.data, cfg.synth.version) if dataset is None else (dataset.root, dataset.version)
    steps: list[Step] = [] if dataset is not None else [
        ("synth", lambda: synth_state(w.data),
         lambda r, res: synth(w.data, cfg, preview=True, overwrite=False, resume=res, run=r))]
    return steps + [
        ("ingest", lambda: stores.state(w.ingest),
         lambda r, res: ingest(root, version=version, split=None, out=w.ingest, cfg=cfg, overwrite=False,
                               resume=res, run=r))]


def budget_for(text: str | None, recipe: str | None, config: Path | None, dataset: Dataset | None) -> float | None:
    """``--budget``'s seconds: as given, else 15 min for the demo recipe and none for a fixed one (``--recipe long``,
    ``--config``, ``--dataroot``)."""
    if text is not None:
        return parse_budget(text)
    return DEMO_BUDGET_S if recipe in (None, "demo") and config is None and dataset is None else None


def budgeted(cfg: Config, budget: Budget | None, section: str, resume: bool, run: StageRun,
             plan: Callable[[Config, StageRun], Config]) -> Config:
    """``cfg`` with ``section``'s steps from ``plan`` under a budget; unchanged without one, or when resuming a
    phase the budget did not size (it keeps the steps it started with)."""
    if budget is None:
        return cfg
    if resume and section not in budget.chosen:
        run.say(f"budget: resuming {section} with the recipe's steps it started with")
        return cfg
    return plan(cfg, run)


def probe_run() -> StageRun:
    return StageRun("budget probe", True)


def encoder_config(w: Workdir, cfg: Config, budget: Budget | None, r: StageRun, res: bool) -> Config:
    """Phase 1's config: the recipe's, or sized to ``budget`` by a probe of phase 1 on this machine."""
    def train(c: Config, out: Path) -> dict:
        return train_encoder(w.ingest, out, c, split=None, overwrite=True, resume=False, device="auto",
                             run=probe_run())

    def frame(ckpt: Path, out: Path) -> float:
        return frame_seconds(w.ingest, load_encoder_checkpoint(ckpt), str(out), device=pick_device("auto", 0))

    return budgeted(cfg, budget, "train_encoder", res, r,
                    lambda c, run: budget.phase1(c, w.ingest, train, frame, run))


def train_phase1(w: Workdir, cfg: Config, budget: Budget | None, r: StageRun, res: bool) -> dict:
    """Phase 1 into ``w.encoder``; under ``budget``, resumed to more steps where its real steps (a run in one go)
    left time for them (:meth:`Budget.extended_phase1`)."""
    planned = encoder_config(w, cfg, budget, r, res)
    extend = r.hold_summary = budget is not None and not res  # one summary, after the extension where there is one
    summary = train_encoder(w.ingest, w.encoder, planned, split=None, overwrite=False, resume=res, device="auto", run=r)
    r.hold_summary = False
    if not extend:
        return summary
    real_s = probe_step_seconds(training_log(w.encoder), planned.train_encoder.batch_size)  # data, evals included
    longer = budget.extended_phase1(cfg, planned, w.ingest, real_s, r)
    if longer is None:
        return r.print_summary()
    w.encoder.replace(resume_path(w.encoder))   # the finished state is where the longer run resumes
    return train_encoder(w.ingest, w.encoder, longer, split=None, overwrite=False, resume=True, device="auto", run=r)


def upstream_steps(w: Workdir, cfg: Config, dataset: Dataset | None = None, budget: Budget | None = None) -> list[Step]:
    """synth and ingest (or ingest of ``dataset``), phase 1 and features: what every detector of a work directory
    shares. Under ``budget`` phase 1's steps are sized to it."""
    return source_steps(w, cfg, dataset) + [
        ("train-encoder", lambda: checkpoint_state(w.encoder), lambda r, res: train_phase1(w, cfg, budget, r, res)),
        ("features", lambda: stores.state(w.features),
         lambda r, res: features(w.ingest, w.encoder, w.features, report=False, overwrite=False, resume=res,
                                 device="auto", run=r)),
    ]


def fusion_config(w: Workdir, cfg: Config, frames: int, budget: Budget | None, r: StageRun, res: bool) -> Config:
    """Phase 2's config: the recipe's, or sized to ``budget`` by a probe of phase 2 on this machine."""
    def train(c: Config, out: Path) -> dict:
        return train_fusion(w.costvolume(frames), w.ingest, out, init=w.encoder, cfg=c, split=None, overwrite=True,
                            resume=False, device="auto", run=probe_run())

    return budgeted(cfg, budget, "train_fusion", res, r, lambda c, run: budget.phase2(c, w.ingest, train, run))


def detector_steps(w: Workdir, cfg: Config, frames: int, fusion: Path, budget: Budget | None = None) -> list[Step]:
    """costvolume over ``frames`` history frames and phase 2 into ``fusion`` (its steps sized to ``budget``)."""
    cv = w.costvolume(frames)
    return [
        ("costvolume", lambda: stores.state(cv),
         lambda r, res: costvolume(w.features, w.ingest, w.encoder, frames, cv, overwrite=False, resume=res,
                                   device="auto", run=r)),
        ("train", lambda: phase2_state(fusion, trained=cfg.train_fusion.encoder == "trained"),
         lambda r, res: train_fusion(cv, w.ingest, fusion, init=w.encoder,
                                     cfg=fusion_config(w, cfg, frames, budget, r, res), split=None,
                                     overwrite=False, resume=res, device="auto", run=r)),
    ]


def run_steps(steps: list[Step], quiet: bool) -> dict:
    """Run each step not yet complete (its state read just before it: earlier ones may have rerun); an
    interrupted one resumes."""
    summaries = {}
    for name, state_of, step in steps:
        run, state = StageRun(name, quiet), state_of()
        if state:
            run.say("complete, reusing it")
            continue
        summaries[name] = step(run, state is False)
    return summaries


def evaluate_fusion(w: Workdir, frames: int, fusion: Path, out: Path, quiet: bool) -> dict:
    """``sfcli eval`` of ``fusion`` on its costvolume, into ``out`` (rewritten); an end-to-end phase 2 with its
    fine-tuned encoder (the current keyframe from the images, as it trained)."""
    tuned = history_encoder_of(load_fusion_checkpoint(fusion)) is not None
    return evaluate(w.ingest, out, split=None, costvolume_url=w.costvolume(frames), checkpoint=fusion,
                    submission=None, device="auto", run=StageRun("eval", quiet), overwrite=True,
                    encoder=fine_tuned_encoder_path(fusion) if tuned else None)


def demo(workdir: Path, cfg: Config, quiet: bool = False, frames: int = 16, dataset: Dataset | None = None, *,
         budget_s: float | None = None) -> dict:
    """``sfcli demo``: every stage on ``cfg``, reusing stages already complete in ``workdir``; with ``dataset`` on
    that nuScenes copy (trained on its ``*train`` split, evaluated on its ``*val`` split) instead of synth's world;
    with ``budget_s`` both training phases sized to finish within that many seconds (``budget.json``)."""
    if dataset is not None:
        require_version(dataset.root, dataset.version)
    w = Workdir(Path(workdir), Path(workdir))
    w.root.mkdir(parents=True, exist_ok=True)
    budget = Budget(budget_s, w.root / "budget.json") if budget_s is not None else None
    fusion = w.root / "fusion.pt"
    steps = upstream_steps(w, cfg, dataset, budget) + detector_steps(w, cfg, frames, fusion, budget)
    summaries = run_steps(steps, quiet)
    summaries["eval"] = evaluate_fusion(w, frames, fusion, w.root / "eval", quiet)
    shown = f"preview {w.data / 'preview.png'}; " if dataset is None else ""
    say = StageRun("demo", quiet).say
    say(f"{shown}metrics, plots and renders in {w.root / 'eval'}")
    if budget is not None:
        say(f"{budget.seconds - budget.left():.0f} s of a {budget.seconds:.0f} s budget ({budget.record})")
        summaries["budget"] = budget.finish()
    return summaries
