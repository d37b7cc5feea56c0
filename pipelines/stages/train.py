"""``sfcli train``: phase 1 (``--stage encoder``, images) and phase 2 (cached history volumes), both through the
one training loop :func:`pipelines.core.trainer.fit`."""
from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import zarr

from pipelines.core import stores
from pipelines.core.checkpoint import save_checkpoint
from pipelines.core.config import (
    PHASE2_MODEL_KEYS,
    Config,
    TrainConfig,
    config_to_dict,
    fingerprint,
    schedule_steps,
    stored_config,
)
from pipelines.core.contract import StageError, StageRun
from pipelines.core.precision import autocast, cpu_capability, precision_line, resolve_precision
from pipelines.core.trainer import EpochItems, Scorer, TrainPlan, fit, training_log
from pipelines.data import cbgs
from pipelines.data.end_to_end import EndToEndDataset
from pipelines.data.history_store import VolumeDataset, collate_volumes
from pipelines.data.pairs import PairDataset, collate_pairs
from pipelines.data.reader import IngestReader
from pipelines.data.splits import resolve_split, split_rows
from pipelines.evaluation.heldout import HeldOutSplit, predict, predict_frames
from pipelines.evaluation.plots import write_training_curves
from pipelines.model.backbone import backbone_weights_file
from pipelines.model.checkpoints import (
    ENCODER_STAGE,
    FUSION_STAGES,
    fine_tuned_encoder,
    fine_tuned_encoder_path,
    load_encoder_checkpoint,
    load_fusion_checkpoint,
    trained_weights,
)
from pipelines.model.encoder import STRIDE, EncoderModel, depth_warmup_loss, phase1_loss
from pipelines.model.end_to_end import EndToEndDetector, end_to_end_loss
from pipelines.model.fusion import FusionDetector, init_from, phase2_loss
from pipelines.stages.common import (
    checkpoint_state,
    claim_output,
    join_ranks,
    open_costvolume,
    ranks_times,
    save_config_beside,
    torch_seed,
)

CPU = torch.device("cpu")


def train_plan(t: TrainConfig, steps: int | None = None, eval_every: int | None = None, *,
               device: torch.device = CPU) -> TrainPlan:
    """The loop settings of a ``TrainConfig`` section (``steps``: from :func:`schedule_steps`, else ``t.steps``;
    ``eval_every``: the ``--eval-every`` flag, else the section's; the precision resolved for ``device``)."""
    every = t.eval_every if eval_every is None else eval_every
    return TrainPlan(t.steps if steps is None else steps, t.batch_size, t.lr, t.weight_decay, t.grad_clip, t.seed,
                     t.log_every, t.checkpoint_every, t.ema, resolve_precision(t.precision, device), every,
                     t.channels_last, t.lr_schedule, t.warmup_steps, t.ema_warmup)


def precision_record(t: TrainConfig, plan: TrainPlan, device: torch.device, run: StageRun) -> dict:
    """Say the precision a run uses (and why); its provenance record ``{requested, resolved, device, cpu}``."""
    run.say(precision_line(t.precision, device))
    return {"requested": t.precision, "resolved": plan.precision, "device": str(device), "cpu": cpu_capability()}


def schedule_text(t: TrainConfig, steps: int) -> str:
    """``"120 steps"`` or ``"6 epochs = 2110 steps"`` for the training banner."""
    text = f"{t.epochs:g} epochs = {steps} steps" if t.epochs > 0 else f"{steps} steps"
    return text + (f" (the first {t.depth_warmup} on the depth loss alone)" if t.depth_warmup else "")


def epoch_lists(ingest: zarr.Group, reader: IngestReader, rows: np.ndarray, cfg: Config, t: TrainConfig,
                split: str | None) -> tuple[EpochItems | None, int]:
    """With ``[data] cbgs``: each epoch's class-balanced item list (:mod:`pipelines.data.cbgs`, drawn from ``t.seed``)
    and its length, which an epoch counts; else None and the split's size. A split without boxes is refused."""
    if not cfg.data.cbgs:
        return None, len(rows)
    name, seen = resolve_split(list(ingest.attrs.get("splits", [])), split, "train"), cfg.data.seen_boxes_only
    has = cbgs.require_boxes(cbgs.store_class_sets(reader, rows, seen_only=seen), name, seen_only=seen)
    return functools.partial(cbgs.balanced_items, has, t.seed), cbgs.balanced_length(has)


def require_backbone_weights(cfg: Config) -> None:
    """Refuse, in one line and before any image is read, a ``[model] backbone_weights`` file that is not there
    (``"imagenet"``: torchvision's file in the torch hub cache; nothing is downloaded)."""
    backbone_weights_file(cfg.model.backbone_weights, cfg.model.backbone_depth)


def no_weights_line(cfg: Config, version: str) -> str | None:
    """The one line phase 1 says on real images (a version other than the synthetic world's ``[synth] version``)
    with ``backbone_weights = ""``, else None (``"none"``: from scratch on purpose, silent)."""
    if cfg.model.backbone_weights or version == cfg.synth.version:
        return None
    return ("phase 1: no ImageNet weights (model.backbone_weights is empty), so the backbone trains from random init "
            "(its stem too); the paper's accuracy assumes ImageNet weights, and from scratch the same schedule scores "
            'far lower: set model.backbone_weights = "imagenet" (torchvision\'s file in the torch hub cache), a local '
            'torchvision ResNet checkpoint, or "none" to train from scratch on purpose')


def balance_text(items: EpochItems | None, per_epoch: int) -> str:
    """``""`` or ``" (class-balanced: 1471 an epoch)"`` for the training banner."""
    return f" (class-balanced: {per_epoch} an epoch)" if items is not None else ""


def frames_scorer(ingest_url: str, cfg: Config, device, *, dataroot: str | None = None) -> Scorer:
    """Held-out metrics of the phase-1 detector on the ingest store's ``*val`` split (``--eval-every``)."""
    split = HeldOutSplit(stores.open_store(ingest_url))
    ds = PairDataset(IngestReader(ingest_url, dataroot), split.rows, cfg.data, STRIDE, train=False)
    return _scorer(split, cfg.train_encoder, device, lambda m: predict_frames(m, ds, cfg.train_encoder.batch_size,
                                                                              device))


def _scorer(split: HeldOutSplit, t: TrainConfig, device, predictions) -> Scorer:
    """``split``'s metrics of ``predictions(model)`` (decoded boxes per row), the forward pass in ``t``'s
    precision (resolved for ``device``)."""
    def score(model) -> dict[str, float]:
        with autocast(resolve_precision(t.precision, device), device):
            return split.scores(predictions(model))
    return score


def train_encoder(ingest_url: str, out: Path, cfg: Config, *, split: str | None, overwrite: bool, resume: bool,
                  device: str, run: StageRun, dataroot: str | None = None, eval_every: int | None = None) -> dict:
    """``sfcli train --stage encoder``: phase 1, single-frame detection + depth + stereo on images; with
    ``eval_every`` the held-out split is scored every that many steps."""
    out = Path(out)
    mode = claim_output(out, overwrite, resume, checkpoint_state(out))
    pretrained = mode != "resume"  # a resumed run's state holds the backbone: no weights file needed
    if pretrained:
        require_backbone_weights(cfg)
    ranks, dev = join_ranks(device, run)
    reader, store = IngestReader(ingest_url, dataroot), stores.open_store(ingest_url)
    rows = split_rows(store, split, "train")
    t = cfg.train_encoder
    items, per_epoch = epoch_lists(store, reader, rows, cfg, t, split)
    torch_seed(t.seed)
    model = EncoderModel(cfg, pretrained=pretrained).to(dev)
    ingest_prov = stores.provenance(store)
    meta = {"stage": ENCODER_STAGE, "config": config_to_dict(cfg), "upstream": {"ingest": ingest_prov},
            "fingerprint": fingerprint({"stage": ENCODER_STAGE, "config": config_to_dict(cfg), "ingest": ingest_prov,
                                        "rows": int(len(rows))})}
    steps = schedule_steps(t, per_epoch, ranks.size)
    if t.depth_warmup >= steps:
        raise StageError(f"[train_encoder] depth_warmup = {t.depth_warmup}: phase 1 runs {steps} steps in all, so "
                         "none would train detection; lower it")
    run.say(f"phase 1 on {len(rows)} samples{balance_text(items, per_epoch)}, {schedule_text(t, steps)} of "
            f"{ranks_times(ranks)}{t.batch_size} on {dev}")
    note = no_weights_line(cfg, str(store.attrs.get("version", "")))
    if note:
        run.say(note)
    ds = PairDataset(reader, rows, cfg.data, STRIDE, train=True, seed=t.seed)
    plan = train_plan(t, steps, eval_every, device=dev)
    meta["precision"] = precision_record(t, plan, dev, run)
    scorer = frames_scorer(ingest_url, cfg, dev, dataroot=dataroot) if plan.eval_every and ranks.main else None
    result = fit(model, ds, collate_pairs, phase1_loss, plan, out,
                 resume=mode == "resume", run=run, meta=meta, workers=cfg.data.workers, device=dev, ranks=ranks,
                 scenes=reader.column("scene")[rows], scorer=scorer, epoch_items=items,
                 first_loss=(t.depth_warmup, depth_warmup_loss) if t.depth_warmup else None)
    return _finish(run, out, cfg, ranks.main, result)


def train_fusion(costvolume_url: str, ingest_url: str, out: Path, *, init: Path | None, cfg: Config,
                 split: str | None, overwrite: bool, resume: bool, device: str, run: StageRun,
                 eval_every: int | None = None, dataroot: str | None = None) -> dict:
    """``sfcli train``: phase 2, history fusion + BEV encoder + head on the history store; with ``[train_fusion]
    encoder = "trained"`` the current keyframe from its images through the encoder, trained on (end to end; it also
    writes the fine-tuned encoder, ``fusion.encoder.pt``). With ``eval_every`` the held-out split is scored every
    that many steps."""
    out = Path(out)
    cv = open_costvolume(costvolume_url, ingest_url)
    cfg = _with_model_of(cfg, cv)
    frames, trained = int(cv.attrs["frames"]), cfg.train_fusion.encoder == "trained"
    mode = claim_output(out, overwrite, resume, phase2_state(out, trained=trained))
    if mode == "overwrite":
        fine_tuned_encoder_path(out).unlink(missing_ok=True)  # an earlier run's encoder would pair with this run
    history_encoder = stores.upstream_fingerprint(cv, "encoder")
    source = start_encoder(init, history_encoder, costvolume_url, required=trained)
    ranks, dev = join_ranks(device, run)
    ing = stores.open_store(ingest_url)
    rows = split_rows(ing, split, "train")
    items, per_epoch = epoch_lists(ing, IngestReader(ingest_url), rows, cfg, cfg.train_fusion, split)
    torch_seed(cfg.train_fusion.seed)
    model = (EndToEndDetector if trained else FusionDetector)(cfg, frames).to(dev)
    if source is not None:
        copied = init_from(model, trained_weights(source))
        run.say(f"initialised {len(copied)} tensors from {init}")
    meta = fusion_meta(cfg, frames, cv, ing, history_encoder, trained=trained)
    steps = schedule_steps(cfg.train_fusion, per_epoch, ranks.size)
    run.say(f"phase 2 on {len(rows)} samples x {frames + 1} frames{balance_text(items, per_epoch)}, "
            f"{schedule_text(cfg.train_fusion, steps)} of {ranks_times(ranks)}{cfg.train_fusion.batch_size} on {dev}"
            + (", the encoder trained on from the images" if trained else ""))
    plan = train_plan(cfg.train_fusion, steps, eval_every, device=dev)
    meta["precision"] = precision_record(cfg.train_fusion, plan, dev, run)
    if mode == "resume" and out.is_file():  # trained, then stopped before its fine-tuned encoder was written
        if ranks.main:
            require_same_run(out, meta)
            write_fine_tuned_encoder(out, source, meta, run)
        return _finish(run, out, cfg, ranks.main, {"final_loss": last_loss(out), "log": str(training_log(out))})
    ds, collate, loss = phase2_data(costvolume_url, ingest_url, rows, cfg, trained=trained, dataroot=dataroot)
    scorer = phase2_scorer(costvolume_url, ingest_url, cfg, dev, trained=trained, dataroot=dataroot) \
        if plan.eval_every and ranks.main else None
    result = fit(model, ds, collate, loss, plan, out,
                 resume=mode == "resume", run=run, meta=meta, workers=cfg.data.workers, device=dev, ranks=ranks,
                 scenes=np.asarray(ing["samples/scene"][:])[rows], scorer=scorer, epoch_items=items)
    if trained and ranks.main:
        write_fine_tuned_encoder(out, source, meta, run)
    return _finish(run, out, cfg, ranks.main, result)


def phase2_state(out: Path, *, trained: bool) -> bool | None:
    """:func:`checkpoint_state` of a phase-2 output; end to end it is complete once its fine-tuned encoder is
    written too (``fusion.pt`` is written first)."""
    state = checkpoint_state(out)
    return False if state and trained and not fine_tuned_encoder_path(out).is_file() else state


def require_same_run(out: Path, meta: dict) -> None:
    """Refuse a finished ``out`` not written by this run (``meta``'s fingerprint: the same config, inputs and mode),
    so a resumed end-to-end run writes the encoder its fusion pairs with."""
    if load_fusion_checkpoint(out)["fingerprint"] != meta["fingerprint"]:
        raise StageError(f"{out}: was written by another phase-2 run (another config, input or encoder mode) and "
                         "has no fine-tuned encoder beside it; pass --overwrite to train this one")


def last_loss(out: Path) -> float:
    """The last loss a finished run logged beside ``out``."""
    lines = [json.loads(line) for line in training_log(out).read_text().splitlines()]
    return next(r["loss"] for r in reversed(lines) if "loss" in r)


def start_encoder(init: Path | None, history_encoder: str | None, costvolume_url: str, *,
                  required: bool) -> dict | None:
    """The ``--init`` encoder checkpoint (None without one). The end-to-end phase 2 (``required``) needs it, and
    the encoder the history store was built with: another is refused in one line."""
    if init is None:
        if required:
            raise StageError('[train_fusion] encoder = "trained": pass --init ENCODER.pt, the phase-1 encoder the '
                             f"history store {costvolume_url} was built with")
        return None
    source = load_encoder_checkpoint(init)
    stored_config(source["config"])  # an encoder of an earlier model layout is refused in one line
    if required and history_encoder is None:
        raise StageError(f"{costvolume_url} records no encoder (written before stores named theirs); rebuild it "
                         f"from --init {init} (`sfcli features` + `sfcli costvolume`)")
    if required and source["fingerprint"] != history_encoder:
        raise StageError(f"--init {init} is encoder {source['fingerprint']}, but {costvolume_url} was built with "
                         f"encoder {history_encoder}; pass that encoder, or rebuild the history store from this one "
                         "(`sfcli features` + `sfcli costvolume`)")
    return source


def fusion_meta(cfg: Config, frames: int, cv: zarr.Group, ing: zarr.Group, history_encoder: str | None, *,
                trained: bool) -> dict:
    """The phase-2 checkpoint's metadata. Its ``upstream.encoder`` is the encoder its fusion pairs with: the
    history store's (frozen), or the fine-tuned one this run writes (trained; ``history_encoder`` then names the
    store's)."""
    up = {"costvolume": stores.provenance(cv), "ingest": stores.provenance(ing),
          "encoder": {"fingerprint": history_encoder}}
    run_id = fingerprint({"stage": FUSION_STAGES[0], "config": config_to_dict(cfg), "upstream": up})
    if trained:
        up = {**up, "encoder": {"fingerprint": fingerprint({"stage": ENCODER_STAGE, "fine_tuned_by": run_id})},
              "history_encoder": {"fingerprint": history_encoder}}
    return {"stage": FUSION_STAGES[0], "frames": frames, "config": config_to_dict(cfg), "upstream": up,
            "fingerprint": fingerprint({"stage": FUSION_STAGES[0], "config": config_to_dict(cfg), "upstream": up})}


def phase2_data(costvolume_url: str, ingest_url: str, rows: np.ndarray, cfg: Config, *, trained: bool,
                dataroot: str | None) -> tuple[torch.utils.data.Dataset, Callable, Callable]:
    """Phase 2's training samples, their collate function and the loss, for either encoder mode."""
    seed = cfg.train_fusion.seed
    if trained:
        ds = EndToEndDataset(costvolume_url, IngestReader(ingest_url, dataroot), rows, cfg, STRIDE, train=True,
                             seed=seed)
        return ds, collate_pairs, end_to_end_loss
    return VolumeDataset(costvolume_url, ingest_url, rows, cfg, train=True, seed=seed), collate_volumes, phase2_loss


def phase2_scorer(costvolume_url: str, ingest_url: str, cfg: Config, device, *, trained: bool,
                  dataroot: str | None) -> Scorer:
    """Held-out metrics of the phase-2 detector on the ingest store's ``*val`` split (``--eval-every``)."""
    split = HeldOutSplit(stores.open_store(ingest_url))
    if not trained:
        ds = VolumeDataset(costvolume_url, ingest_url, split.rows, cfg, train=False)
        return _scorer(split, cfg.train_fusion, device, lambda m: predict(m, ds, cfg.train_fusion.batch_size, device))
    ds = EndToEndDataset(costvolume_url, IngestReader(ingest_url, dataroot), split.rows, cfg, STRIDE, train=False)
    return _scorer(split, cfg.train_fusion, device, lambda m: predict_frames(
        m, ds, cfg.train_fusion.batch_size, device))


def write_fine_tuned_encoder(out: Path, start: dict, meta: dict, run: StageRun) -> None:
    """Write the end-to-end phase 2's encoder checkpoint beside ``out`` (its fingerprint: the one ``out`` pairs
    with)."""
    path = fine_tuned_encoder_path(out)
    up = {"ingest": meta["upstream"]["ingest"], "encoder": {"fingerprint": start["fingerprint"]},
          "fusion": {"fingerprint": meta["fingerprint"]}}
    save_checkpoint(path, fine_tuned_encoder(start, load_fusion_checkpoint(out),
                                             fingerprint=meta["upstream"]["encoder"]["fingerprint"], upstream=up))
    run.extra["fine-tuned encoder"] = str(path)


def _finish(run: StageRun, out: Path, cfg: Config, main: bool, result: dict) -> dict:
    """Save the resolved config beside the checkpoint (rank 0) and print the closing summary."""
    if main:
        save_config_beside(str(out), cfg)
        write_training_curves(Path(result["log"]), out.with_name(out.stem + ".loss.png"))
    run.bytes_written = out.stat().st_size
    run.extra.update({"checkpoint": str(out), "final loss": f"{result['final_loss']:.4f}",
                      "curves": str(out.with_name(out.stem + ".loss.png"))})
    return run.print_summary()


def _with_model_of(cfg: Config, cv: zarr.Group) -> Config:
    """``cfg`` with the [model] and [grid] the costvolume was built with (they fix the volume's shape), but for the
    [model] keys only phase 2 builds from (``config.PHASE2_MODEL_KEYS``: the fusion form), which stay ``cfg``'s."""
    built = stored_config(cv.attrs["config"])
    own = {key: getattr(cfg.model, key) for key in PHASE2_MODEL_KEYS}
    return dataclasses.replace(cfg, model=dataclasses.replace(built.model, **own), grid=built.grid)
