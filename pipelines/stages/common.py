"""Stage drivers: the stage contract (DESIGN section 8) around each stage's work.

Each driver claims its output (``--overwrite`` / ``--resume``), prints the size it is about to write,
runs the work under a :class:`StageRun`, saves the resolved config beside the output, marks the output
complete last, and prints the closing summary. The CLI calls only these.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipelines import __version__
from pipelines.core import stores
from pipelines.core.config import Config, config_to_dict, config_to_toml, fingerprint
from pipelines.core.contract import StageError, StageRun, atomic_dir, claim_output, dir_bytes, is_url

if TYPE_CHECKING:
    import torch
    import zarr

    from pipelines.core.distributed import World
    from pipelines.core.trainer import TrainPlan

SYNTH_RECORD = "sfcli-synth.json"
CONFIG_NAME = "sfcli-config.toml"


# ----------------------------------------------------------------------------- synth
def synth_state(out: Path) -> bool | None:
    """None if nothing is at ``out``; True if a finished synth dataset is there; False if only a partial one."""
    if (out / SYNTH_RECORD).is_file():
        return True
    if out.is_dir() and any(out.iterdir()):
        raise StageError(f"{out}: exists and is not an sfcli synth dataset; refusing to touch it, choose another path")
    if out.with_name(out.name + ".partial").exists():
        return False
    return None


def synth(out: Path, cfg: Config, preview: bool, overwrite: bool, resume: bool, run: StageRun) -> dict:
    """``sfcli synth``: render the world into ``out`` (atomically), optionally with ``out/preview.png``."""
    out = Path(out)
    state = synth_state(out)
    from pipelines.synth import generate, write_preview

    if state and preview and not overwrite:
        run.say(f"{out} is complete; writing its preview only")
    else:
        claim_output(out, overwrite, resume, state)
        with atomic_dir(out) as tmp:  # generate prints the size it is about to write
            stats = generate(tmp, cfg.synth, run)
            record = {"stage": "synth", "package_version": __version__, "config": config_to_dict(cfg),
                      "stats": stats, "fingerprint": fingerprint({"synth": config_to_dict(cfg.synth),
                                                                   "version": __version__})}
            (tmp / CONFIG_NAME).write_text(config_to_toml(cfg))
            (tmp / SYNTH_RECORD).write_text(json.dumps(record, indent=2))
        run.bytes_written = dir_bytes(out)
        run.extra["dataset"] = str(out)
    if preview:
        with run.phase("preview"):
            png = write_preview(out, cfg.synth.version, out / "preview.png")
        run.extra["preview"] = str(png)
    return run.print_summary()


# ----------------------------------------------------------------------------- ingest
def detect_version(dataroot: Path) -> str:
    """The one table version under ``dataroot`` (a folder holding scene.json); several or none is an error."""
    if not dataroot.is_dir():
        raise StageError(f"{dataroot}: dataset root not found")
    found = sorted(p.name for p in dataroot.iterdir() if (p / "scene.json").is_file())
    if len(found) != 1:
        what = "no table folder (<version>/scene.json)" if not found else f"several versions {found}"
        raise StageError(f"{dataroot}: {what}; pass --version")
    return found[0]


def config_beside(out: str | Path) -> Path:
    """Where the resolved config of a local store or checkpoint is saved: ``<out>.config.toml``."""
    p = Path(out)
    return p.with_name(p.name + ".config.toml")


def save_config_beside(out: str, cfg: Config) -> None:
    """Write the resolved config next to a local output (stores at URLs carry it in their attributes)."""
    if not is_url(out):
        config_beside(out).write_text(config_to_toml(cfg))


def ingest(dataroot: Path, version: str | None, split: str | None, out: str, cfg: Config, overwrite: bool,
           resume: bool, run: StageRun) -> dict:
    """``sfcli ingest``: index a nuScenes-format dataset into ``out`` (a zarr store)."""
    dataroot = Path(dataroot)
    version = version or detect_version(dataroot)
    claim_output(out, overwrite, resume, stores.state(out))
    from pipelines.stages.ingest import run_ingest

    stats = run_ingest(dataroot, version, split, out, cfg, run)
    save_config_beside(out, cfg)
    run.bytes_written = stores.stored_bytes(stores.open_store(out))
    run.extra.update({k: v for k, v in stats.items() if isinstance(v, (int, float, str, dict))})
    return run.print_summary()


# ----------------------------------------------------------------------------- demo
def demo(workdir: Path, cfg: Config, quiet: bool = False, frames: int = 16) -> dict:
    """``sfcli demo``: every stage on the embedded default, reusing stages already complete in ``workdir``."""
    w = Path(workdir)
    paths = {"data": w / "data", "ingest": str(w / "ingest.zarr"), "encoder": w / "encoder.pt",
             "features": str(w / "features.zarr"), "costvolume": str(w / f"costvolume-{frames}.zarr"),
             "head": w / "head.pt", "eval": w / "eval"}
    steps = [
        ("synth", lambda: synth_state(paths["data"]),
         lambda r, res: synth(paths["data"], cfg, True, False, res, r)),
        ("ingest", lambda: stores.state(paths["ingest"]),
         lambda r, res: ingest(paths["data"], cfg.synth.version, None, paths["ingest"], cfg, False, res, r)),
        ("train-encoder", lambda: checkpoint_state(paths["encoder"]),
         lambda r, res: train_encoder(paths["ingest"], paths["encoder"], cfg, None, False, res, "auto", r)),
        ("features", lambda: stores.state(paths["features"]),
         lambda r, res: features(paths["ingest"], paths["encoder"], paths["features"], False, False, res, "auto", r)),
        ("costvolume", lambda: stores.state(paths["costvolume"]),
         lambda r, res: costvolume(paths["features"], paths["ingest"], paths["encoder"], frames,
                                   paths["costvolume"], False, res, "auto", r)),
        ("train", lambda: checkpoint_state(paths["head"]),
         lambda r, res: train_head(paths["costvolume"], paths["ingest"], paths["head"], paths["encoder"], cfg, None,
                                   False, res, "auto", r)),
    ]
    summaries = {}
    for name, state_of, step in steps:  # each state is read just before its stage (earlier ones may rerun)
        run, state = StageRun(name, quiet), state_of()
        if state:
            run.say("complete, reusing it")
            continue
        summaries[name] = step(run, state is False)
    summaries["eval"] = evaluate(paths["ingest"], paths["eval"], None, paths["costvolume"], paths["head"], None,
                                 "auto", StageRun("eval", quiet), overwrite=True)
    StageRun("demo", quiet).say(f"preview {paths['data'] / 'preview.png'}; metrics, plots and renders in "
                                f"{paths['eval']}")
    return summaries


# ----------------------------------------------------------------------------- phase 1
def pick_device(name: str, local_rank: int = 0) -> "torch.device":
    """``auto`` -> CUDA when present, else CPU; ``cpu`` / ``cuda`` / ``cuda:1`` as given. Under torchrun, ``auto``
    and ``cuda`` mean the GPU of the process's ``local_rank``."""
    import torch

    if name.startswith("cuda") and not torch.cuda.is_available():
        raise StageError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    if name in ("auto", "cuda"):
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def join_world(device: str, run: StageRun) -> tuple["World", "torch.device"]:
    """The torchrun ranks of this process (one when not under torchrun), its device, the group started;
    ranks other than 0 run quietly."""
    from pipelines.core.distributed import join, world_from_env

    world = world_from_env()
    dev = pick_device(device, world.local_rank)
    join(world, dev)
    if not world.main:
        run.quiet = True
    return world, dev


def checkpoint_state(out: Path) -> bool | None:
    """None if no checkpoint and no resume state; True if ``out`` is complete; False if only ``out.resume`` is."""
    from pipelines.core.trainer import resume_path

    if out.is_file():
        return True
    return False if resume_path(out).is_file() else None


def split_rows(split_index: "np.ndarray", names: list[str], split: str | None, default_suffix: str) -> "np.ndarray":
    """Rows of the named split; default: the split whose name ends with ``default_suffix`` (else every row)."""
    if split is None:
        match = [n for n in names if n.endswith(default_suffix)]
        if not match:
            return np.arange(len(split_index))
        split = match[0]
    if split not in names:
        raise StageError(f"--split {split}: not in this ingest store (it has: {', '.join(names) or 'none'})")
    rows = np.flatnonzero(split_index == names.index(split))
    if not len(rows):
        raise StageError(f"--split {split}: no samples of this split in the ingest store")
    return rows


def train_plan(t) -> "TrainPlan":
    """The loop settings of a ``TrainConfig`` section."""
    from pipelines.core.trainer import TrainPlan

    return TrainPlan(t.steps, t.batch_size, t.lr, t.weight_decay, t.grad_clip, t.seed, t.log_every,
                     t.checkpoint_every, t.ema, t.precision)


def train_encoder(ingest_url: str, out: Path, cfg: Config, split: str | None, overwrite: bool, resume: bool,
                  device: str, run: StageRun) -> dict:
    """``sfcli train --stage encoder``: phase 1, single-frame detection + depth + stereo on images."""
    from pipelines.core.trainer import fit
    from pipelines.data.pairs import IngestReader, PairDataset, collate_pairs
    from pipelines.model.encoder import STRIDE, EncoderModel, phase1_loss

    out = Path(out)
    mode = claim_output(out, overwrite, resume, checkpoint_state(out))
    world, dev = join_world(device, run)
    reader = IngestReader(ingest_url)
    rows = split_rows(reader.column("split"), reader.splits, split, "train")
    t = cfg.train_encoder
    torch_seed(t.seed)
    model = EncoderModel(cfg).to(dev)
    ingest_prov = stores.provenance(stores.open_store(ingest_url))
    meta = {"stage": "encoder", "config": config_to_dict(cfg), "upstream": {"ingest": ingest_prov},
            "fingerprint": fingerprint({"stage": "encoder", "config": config_to_dict(cfg), "ingest": ingest_prov,
                                        "rows": int(len(rows))})}
    run.say(f"phase 1 on {len(rows)} samples, {t.steps} steps of {ranks_times(world)}{t.batch_size} on {dev}")
    ds = PairDataset(reader, rows, cfg.data, STRIDE, train=True, seed=t.seed)
    result = fit(model, ds, collate_pairs, phase1_loss, train_plan(t), out, mode == "resume", run, meta,
                 cfg.data.workers, dev, world, reader.column("scene")[rows])
    if world.main:
        save_config_beside(str(out), cfg)
    run.bytes_written = out.stat().st_size
    run.extra.update({"checkpoint": str(out), "final loss": f"{result['final_loss']:.4f}",
                      "loss curve": str(out.with_name(out.stem + ".loss.png"))})
    return run.print_summary()


def data_shard(shard: str | None, device: str, run: StageRun) -> tuple[tuple[int, int], "World", "torch.device"]:
    """Which scenes this process writes: ``(i, n)`` from ``--shard i/n``, or this torchrun rank's; plus the
    world and the device."""
    from pipelines.core.distributed import parse_shard

    world, dev = join_world(device, run)
    part = parse_shard(shard)
    if part and world.size > 1:
        raise StageError(f"--shard {shard}: not under torchrun (its ranks already split the scenes)")
    return (part or (world.rank, world.size)), world, dev


def claim_shared_output(out: str, overwrite: bool, resume: bool, shard: tuple[int, int], world: "World") -> str:
    """The :func:`pipelines.core.stores.open_output` mode of this process: one process or torchrun's rank 0 claims
    the output (``--overwrite`` / ``--resume``); other ranks join it; independent shards create or join it."""
    if not world.main:
        return "join"
    if shard[1] > 1 and world.size == 1:  # one of several independent --shard jobs
        if overwrite:
            raise StageError(f"--overwrite with --shard: shards never delete each other's rows; remove {out} "
                             f"first, then start every shard")
        if stores.state(out):
            raise StageError(f"{out}: output already exists and is complete; remove it to rebuild it")
        return "shard"
    return claim_output(out, overwrite, resume, stores.state(out))


def ranks_times(world: "World") -> str:
    """``"2 ranks x "`` under torchrun, else nothing (for the training banner)."""
    return f"{world.size} ranks x " if world.size > 1 else ""


def torch_seed(seed: int) -> None:
    """Seed torch's global RNG (model initialisation)."""
    import torch

    torch.manual_seed(seed)


def load_stage_checkpoint(path: Path, stage: str, rerun: str) -> dict:
    """A complete checkpoint written by ``stage``; anything else is refused naming ``rerun``."""
    from pipelines.core.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    if ckpt.get("stage") != stage:
        raise StageError(f"{path}: is a '{ckpt.get('stage')}' checkpoint, expected '{stage}'; run `{rerun}`")
    if not ckpt.get("complete"):
        raise StageError(f"{path}: checkpoint is incomplete; run `{rerun} --resume`")
    return ckpt


def features(ingest_url: str, checkpoint: Path, out: str, report: bool, overwrite: bool, resume: bool,
             device: str, run: StageRun, shard: str | None = None) -> dict:
    """``sfcli features``: per-frame context and depth of every keyframe into features.zarr (+ depth report).

    With ``report`` and a complete ``out``, only the depth report runs. ``shard`` ``"i/n"``: only scenes
    ``i, i + n, ...`` (torchrun ranks split the scenes by themselves); the process finishing last marks the store
    complete and writes the report.
    """
    from pipelines.stages.features import depth_report, run_features

    ckpt = load_stage_checkpoint(Path(checkpoint), "encoder", "sfcli train --stage encoder")
    stores.require_complete(ingest_url, "ingest", "sfcli ingest DATAROOT --out " + ingest_url)
    part, world, dev = data_shard(shard, device, run)
    if not (report and not overwrite and stores.state(out)):  # (under --overwrite rank 0 may be deleting out)
        mode = claim_shared_output(out, overwrite, resume, part, world)
        run_features(ingest_url, ckpt, out, mode, run, dev, part)
        if world.main:
            save_config_beside(out, stored_config(ckpt["config"]))
        run.bytes_written = stores.stored_bytes(stores.open_store(out))
    if report and world.main and stores.state(out):
        with run.phase("depth report"):
            table = depth_report(ingest_url, ckpt, dev, run)
        path = Path(str(out) + ".depth-report.json") if not is_url(out) else None
        if path:
            path.write_text(json.dumps(table, indent=2))
            run.extra["depth report"] = str(path)
    return run.print_summary()


def stored_config(data: dict) -> Config:
    """The resolved config recorded in a checkpoint or store."""
    from pipelines.core.config import config_from_dict

    return config_from_dict(data, "stored config")


# ----------------------------------------------------------------------------- history
def costvolume(features_url: str, ingest_url: str, checkpoint: Path, frames: int, out: str, overwrite: bool,
               resume: bool, device: str, run: StageRun, shard: str | None = None) -> dict:
    """``sfcli costvolume --frames T``: per sample the current BEV map plus T warped previous ones.

    ``shard`` ``"i/n"``: only scenes ``i, i + n, ...`` (torchrun ranks split the scenes by themselves); the process
    finishing last marks the store complete.
    """
    from pipelines.stages.costvolume import run_costvolume

    ckpt = load_stage_checkpoint(Path(checkpoint), "encoder", "sfcli train --stage encoder")
    cfg = stored_config(ckpt["config"])
    part, world, dev = data_shard(shard, device, run)
    mode = claim_shared_output(out, overwrite, resume, part, world)
    run_costvolume(features_url, ingest_url, Path(checkpoint), frames, out, cfg, run, mode, part, str(dev))
    if world.main:
        save_config_beside(out, cfg)
    return run.print_summary()


# ----------------------------------------------------------------------------- phase 2 and eval
def open_costvolume(url: str, ingest_url: str) -> "zarr.Group":
    """A complete costvolume store built from this ingest store (else a StageError naming the command)."""
    cv = stores.require_complete(url, "costvolume", "sfcli costvolume --frames T --out " + url)
    ing = stores.require_complete(ingest_url, "ingest", "sfcli ingest DATAROOT --out " + ingest_url)
    if cv.attrs["upstream"]["ingest"]["fingerprint"] != ing.attrs["fingerprint"]:
        raise StageError(f"{url}: was built from another ingest store than {ingest_url}; rerun `sfcli features` "
                         f"and `sfcli costvolume` on it")
    return cv


def train_head(costvolume_url: str, ingest_url: str, out: Path, init: Path | None, cfg: Config,
               split: str | None, overwrite: bool, resume: bool, device: str, run: StageRun) -> dict:
    """``sfcli train``: phase 2 on cached volumes (history fusion + BEV encoder + head)."""
    from pipelines.core.checkpoint import load_checkpoint
    from pipelines.core.trainer import fit
    from pipelines.model.fusion import HeadModel, VolumeDataset, collate_volumes, init_from, phase2_loss

    out = Path(out)
    cv = open_costvolume(costvolume_url, ingest_url)
    mode = claim_output(out, overwrite, resume, checkpoint_state(out))
    cfg = _with_model_of(cfg, cv)
    frames = int(cv.attrs["frames"])
    world, dev = join_world(device, run)
    ing = stores.open_store(ingest_url)
    rows = split_rows(np.asarray(ing["samples/split"][:]), list(ing.attrs["splits"]), split, "train")
    torch_seed(cfg.train.seed)
    model = HeadModel(cfg, frames).to(dev)
    if init is not None:
        copied = init_from(model, load_checkpoint(init)["model"])
        run.say(f"initialised {len(copied)} tensors from {init}")
    up = {"costvolume": stores.provenance(cv), "ingest": stores.provenance(ing)}
    meta = {"stage": "head", "frames": frames, "config": config_to_dict(cfg), "upstream": up,
            "fingerprint": fingerprint({"stage": "head", "config": config_to_dict(cfg), "upstream": up})}
    run.say(f"phase 2 on {len(rows)} samples x {frames + 1} frames, {cfg.train.steps} steps of "
            f"{ranks_times(world)}{cfg.train.batch_size} on {dev}")
    ds = VolumeDataset(costvolume_url, ingest_url, rows, cfg, train=True, seed=cfg.train.seed)
    result = fit(model, ds, collate_volumes, phase2_loss, train_plan(cfg.train), out, mode == "resume", run, meta,
                 cfg.data.workers, dev, world, np.asarray(ing["samples/scene"][:])[rows])
    if world.main:
        save_config_beside(str(out), cfg)
    run.bytes_written = out.stat().st_size
    run.extra.update({"checkpoint": str(out), "final loss": f"{result['final_loss']:.4f}"})
    return run.print_summary()


def _with_model_of(cfg: Config, cv: "zarr.Group") -> Config:
    """``cfg`` with the [model] and [grid] the costvolume was built with (they fix the volume's shape)."""
    import dataclasses

    built = stored_config(cv.attrs["config"])
    return dataclasses.replace(cfg, model=built.model, grid=built.grid)


def evaluate(ingest_url: str, out_dir: Path, split: str | None, costvolume_url: str | None,
             checkpoint: Path | None, submission: Path | None, device: str, run: StageRun,
             overwrite: bool = False) -> dict:
    """``sfcli eval``: a head checkpoint on a costvolume store, or any submission file, against ingest GT."""
    from pipelines.model.fusion import HeadModel, VolumeDataset, predict
    from pipelines.stages.evaluate import run_eval, split_samples

    if (submission is None) == (checkpoint is None):
        raise StageError("pass either --checkpoint (with --costvolume) or --submission")
    out_dir = Path(out_dir)
    claim_output(out_dir, overwrite, False, True if (out_dir / "metrics_summary.json").is_file() else None)
    if submission is not None:
        summary = run_eval(ingest_url, out_dir, split, run, submission=Path(submission))
        return {"metrics": summary, **run.print_summary()}
    if costvolume_url is None:
        raise StageError("--costvolume is required with --checkpoint")
    cv = open_costvolume(costvolume_url, ingest_url)
    ckpt = load_stage_checkpoint(Path(checkpoint), "head", "sfcli train --costvolume ...")
    if ckpt["frames"] != int(cv.attrs["frames"]):
        raise StageError(f"{checkpoint}: trained on {ckpt['frames']} history frames, {costvolume_url} has "
                         f"{cv.attrs['frames']}; rerun `sfcli costvolume --frames {ckpt['frames']}` and evaluate "
                         f"on that store")
    cfg = stored_config(ckpt["config"])
    dev = pick_device(device)
    model = HeadModel(cfg, ckpt["frames"]).to(dev)
    model.load_state_dict(ckpt["ema"] if ckpt.get("ema") else ckpt["model"])
    rows = split_samples(stores.open_store(ingest_url), split)
    ds = VolumeDataset(costvolume_url, ingest_url, rows, cfg, train=False)
    with run.phase("predict"):
        preds = predict(model, ds, cfg.train.batch_size, dev, lambda it, n: run.track(it, n, "batches"))
    with run.phase("metric"):
        summary = run_eval(ingest_url, out_dir, split, run, preds=preds)
    run.items, run.item_name = len(rows), "samples"
    return {"metrics": summary, **run.print_summary()}
