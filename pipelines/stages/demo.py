"""``sfcli demo``: every stage end to end on the embedded default config, reusing the stages already complete.

The work directory's layout (``data/``, ``ingest.zarr``, ``encoder.pt``, ``features.zarr``, then one detector's
``costvolume-<T>.zarr``, ``fusion.pt``, ``eval/``) is shared with ``benchmarks/ablate_frames.py``, which runs the
same upstream stages and one detector per history length.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pipelines.core import stores
from pipelines.core.config import Config, load_config, shipped_config
from pipelines.core.contract import StageError, StageRun
from pipelines.stages.common import checkpoint_state
from pipelines.stages.costvolume import costvolume
from pipelines.stages.evaluate import evaluate
from pipelines.stages.features import features
from pipelines.stages.ingest import ingest
from pipelines.stages.synth import synth, synth_state
from pipelines.stages.train import train_encoder, train_fusion

# ``sfcli demo --schedule NAME``: the shipped config each schedule runs (README, "The demo" and "The long recipe").
SCHEDULES = {"demo": "synthetic.toml", "long": "synthetic-long.toml"}

Step = tuple[str, Callable[[], object], Callable[[StageRun, bool], dict]]  # name, state, run(run, resume)


def schedule_config(name: str) -> Config:
    """The shipped config of a ``--schedule`` name."""
    if name not in SCHEDULES:
        raise StageError(f"--schedule {name}: unknown; choose one of {', '.join(SCHEDULES)}")
    return load_config(shipped_config(SCHEDULES[name]))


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


def upstream_steps(w: Workdir, cfg: Config) -> list[Step]:
    """synth, ingest, phase 1 and features: what every detector of a work directory shares."""
    return [
        ("synth", lambda: synth_state(w.data),
         lambda r, res: synth(w.data, cfg, preview=True, overwrite=False, resume=res, run=r)),
        ("ingest", lambda: stores.state(w.ingest),
         lambda r, res: ingest(w.data, version=cfg.synth.version, split=None, out=w.ingest, cfg=cfg,
                               overwrite=False, resume=res, run=r)),
        ("train-encoder", lambda: checkpoint_state(w.encoder),
         lambda r, res: train_encoder(w.ingest, w.encoder, cfg, split=None, overwrite=False, resume=res,
                                      device="auto", run=r)),
        ("features", lambda: stores.state(w.features),
         lambda r, res: features(w.ingest, w.encoder, w.features, report=False, overwrite=False, resume=res,
                                 device="auto", run=r)),
    ]


def detector_steps(w: Workdir, cfg: Config, frames: int, fusion: Path) -> list[Step]:
    """costvolume over ``frames`` history frames and phase 2 into ``fusion``."""
    cv = w.costvolume(frames)
    return [
        ("costvolume", lambda: stores.state(cv),
         lambda r, res: costvolume(w.features, w.ingest, w.encoder, frames, cv, overwrite=False, resume=res,
                                   device="auto", run=r)),
        ("train", lambda: checkpoint_state(fusion),
         lambda r, res: train_fusion(cv, w.ingest, fusion, init=w.encoder, cfg=cfg, split=None, overwrite=False,
                                     resume=res, device="auto", run=r)),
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
    """``sfcli eval`` of ``fusion`` on its costvolume, into ``out`` (rewritten)."""
    return evaluate(w.ingest, out, split=None, costvolume_url=w.costvolume(frames), checkpoint=fusion,
                    submission=None, device="auto", run=StageRun("eval", quiet), overwrite=True)


def demo(workdir: Path, cfg: Config, quiet: bool = False, frames: int = 16) -> dict:
    """``sfcli demo``: every stage on ``cfg``, reusing stages already complete in ``workdir``."""
    w = Workdir(Path(workdir), Path(workdir))
    fusion = w.root / "fusion.pt"
    summaries = run_steps(upstream_steps(w, cfg) + detector_steps(w, cfg, frames, fusion), quiet)
    summaries["eval"] = evaluate_fusion(w, frames, fusion, w.root / "eval", quiet)
    StageRun("demo", quiet).say(f"preview {w.data / 'preview.png'}; metrics, plots and renders in {w.root / 'eval'}")
    return summaries
