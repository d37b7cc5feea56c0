"""``sfcli demo``: every stage end to end on the embedded default config, reusing the stages already complete."""
from __future__ import annotations

from pathlib import Path

from pipelines.core import stores
from pipelines.core.config import Config
from pipelines.core.contract import StageRun
from pipelines.stages.common import checkpoint_state
from pipelines.stages.costvolume import costvolume
from pipelines.stages.evaluate import evaluate
from pipelines.stages.features import features
from pipelines.stages.ingest import ingest
from pipelines.stages.synth import synth, synth_state
from pipelines.stages.train import train_encoder, train_fusion


def demo(workdir: Path, cfg: Config, quiet: bool = False, frames: int = 16) -> dict:
    """``sfcli demo``: every stage on the embedded default, reusing stages already complete in ``workdir``."""
    w = Path(workdir)
    paths = {"data": w / "data", "ingest": str(w / "ingest.zarr"), "encoder": w / "encoder.pt",
             "features": str(w / "features.zarr"), "costvolume": str(w / f"costvolume-{frames}.zarr"),
             "head": w / "head.pt", "eval": w / "eval"}
    steps = [
        ("synth", lambda: synth_state(paths["data"]),
         lambda r, res: synth(paths["data"], cfg, preview=True, overwrite=False, resume=res, run=r)),
        ("ingest", lambda: stores.state(paths["ingest"]),
         lambda r, res: ingest(paths["data"], version=cfg.synth.version, split=None, out=paths["ingest"], cfg=cfg,
                               overwrite=False, resume=res, run=r)),
        ("train-encoder", lambda: checkpoint_state(paths["encoder"]),
         lambda r, res: train_encoder(paths["ingest"], paths["encoder"], cfg, split=None, overwrite=False, resume=res,
                                      device="auto", run=r)),
        ("features", lambda: stores.state(paths["features"]),
         lambda r, res: features(paths["ingest"], paths["encoder"], paths["features"], report=False, overwrite=False,
                                 resume=res, device="auto", run=r)),
        ("costvolume", lambda: stores.state(paths["costvolume"]),
         lambda r, res: costvolume(paths["features"], paths["ingest"], paths["encoder"], frames,
                                   paths["costvolume"], overwrite=False, resume=res, device="auto", run=r)),
        ("train", lambda: checkpoint_state(paths["head"]),
         lambda r, res: train_fusion(paths["costvolume"], paths["ingest"], paths["head"], init=paths["encoder"],
                                     cfg=cfg, split=None, overwrite=False, resume=res, device="auto", run=r)),
    ]
    summaries = {}
    for name, state_of, step in steps:  # each state is read just before its stage (earlier ones may rerun)
        run, state = StageRun(name, quiet), state_of()
        if state:
            run.say("complete, reusing it")
            continue
        summaries[name] = step(run, state is False)
    summaries["eval"] = evaluate(paths["ingest"], paths["eval"], split=None, costvolume_url=paths["costvolume"],
                                 checkpoint=paths["head"], submission=None,
                                 device="auto", run=StageRun("eval", quiet), overwrite=True)
    StageRun("demo", quiet).say(f"preview {paths['data'] / 'preview.png'}; metrics, plots and renders in "
                                f"{paths['eval']}")
    return summaries
