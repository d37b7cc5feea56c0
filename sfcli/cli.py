"""The ``sfcli`` command line: parse, load the config, call the stage in ``pipelines``. Nothing else."""
from __future__ import annotations

import enum
import functools
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

import typer
from typer.core import TyperGroup

try:
    from typer._click.exceptions import UsageError  # typer vendors click from 0.2x on
except ImportError:                                  # older typer: click itself
    from click.exceptions import UsageError

# Each command imports its stage module inside its body: importing the stages (torch, zarr, cv2) takes 2.6 s
# on the 2-core machine against 0.16 s for the CLI itself, so `sfcli --help` and refusals of bad flags stay fast.
from pipelines.core.config import Config, apply_overrides, load_config, replace_section
from pipelines.core.contract import StageError, StageRun, fail, maybe_profile

GLOBAL_FLAGS = ("--debug", "--quiet", "-q")   # options of sfcli itself, taken wherever they stand on the line
REMOVED_FLAGS = {   # (command, removed spelling) -> today's
    **{(c, "--checkpoint"): "--encoder" for c in ("features", "costvolume", "detect", "export")},
    ("eval", "--checkpoint"): "--fusion", ("detect", "--head"): "--fusion", ("export", "--head"): "--fusion",
    ("synth", "--frames"): "--keyframes", ("ingest", "--version"): "--table-version",
    ("demo", "--version"): "--table-version", ("demo", "--schedule"): "--recipe",
    **{(c, "--dataroot"): "--images-root" for c in ("train", "features", "detect")},
}


class Stage(enum.StrEnum):
    encoder = "encoder"   # phase 1: images
    fusion = "fusion"     # phase 2: history fusion on the history store


class Runtime(enum.StrEnum):
    torch = "torch"
    onnx = "onnx"


class MissingCamera(enum.StrEnum):
    fail = "fail"
    skip = "skip"


class Layout(enum.StrEnum):
    shared = "shared"
    dense = "dense"


class Device(enum.StrEnum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Recipe(enum.StrEnum):
    demo = "demo"
    long = "long"


def removed_flag(command: str, args: list[str]) -> str | None:
    """The refusal of the first removed spelling among ``command``'s ``args`` (None when there is none)."""
    for i, a in enumerate(args):
        flag = a.split("=", 1)[0]
        if (command, flag) in REMOVED_FLAGS:
            return f"{command} {flag} was renamed: use {REMOVED_FLAGS[command, flag]}"
        if command == "train" and flag == "--stage" and "head" in (a.partition("=")[2], *args[i + 1:i + 2]):
            return "train --stage head was renamed: use --stage fusion"
    return None


def command_index(args: list[str]) -> int:
    """Where the command stands in sfcli's ``args`` (its own options take no value); ``len(args)`` without one."""
    return next((i for i, a in enumerate(args) if not a.startswith("-")), len(args))


def hoisted(args: list[str]) -> list[str]:
    """``args`` with sfcli's own flags moved before the command (``sfcli train -q`` = ``sfcli -q train``)."""
    cmd = command_index(args)
    moved = [a for a in args[cmd:] if a in GLOBAL_FLAGS]
    return args[:cmd] + moved + [a for a in args[cmd:] if a not in GLOBAL_FLAGS]


class SfcliGroup(TyperGroup):
    """The command group: sfcli's own flags anywhere on the line; removed spellings refused in one line."""

    def parse_args(self, ctx: typer.Context, args: list[str]) -> list[str]:
        args = hoisted(list(args))
        i = command_index(args)
        why = removed_flag(args[i], args[i + 1:]) if i < len(args) else None
        if why:
            fail(why)
            ctx.exit(2)
        return super().parse_args(ctx, args)

    def invoke(self, ctx: typer.Context):
        """A command's bad option or value: one line naming it (click's usage block otherwise)."""
        try:
            return super().invoke(ctx)
        except UsageError as e:
            fail(f"{e.ctx.info_name if e.ctx else 'sfcli'}: {e.format_message()}")
            ctx.exit(2)


app = typer.Typer(cls=SfcliGroup, add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  rich_markup_mode=None)
FLAGS = {"debug": False, "quiet": False}   # sfcli's own flags, set by :func:`main_options` before a command runs


def print_version(value: bool) -> None:
    """``sfcli --version``: the package's version."""
    if value:
        from pipelines import __version__

        typer.echo(f"sfcli {__version__}")
        raise typer.Exit()


@app.callback()
def main_options(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars or summary."),
    version: bool = typer.Option(False, "--version", callback=print_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """SOLOFusion, staged: synth -> ingest -> train --stage encoder -> features -> costvolume -> train -> eval.
    Every stage reads and writes explicit stores; --debug and --quiet may stand anywhere on the line."""
    FLAGS.update(debug=debug, quiet=quiet)

ConfigOpt = typer.Option(None, "--config", "-c", help="TOML config (defaults: the embedded synthetic config).",
                         dir_okay=False)
SetOpt = typer.Option(None, "--set", metavar="SECTION.KEY=VALUE",
                      help="section.key=value: override one config key (repeatable), type-checked "
                                          "like the file and saved in the resolved config beside the output.")
OverwriteOpt = typer.Option(False, "--overwrite", help="Replace an existing output.")
ResumeOpt = typer.Option(False, "--resume", help="Continue an interrupted run.")
ProfileOpt = typer.Option(False, "--profile", help="Write a torch profiler trace (chrome JSON) beside the output.")
ShardOpt = typer.Option(None, "--shard", help="i/n: write only scenes i, i+n, ... (job arrays; every shard shares "
                                              "OUT, the last to finish marks it complete). Under torchrun each "
                                              "rank takes its own.")


def resolved_config(path: Path | None, overrides: list[str] | None) -> Config:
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
        debug = FLAGS["debug"]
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


DeviceOpt = typer.Option(Device.auto, help="Where to run: auto is CUDA when present.")
ImagesRootOpt = typer.Option(None, "--images-root", help="Read the images under this folder instead of the dataset "
                                                         "root the ingest store recorded (the dataset moved, or "
                                                         "another machine).")
EncoderOpt = typer.Option(Path("work/encoder.pt"), "--encoder", help="Phase-1 (encoder) checkpoint.")
FusionOpt = typer.Option(Path("work/fusion.pt"), "--fusion", help="Phase-2 (fusion) checkpoint.")
HISTORY = "work/costvolume-16.zarr"   # what `sfcli costvolume` writes at its default T = 16


def quiet_run(name: str) -> StageRun:
    """The stage's progress reporter, silent under ``sfcli --quiet``."""
    return StageRun(name, FLAGS["quiet"])


@app.command()
@stage_command
def synth(
    out: Path = typer.Argument(..., help="Dataset root to write (nuScenes layout)."),
    config: Path | None = ConfigOpt,
    set_: list[str] | None = SetOpt,
    scenes: int | None = typer.Option(None, help="Number of scenes (overrides the config's scenes)."),
    keyframes: int | None = typer.Option(None, help="Keyframes per scene (overrides the config's keyframes)."),
    seed: int | None = typer.Option(None, help="Random seed."),
    image_scale: float | None = typer.Option(None, help="Image size as a fraction of 1600x900."),
    preview: bool = typer.Option(False, "--preview", help="Also write OUT/preview.png (a contact sheet)."),
    workers: int | None = typer.Option(None, "--workers", min=1, help="Rendering processes, one scene each at a "
                                          "time (default: one per core); the files are the same for any number."),
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
) -> None:
    """Render a synthetic nuScenes-format world into OUT."""
    from pipelines.stages import synth as stage

    cfg = replace_section(resolved_config(config, set_), "synth", scenes=scenes, keyframes=keyframes, seed=seed,
                          image_scale=image_scale)
    stage.synth(out, cfg, preview=preview, overwrite=overwrite, resume=resume, run=quiet_run("synth"),
                workers=workers)


@app.command()
@stage_command
def ingest(
    dataroot: Path = typer.Argument(..., help="nuScenes-format dataset root."),
    table_version: str | None = typer.Option(None, "--table-version", help="Table version, e.g. v1.0-mini "
                                                "(default: the only one there)."),
    split: str | None = typer.Option(None, help="Keep only this split (official or from splits.json)."),
    out: str = typer.Option("work/ingest.zarr", help="Output store (path or fsspec URL)."),
    config: Path | None = ConfigOpt,
    set_: list[str] | None = SetOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
) -> None:
    """Index a nuScenes-format dataset into ingest.zarr (keyframes, calibration, poses, GT, LiDAR depth)."""
    from pipelines.stages import ingest as stage

    stage.ingest(dataroot, version=table_version, split=split, out=out, cfg=resolved_config(config, set_),
                 overwrite=overwrite, resume=resume, run=quiet_run("ingest"))


@app.command()
@stage_command
def train(
    stage: Stage = typer.Option(Stage.fusion, help="encoder: phase 1 on the images; fusion: phase 2, history "
                                "fusion + BEV encoder + head on the history store."),
    ingest: str = typer.Option("work/ingest.zarr", help="Ingest store."),
    costvolume: str = typer.Option(HISTORY, help="History store (phase 2)."),
    out: Path | None = typer.Option(None, help="Checkpoint to write (default work/encoder.pt, or work/fusion.pt "
                                       "for phase 2)."),
    init: Path | None = typer.Option(None, help="Phase 2: initialise matching weights from this checkpoint."),
    split: str | None = typer.Option(None, help="Training split (default: the store's *train split)."),
    images_root: str | None = ImagesRootOpt,
    eval_every: int | None = typer.Option(None, "--eval-every", min=0, help="Score the held-out *val split (mAP, "
                                             "NDS, mATE) every N steps and at the end; logged and drawn beside the "
                                             "losses (default: the config's eval_every)."),
    config: Path | None = ConfigOpt,
    set_: list[str] | None = SetOpt,
    device: Device = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    profile: bool = ProfileOpt,
) -> None:
    """Train phase 1 (--stage encoder) or phase 2 (--stage fusion, the default)."""
    from pipelines.stages import train as train_stage

    out = out or Path("work/encoder.pt" if stage is Stage.encoder else "work/fusion.pt")
    cfg = resolved_config(config, set_)
    with maybe_profile(profile, trace_path(out) if profile else ""):
        if stage is Stage.encoder:
            train_stage.train_encoder(ingest, out, cfg, split=split, overwrite=overwrite, resume=resume,
                                      device=device.value, run=quiet_run("train-encoder"), dataroot=images_root,
                                      eval_every=eval_every)
        else:
            train_stage.train_fusion(costvolume, ingest, out, init=init, cfg=cfg, split=split, overwrite=overwrite,
                                     resume=resume, device=device.value, run=quiet_run("train"), eval_every=eval_every,
                                     dataroot=images_root)


@app.command()
@stage_command
def features(
    ingest: str = typer.Option("work/ingest.zarr", help="Ingest store."),
    encoder: Path = EncoderOpt,
    out: str = typer.Option("work/features.zarr", help="Output store (path or fsspec URL)."),
    depth_report: bool = typer.Option(False, "--depth-report", help="Also measure depth against LiDAR."),
    images_root: str | None = ImagesRootOpt,
    device: Device = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    shard: str | None = ShardOpt,
    profile: bool = ProfileOpt,
) -> None:
    """Encode every keyframe with the frozen phase-1 encoder into features.zarr."""
    from pipelines.stages import features as stage

    with maybe_profile(profile, trace_path(out, shard) if profile else ""):
        stage.features(ingest, encoder, out, report=depth_report, overwrite=overwrite, resume=resume,
                       device=device.value, run=quiet_run("features"), shard=shard, dataroot=images_root)


@app.command()
@stage_command
def costvolume(
    frames: int = typer.Option(16, help="T, the number of previous keyframes per sample (0: no history)."),
    features: str = typer.Option("work/features.zarr", help="Features store."),
    ingest: str = typer.Option("work/ingest.zarr", help="Ingest store."),
    encoder: Path = EncoderOpt,
    out: str | None = typer.Option(None, help="Output history store (default work/costvolume-T.zarr)."),
    layout: Layout = typer.Option(Layout.shared, help="shared: each keyframe's map stored once, with every "
                                  "sample's slots and warps (volumes assembled on read, ~1/(T+1) the size); dense: "
                                  "every sample's assembled (T+1) x C x H x W volume."),
    device: Device = DeviceOpt,
    overwrite: bool = OverwriteOpt,
    resume: bool = ResumeOpt,
    shard: str | None = ShardOpt,
    profile: bool = ProfileOpt,
) -> None:
    """Build the history store: per sample, the current BEV map plus T previous maps warped into its frame."""
    from pipelines.stages import costvolume as stage

    out = out or f"work/costvolume-{frames}.zarr"
    with maybe_profile(profile, trace_path(out, shard) if profile else ""):
        stage.costvolume(features, ingest, encoder, frames, out, overwrite=overwrite, resume=resume,
                         device=device.value, run=quiet_run("costvolume"), shard=shard, layout=layout.value)


@app.command()
@stage_command
def potential(
    out: Path = typer.Option(..., help="Output folder: figures, potential.json, potential_grids.npz."),
    ingest: str | None = typer.Option(None, help="Ingest store: real ego poses and GT centres for the table of "
                                                    "centres reaching one pixel."),
    frames: int = typer.Option(16, help="T, the largest time difference (keyframes) and history aggregated."),
    stride: int = typer.Option(16, help="Feature stride of the centre table (image pixels per feature pixel)."),
    rig: Path | None = typer.Option(None, help="Rig JSON in the embedded nuScenes rig's format (default: that "
                                                  "rig).", dir_okay=False),
) -> None:
    """Localization potential (paper section 3): best time difference, gain over one frame, centres reaching 1 px."""
    from pipelines.stages import potential as stage

    stage.potential(out, ingest=ingest, frames=frames, stride=stride, rig=rig, run=quiet_run("potential"))


@app.command("eval")
@stage_command
def eval_(
    ingest: str = typer.Option("work/ingest.zarr", help="Ingest store (GT)."),
    costvolume: str = typer.Option(HISTORY, help="History store to predict from."),
    fusion: Path = FusionOpt,
    submission: Path | None = typer.Option(None, help="Evaluate this submission JSON instead of --fusion on "
                                              "--costvolume (any tool's)."),
    out: Path = typer.Option(Path("work/eval"), help="Output folder."),
    split: str | None = typer.Option(None, help="Evaluated split (default: the store's *val split)."),
    encoder: Path | None = typer.Option(None, "--encoder", help="An end-to-end phase 2's fine-tuned encoder "
                                           "(fusion.encoder.pt): the current keyframe from its images through it, "
                                           "only the history from --costvolume (which may be the one it trained on)."),
    images_root: str | None = ImagesRootOpt,
    device: Device = DeviceOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """nuScenes detection metrics (mAP, TP errors, NDS) with plots and BEV renders."""
    from pipelines.stages import evaluate as stage

    model = (None, None) if submission is not None else (costvolume, fusion)
    stage.evaluate(ingest, out, split=split, costvolume_url=model[0], checkpoint=model[1], submission=submission,
                   device=device.value, run=quiet_run("eval"), overwrite=overwrite, encoder=encoder,
                   dataroot=images_root)


@app.command()
@stage_command
def detect(
    ingest: str = typer.Option("work/ingest.zarr", help="Ingest store (calibration, poses, scene order; GT)."),
    encoder: Path | None = typer.Option(None, "--encoder", help="Phase-1 (encoder) checkpoint (torch runtime "
                                           "default: work/encoder.pt; with --runtime onnx: checked against the "
                                           "export)."),
    fusion: Path | None = typer.Option(None, "--fusion", help="Phase-2 (fusion) checkpoint, its T sets the "
                                          "history (torch runtime default: work/fusion.pt)."),
    out: Path = typer.Option(Path("work/detect"), help="Output folder."),
    split: str | None = typer.Option(None, help="Walked split (default: the store's *val split)."),
    scene: list[str] | None = typer.Option(None, "--scene", help="Only this scene of the split (repeatable; "
                                              "no metric then)."),
    video: bool = typer.Option(False, "--video", help="One MP4 per scene: BEV predictions + GT beside the cameras."),
    runtime: Runtime = typer.Option(Runtime.torch, help="torch, or onnx: the graphs of an `sfcli export` folder "
                                    "(--model) run by ONNX Runtime on the CPU."),
    model: Path | None = typer.Option(None, help="With --runtime onnx: the `sfcli export` folder."),
    missing_camera: MissingCamera = typer.Option(MissingCamera.fail, help="An unreadable or missing image: stop "
                                                 "(fail, for evaluation) or detect that frame without the camera "
                                                 "(skip: listed in timing.json, one warning each)."),
    images_root: str | None = ImagesRootOpt,
    device: Device = DeviceOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Streaming detection from the camera images, frame by frame, keeping its own history (no cache stores)."""
    from pipelines.stages import detect as stage

    stage.detect(ingest, encoder, fusion, out, split=split, scenes=scene, device=device.value, video=video,
                 runtime=runtime.value, model=model, overwrite=overwrite, dataroot=images_root,
                 missing_camera=missing_camera.value, run=quiet_run("detect"))


@app.command()
@stage_command
def export(
    encoder: Path = EncoderOpt,
    fusion: Path = typer.Option(Path("work/fusion.pt"), "--fusion", help="Phase-2 (fusion) checkpoint trained on "
                                "this encoder's maps."),
    out: Path = typer.Option(Path("work/onnx"), help="Output folder: frame.onnx, fusion.onnx, config.toml, "
                             "manifest.json."),
    opset: int = typer.Option(18, help="ONNX opset (18 or newer)."),
    overwrite: bool = OverwriteOpt,
) -> None:
    """Export the per-frame and fusion graphs to ONNX with the manifest of the streaming loop (needs the export
    extra)."""
    from pipelines.stages.export import export as stage

    stage(encoder, fusion, out, opset=opset, overwrite=overwrite, run=quiet_run("export"))


@app.command()
@stage_command
def inspect(
    path: str = typer.Argument(..., help="A store, checkpoint or dataset root."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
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
    recipe: Recipe | None = typer.Option(None, "--recipe", help="Shipped recipe: demo (the default, ~15 min on "
                                            "2 CPU cores) or long (~1 h)."),
    config: Path | None = ConfigOpt,
    set_: list[str] | None = SetOpt,
    dataroot: Path | None = typer.Option(None, help="A real nuScenes copy to run on instead of the synthetic "
                                            "world (recipe: configs/nuscenes-mini.toml unless --config)."),
    table_version: str = typer.Option("v1.0-mini", "--table-version", help="With --dataroot: the table version "
                                      "(trains on its *train split, evaluates on its *val split)."),
    budget: str | None = typer.Option(None, help="Wall-clock budget (15m, 900s, 1h) the training phases are "
                                         "sized to on this machine, or none for the recipe's steps. Default: 15m "
                                         "for the demo recipe, none for --recipe long, --config, --dataroot."),
) -> None:
    """Everything, end to end, on the embedded default config (or a --recipe's), or on a real nuScenes copy."""
    from pipelines.stages import demo as stage

    dataset = stage.Dataset(dataroot, table_version) if dataroot is not None else None
    name = recipe.value if recipe is not None else None
    cfg = stage.choose_config(name, config, dataset)
    budget_s = stage.budget_for(budget, name, config, dataset)
    stage.demo(workdir, apply_overrides(cfg, set_ or ()), quiet=FLAGS["quiet"], dataset=dataset, budget_s=budget_s)


def main() -> None:
    """Console entry point."""
    app()


if __name__ == "__main__":
    main()
