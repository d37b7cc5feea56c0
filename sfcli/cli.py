"""The ``sfcli`` command line: parse, load the config, call the stage in ``pipelines``. Nothing else."""
from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Callable, Optional

import typer

# Each command imports its stage module inside its body: importing the stages (torch, zarr, cv2) takes 2.6 s
# on the 2-core machine against 0.16 s for the CLI itself, so `sfcli --help` and refusals of bad flags stay fast.
from pipelines.core.config import Config, apply_overrides, load_config, replace_section
from pipelines.core.contract import StageError, StageRun, fail, maybe_profile

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="SOLOFusion, staged: synth -> ingest -> train --stage encoder -> features -> costvolume -> "
                       "train -> eval. Every stage reads and writes explicit stores.")

ConfigOpt = typer.Option(None, "--config", "-c", help="TOML config (defaults: the embedded synthetic config).",
                         dir_okay=False)
SetOpt = typer.Option(None, "--set", metavar="SECTION.KEY=VALUE",
                      help="section.key=value: override one config key (repeatable), type-checked "
                                          "like the file and saved in the resolved config beside the output.")
OverwriteOpt = typer.Option(False, "--overwrite", help="Replace an existing output.")
ResumeOpt = typer.Option(False, "--resume", help="Continue an interrupted run.")
DebugOpt = typer.Option(False, "--debug", help="Show tracebacks.")
QuietOpt = typer.Option(False, "--quiet", "-q", help="No progress bars or summary.")
ProfileOpt = typer.Option(False, "--profile", help="Write a torch profiler trace (chrome JSON) beside the output.")
ShardOpt = typer.Option(None, "--shard", help="i/n: write only scenes i, i+n, ... (job arrays; every shard shares "
                                              "OUT, the last to finish marks it complete). Under torchrun each "
                                              "rank takes its own.")


def resolved_config(path: Optional[Path], overrides: Optional[list[str]]) -> Config:
    """The config file (or the embedded default) with the ``--set`` overrides applied."""
    return apply_overrides(load_config(path), overrides or ())


def trace_path(out: str | Path, shard: str | None = None) -> str:
    """Where ``--profile`` writes its trace: beside a local (or file://) output, one per torchrun rank or
    ``--shard``; refused for other URLs."""
    s = str(out)
    s = s[len("file://"):] if s.startswith("file://") else s
    if "://" in s:
        raise StageError(f"--profile: {out} is not a local path; the trace is written beside the output, so use a "
                         f"local --out to profile")
    rank = os.environ.get("RANK") if int(os.environ.get("WORLD_SIZE", "1")) > 1 else None
    part = f".rank{rank}" if rank is not None else f".shard{shard.replace('/', 'of')}" if shard else ""
    return s + part + ".trace.json"


def stage_command(fn: Callable) -> Callable:
    """Run a command body, turning StageError into one line + exit code 2 (traceback only with --debug)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        debug = kwargs.get("debug", False)
        try:
            return fn(*args, **kwargs)
        except StageError as e:
            if debug:
                raise
            fail(str(e))
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            fail("interrupted; rerun with --resume to continue")
            raise typer.Exit(130) from None
        except Exception as e:  # noqa: BLE001 - one line for users; the traceback with --debug
            if debug:
                raise
            fail(f"internal error: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
                 f"(rerun with --debug for the traceback)")
            raise typer.Exit(1) from None
        finally:
            leave_process_group()
    return wrapper


def leave_process_group() -> None:
    """End the torchrun process group a stage started (nothing when none was)."""
    if "pipelines.core.distributed" in sys.modules:
        sys.modules["pipelines.core.distributed"].leave()


@app.command()
@stage_command
def synth(
    out: Path = typer.Argument(..., help="Dataset root to write (nuScenes layout)."),
    config: Optional[Path] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    scenes: Optional[int] = typer.Option(None, help="Number of scenes (overrides [synth] scenes)."),
    frames: Optional[int] = typer.Option(None, help="Keyframes per scene."),
    seed: Optional[int] = typer.Option(None, help="Random seed."),
    image_scale: Optional[float] = typer.Option(None, help="Image size as a fraction of 1600x900."),
    preview: bool = typer.Option(False, "--preview", help="Also write OUT/preview.png (a contact sheet)."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Rendering processes, one scene each at a "
                                          "time (default: one per core); the files are the same for any number."),
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Render a synthetic nuScenes-format world into OUT."""
    from pipelines.stages import synth as stage

    cfg = replace_section(resolved_config(config, set_), "synth", scenes=scenes, frames=frames, seed=seed,
                          image_scale=image_scale)
    stage.synth(out, cfg, preview=preview, overwrite=overwrite, resume=resume, run=StageRun("synth", quiet),
                workers=workers)


@app.command()
@stage_command
def ingest(
    dataroot: Path = typer.Argument(..., help="nuScenes-format dataset root."),
    version: Optional[str] = typer.Option(None, help="Table version, e.g. v1.0-mini (default: the only one there)."),
    split: Optional[str] = typer.Option(None, help="Keep only this split (official or from splits.json)."),
    out: str = typer.Option("work/ingest.zarr", help="Output store (path or fsspec URL)."),
    config: Optional[Path] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Index a nuScenes-format dataset into ingest.zarr (frames, calibration, poses, GT, LiDAR depth)."""
    from pipelines.stages import ingest as stage

    stage.ingest(dataroot, version=version, split=split, out=out, cfg=resolved_config(config, set_),
                 overwrite=overwrite,
                 resume=resume,
                  run=StageRun("ingest", quiet))


DeviceOpt = typer.Option("auto", help="auto (CUDA when present), cpu or cuda.")
DatarootOpt = typer.Option(None, "--dataroot", help="Read the images under this dataset root instead of the one the "
                                                    "ingest store recorded (the dataset moved, or another machine).")


@app.command()
@stage_command
def train(
    stage: str = typer.Option("fusion", help="encoder (phase 1: images) or fusion (phase 2: history fusion + BEV "
                                             "encoder + head on cached volumes; 'head' is its old name)."),
    ingest: str = typer.Option("work/ingest.zarr", help="ingest store."),
    costvolume: Optional[str] = typer.Option(None, help="costvolume store (phase 2)."),
    out: Path = typer.Option(None, help="Checkpoint to write (default work/encoder.pt, or work/fusion.pt for phase 2)."),
    init: Optional[Path] = typer.Option(None, help="Phase 2: initialise matching weights from this checkpoint."),
    split: Optional[str] = typer.Option(None, help="Training split (default: the store's *train split)."),
    dataroot: Optional[str] = DatarootOpt,
    eval_every: Optional[int] = typer.Option(None, "--eval-every", min=0, help="Score the held-out *val split (mAP, "
                                             "NDS, mATE) every N steps and at the end; logged and drawn beside the "
                                             "losses (default: the config's eval_every)."),
    config: Optional[Path] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    device: str = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    profile: bool = ProfileOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Train phase 1 (--stage encoder) or phase 2 (--stage fusion, the default)."""
    from pipelines.stages import train as train_stage

    if stage not in ("encoder", "fusion", "head"):
        raise StageError(f"--stage {stage}: expected 'encoder' or 'fusion'")
    out = out or Path("work/encoder.pt" if stage == "encoder" else "work/fusion.pt")
    with maybe_profile(profile, trace_path(out) if profile else ""):
        if stage == "encoder":
            train_stage.train_encoder(ingest, out, resolved_config(config, set_), split=split, overwrite=overwrite,
                                      resume=resume, device=device, run=StageRun("train-encoder", quiet),
                                      dataroot=dataroot, eval_every=eval_every)
        elif costvolume is None:
            raise StageError("--costvolume is required for phase 2 (sfcli costvolume writes it)")
        else:
            train_stage.train_fusion(costvolume, ingest, out, init=init, cfg=resolved_config(config, set_), split=split,
                                     overwrite=overwrite, resume=resume, device=device, run=StageRun("train", quiet),
                                     eval_every=eval_every)


@app.command()
@stage_command
def features(
    ingest: str = typer.Option("work/ingest.zarr", help="ingest store."),
    checkpoint: Path = typer.Option(Path("work/encoder.pt"), help="Phase-1 encoder checkpoint."),
    out: str = typer.Option("work/features.zarr", help="Output store (path or fsspec URL)."),
    depth_report: bool = typer.Option(False, "--depth-report", help="Also measure depth against LiDAR."),
    dataroot: Optional[str] = DatarootOpt,
    device: str = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    shard: Optional[str] = ShardOpt,
    profile: bool = ProfileOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Encode every keyframe with the frozen phase-1 encoder into features.zarr."""
    from pipelines.stages import features as stage

    with maybe_profile(profile, trace_path(out, shard) if profile else ""):
        stage.features(ingest, checkpoint, out, report=depth_report, overwrite=overwrite, resume=resume, device=device,
                        run=StageRun("features", quiet), shard=shard, dataroot=dataroot)


@app.command()
@stage_command
def costvolume(
    frames: int = typer.Option(16, help="T, the number of previous keyframes per sample (0: no history)."),
    features: str = typer.Option("work/features.zarr", help="features store."),
    ingest: str = typer.Option("work/ingest.zarr", help="ingest store."),
    checkpoint: Path = typer.Option(Path("work/encoder.pt"), help="Phase-1 encoder checkpoint."),
    out: Optional[str] = typer.Option(None, help="Output store (default work/costvolume-T.zarr)."),
    layout: str = typer.Option("frames", help="frames: each keyframe's map once plus every sample's slots and "
                               "warps (volumes assembled on read, ~1/(T+1) the size); dense: every sample's "
                               "assembled [T+1, C, H, W] volume."),
    device: str = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    shard: Optional[str] = ShardOpt,
    profile: bool = ProfileOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Build per-sample BEV history: the current map plus T previous maps warped into its frame."""
    from pipelines.stages import costvolume as stage

    out = out or f"work/costvolume-{frames}.zarr"
    with maybe_profile(profile, trace_path(out, shard) if profile else ""):
        stage.costvolume(features, ingest, checkpoint, frames, out, overwrite=overwrite, resume=resume, device=device,
                         run=StageRun("costvolume", quiet), shard=shard, layout=layout)


@app.command()
@stage_command
def potential(
    out: Path = typer.Option(..., help="Output folder: figures, potential.json, potential_grids.npz."),
    ingest: Optional[str] = typer.Option(None, help="ingest store: real ego poses and GT centres for the table of "
                                                    "centres reaching one pixel."),
    frames: int = typer.Option(16, help="T, the largest time difference (keyframes) and history aggregated."),
    stride: int = typer.Option(16, help="Feature stride of the centre table (image pixels per feature pixel)."),
    rig: Optional[Path] = typer.Option(None, help="Rig JSON in the embedded nuScenes rig's format (default: that "
                                                  "rig).", dir_okay=False),
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Localization potential (paper section 3): best time difference, gain over one frame, centres reaching 1 px."""
    from pipelines.stages import potential as stage

    stage.potential(out, ingest=ingest, frames=frames, stride=stride, rig=rig, run=StageRun("potential", quiet))


@app.command("eval")
@stage_command
def eval_(
    ingest: str = typer.Option("work/ingest.zarr", help="ingest store (GT)."),
    costvolume: Optional[str] = typer.Option(None, help="costvolume store to predict from."),
    checkpoint: Optional[Path] = typer.Option(None, help="Phase-2 (fusion) checkpoint."),
    submission: Optional[Path] = typer.Option(None, help="Evaluate this submission JSON instead (any tool's)."),
    out: Path = typer.Option(Path("work/eval"), help="Output folder."),
    split: Optional[str] = typer.Option(None, help="Evaluated split (default: the store's *val split)."),
    device: str = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """nuScenes detection metrics (mAP, TP errors, NDS) with plots and BEV renders."""
    from pipelines.stages import evaluate as stage

    stage.evaluate(ingest, out, split=split, costvolume_url=costvolume, checkpoint=checkpoint, submission=submission,
                   device=device, run=StageRun("eval", quiet), overwrite=overwrite)


@app.command()
@stage_command
def detect(
    ingest: str = typer.Option("work/ingest.zarr", help="ingest store (calibration, poses, scene order; GT)."),
    checkpoint: Optional[Path] = typer.Option(None, help="Phase-1 encoder checkpoint [torch runtime default: "
                                              "work/encoder.pt; with --runtime onnx: checked against the export]."),
    fusion: Optional[Path] = typer.Option(None, "--fusion", "--head", help="Phase-2 (fusion) checkpoint, its T sets "
                                          "the history [torch runtime default: work/fusion.pt; --head is its old "
                                          "name]."),
    out: Path = typer.Option(Path("work/detect"), help="Output folder."),
    split: Optional[str] = typer.Option(None, help="Walked split (default: the store's *val split)."),
    scene: Optional[list[str]] = typer.Option(None, "--scene", help="Only this scene of the split (repeatable; "
                                              "no metric then)."),
    video: bool = typer.Option(False, "--video", help="One MP4 per scene: BEV predictions + GT beside the cameras."),
    runtime: str = typer.Option("torch", help="torch, or onnx: the graphs of an `sfcli export` folder (--model) run "
                                "by ONNX Runtime on the CPU."),
    model: Optional[Path] = typer.Option(None, help="With --runtime onnx: the `sfcli export` folder."),
    dataroot: Optional[str] = DatarootOpt,
    device: str = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Streaming detection from the camera images, frame by frame, keeping its own history (no cache stores)."""
    from pipelines.stages import detect as stage

    stage.detect(ingest, checkpoint, fusion, out, split=split, scenes=scene, device=device, video=video,
                 runtime=runtime, model=model, overwrite=overwrite, dataroot=dataroot, run=StageRun("detect", quiet))


@app.command()
@stage_command
def export(
    checkpoint: Path = typer.Option(Path("work/encoder.pt"), help="Phase-1 encoder checkpoint."),
    fusion: Path = typer.Option(Path("work/fusion.pt"), "--fusion", "--head", help="Phase-2 (fusion) checkpoint "
                                "trained on this encoder's maps (--head is its old name)."),
    out: Path = typer.Option(Path("work/onnx"), help="Output folder: frame.onnx, fusion.onnx, config.toml, "
                             "manifest.json."),
    opset: int = typer.Option(18, help="ONNX opset (18 or newer)."),
    overwrite: bool = OverwriteOpt,
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Export the per-frame and fusion graphs to ONNX with the manifest of the streaming loop (needs the export
    extra)."""
    from pipelines.stages.export import export as stage

    stage(checkpoint, fusion, out, opset=opset, overwrite=overwrite, run=StageRun("export", quiet))


@app.command()
@stage_command
def inspect(
    path: str = typer.Argument(..., help="A store, checkpoint or dataset root."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
    debug: bool = DebugOpt,
) -> None:
    """Describe what is in a store, checkpoint or dataset."""
    from pipelines.stages import inspection as inspect_mod

    info = inspect_mod.describe(path)
    if as_json:
        sys.stdout.write(json.dumps(info, indent=2, default=str) + "\n")
    else:
        inspect_mod.print_description(info)


@app.command()
@stage_command
def demo(
    workdir: Path = typer.Argument(Path("work/demo"), help="Work directory; completed stages are reused."),
    schedule: Optional[str] = typer.Option(None, "--schedule", help="Shipped recipe: demo (the default, ~15 min on "
                                           "2 CPU cores) or long (~1 h; README)."),
    config: Optional[Path] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    dataroot: Optional[Path] = typer.Option(None, help="A real nuScenes copy to run on instead of the synthetic "
                                            "world (recipe: configs/nuscenes-mini.toml unless --config)."),
    version: str = typer.Option("v1.0-mini", help="With --dataroot: the table version (trains on its *train "
                                "split, evaluates on its *val split)."),
    budget: Optional[str] = typer.Option(None, help="Wall-clock budget (15m, 900s, 1h) the training phases are "
                                         "sized to on this machine, or none for the recipe's steps. Default: 15m "
                                         "for the demo schedule, none for --schedule long, --config, --dataroot."),
    debug: bool = DebugOpt,
    quiet: bool = QuietOpt,
) -> None:
    """Everything, end to end, on the embedded default config (or a --schedule's), or on a real nuScenes copy."""
    from pipelines.stages import demo as stage

    dataset = stage.Dataset(dataroot, version) if dataroot is not None else None
    cfg = stage.choose_config(schedule, config, dataset)
    budget_s = stage.budget_for(budget, schedule, config, dataset)
    stage.demo(workdir, apply_overrides(cfg, set_ or ()), quiet=quiet, dataset=dataset, budget_s=budget_s)


def main() -> None:
    """Console entry point."""
    app()


if __name__ == "__main__":
    main()
