"""Configs: a TOML file loaded into frozen dataclasses; unknown keys and wrong types are errors.

Each ``[section]`` of the file maps to one dataclass below; keys left out take the defaults.
The resolved config (every field, defaults filled in) is saved beside every output
(:func:`config_to_toml`) and inside store attributes (:func:`config_to_dict`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pipelines.core.contract import StageError
from pipelines.core.geometry import BevGrid
from pipelines.core.vocabulary import TASK_GROUPS

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


@dataclass(frozen=True)
class SynthConfig:
    """The procedural nuScenes-format world (``sfcli synth``)."""

    version: str = "v1.0-synth"
    world: int = 3                      # shapes' version: 2 adds small front/back cues, 3 real ones (synth/shapes.py)
    scenes: int = 4                     # scenes in total
    val_scenes: int = 1                 # of which the last ones form the val split
    keyframes: int = 12                 # keyframes per scene (2 Hz)
    image_scale: float = 0.2            # rendered size as a fraction of 1600 x 900
    sweeps: int = 0                     # camera sweeps between consecutive keyframes (per camera)
    seed: int = 0
    jpeg_quality: int = 90
    lidar_beams: int = 32
    lidar_azimuths: int = 1080          # LIDAR_TOP columns per revolution
    objects: int = 40                   # annotated objects per scene (all 10 detection classes)
    distractors: int = 4                # non-detection annotated objects per scene (racks, wheelchairs...)
    structures: int = 40                # static unannotated structures per scene (buildings, walls, poles)
    moving_fraction: float = 0.4        # share of movable objects that move
    speed_min: float = 3.0              # ego speed range while driving (m/s)
    speed_max: float = 12.0
    turn_prob: float = 0.4              # probability a scene contains a 30-90 degree turn
    stop_prob: float = 0.25             # probability a scene contains a stop
    noise_std: float = 2.0              # Gaussian sensor noise, 8-bit levels
    train_split: str = "synth_train"
    val_split: str = "synth_val"

    def __post_init__(self) -> None:
        if self.world not in (1, 2, 3):
            raise StageError(f"[synth] world = {self.world}: the world versions are 1 (as first written), 2 (small "
                             f"front/back cues) and 3 (the front and back of real road users)")


@dataclass(frozen=True)
class IngestConfig:
    """What ``sfcli ingest`` keeps."""

    min_depth: float = 0.5              # LiDAR depth targets closer than this are dropped (m)
    max_depth: float = 80.0             # and farther than this
    cam_sweeps: int = 0                 # previous camera sweeps referenced per keyframe


@dataclass(frozen=True)
class DataConfig:
    """Network input and augmentation (both training phases)."""

    image_size: tuple[int, int] = (128, 320)        # network input (H, W) after resize + crop
    resize_jitter: tuple[float, float] = (-0.06, 0.06)  # training: resize factor = W_in / W_orig * (1 + jitter)
    test_resize: float = 0.0                        # test: resize factor = W_in / W_orig + test_resize (the
                                                    # reference's resize_test: 0.04, so 0.48 at 256 x 704)
    crop_bottom: float = 0.0                        # fraction of the resized height always cut from the bottom
    flip: bool = True                               # random horizontal image flip (training)
    rotate_deg: float = 5.4                         # random image rotation range +-deg (training)
    bev_flip: bool = True                           # random BEV flips in x and y (training)
    bev_rotate_deg: float = 22.5                    # random BEV rotation +-deg (training)
    bev_scale: tuple[float, float] = (0.95, 1.05)   # random BEV scale range (training)
    max_boxes: int = 500                            # GT boxes kept per sample
    seen_boxes_only: bool = True                    # training GT: only boxes with LiDAR + radar points (reference)
    cbgs: bool = False                              # training: each epoch a class-balanced resampling of the split
                                                    # (CBGS, pipelines/data/cbgs.py); epochs count its length
    workers: int = 0                                # DataLoader worker processes


@dataclass(frozen=True)
class TrainConfig:
    """One training phase: ``[train_encoder]`` (phase 1, images) or ``[train_fusion]`` (phase 2: the history store,
    and with ``encoder = "trained"`` the current keyframe's images)."""

    steps: int = 200                    # optimiser steps (used when epochs = 0)
    epochs: float = 0.0                 # > 0: the schedule in epochs of the training split (sets the steps, see
                                        # schedule_steps); the paper's phase 1 is 6 epochs, phase 2 another 18
    batch_size: int = 2                 # per rank (torchrun); the total batch is batch_size x ranks
    lr: float = 2e-4
    weight_decay: float = 1e-2
    grad_clip: float = 5.0
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 50
    depth_weight: float = 3.0           # BCE depth loss weight (phase 1, and the end-to-end phase 2)
    velocity_weight: float = 1.0        # velocity channels of the L1 regression loss
    ema: float = 0.0                    # EMA decay of the weights (0: off; the reference: 0.999, its momentum
                                        # 0.001); eval, detect, features and costvolume load the averaged weights
    precision: Literal["auto", "float32", "float64", "bfloat16"] = "auto"  # auto: bfloat16 where the device has it
                                        # natively, else float32; float64: exactness checks (DDP vs one process);
                                        # bfloat16: autocast (pipelines/core/precision.py)
    eval_every: int = 0                 # > 0: score the held-out *val split every this many steps and at the end
                                        # (mAP, NDS, mATE, drawn beside the losses); --eval-every overrides
    channels_last: bool = False         # 2D convolution weights in channels_last memory format (faster with bf16 on
                                        # CPU: benchmarks/bench_train_step.py)
    lr_schedule: Literal["constant", "cosine"] = "constant"  # constant: the paper's; cosine: decay to 0 at the last
                                        # step (a deviation for short CPU schedules: docs/experiments/long-recipe.md)
    warmup_steps: int = 0               # linear warm-up from 0 over this many steps (either schedule)
    ema_warmup: int = 0                 # > 0: the EMA's exponential warm-up in steps (the reference's
                                        # ExpMomentumEMA: 2000); 0: a constant decay from the first step
    encoder: Literal["frozen", "trained"] = "frozen"  # [train_fusion]: phase 2's image side. frozen: the cached
                                        # history store alone (fast); trained: the current keyframe from its images
                                        # through the encoder, trained on (the reference's phase 2). Phase 1: frozen
    depth_warmup: int = 0               # phase 1: > 0 trains the first this many of its steps on the depth loss alone
                                        # (splat, BEV networks and head skipped: a cheaper step); [train_fusion]: 0


FusionForm = Literal["residual", "concat"]   # [model] fusion: HistoryFusion's two forms (model/fusion.py)


@dataclass(frozen=True)
class ModelConfig:
    """Phase-1 image encoder, depth net, temporal stereo and lift-splat (docs/DESIGN.md section 3).

    Defaults are the paper's; CPU configs shrink widths (``backbone_base``, channels), not the structure.
    Depth bin ``i`` covers ``[depth_min + i * depth_step, depth_min + (i + 1) * depth_step)`` and its
    centre is ``depth_min + (i + 0.5) * depth_step`` (see :func:`pipelines.model.splat.depth_bin_centres`).
    """

    backbone_depth: int = 50            # ResNet 18, 34, 50 or 101
    backbone_base: int = 64             # stem / stage-1 width (torchvision: 64); state-dict names never change
    backbone_weights: str = ""          # phase 1's start: "imagenet" (torchvision's file in the torch hub cache), a
                                        # local torchvision-layout checkpoint, "none" (from scratch on purpose) or ""
                                        # (from scratch; on real data phase 1 says what that costs)
    backbone_frozen_stages: int = -1    # with backbone_weights: -1 train everything; 0 the stem (conv1, bn1) frozen,
                                        # as the reference; k > 0 the stem and stages 1..k (without weights: none)
    neck_level_channels: int = 128      # per backbone level after resampling to stride 16; the neck's output (the
                                        # depth net's input) is the 4 levels concatenated (the reference: 4 x 128)
    depth_channels: int = 256           # depth net width (the reference: 1x1 512 -> 256)
    depth_blocks: int = 3               # residual blocks in the depth branch
    depth_dcn: bool = True              # a modulated deformable 3x3 conv + BN after the blocks (the reference's)
    context_channels: int = 80          # C, the BEV feature channels
    depth_min: float = 2.0              # metres
    depth_max: float = 58.0
    depth_step: float = 0.5             # -> 112 bins
    stereo: bool = True                 # short-term temporal stereo at stride 4
    stereo_channels: int = 64           # matching feature channels
    stereo_groups: int = 8              # group-wise correlation groups
    stereo_k: int = 7                   # depth hypotheses per pixel
    stereo_sigma: float = 2.0           # Gaussian-spaced top-k damping width (bins)
    stereo_uniform: bool = False        # ablation: k uniformly spaced bins (k = D: all bins) instead of top-k
    stereo_cost_widths: tuple[int, ...] = (16, 8)  # the pointwise cost net's hidden widths (the reference's)
    z_min: float = -5.0                 # BEV-frame height range kept by lift-splat (metres)
    z_max: float = 3.0
    bev_widths: tuple[int, ...] = (160, 320, 640)  # BEV encoder stage widths
    bev_strides: tuple[int, ...] = (2, 2, 2)       # BEV encoder stage strides (the reference's)
    bev_out_channels: int = 256         # BEV encoder neck output (4 levels of a quarter each), the head's input
    head_channels: int = 64             # CenterPoint shared and per-task head width
    fusion: FusionForm = "residual"     # phase 2's history fusion: residual (a zero-initialised
                                        # correction added to the current map, C wide) or concat (the reference's:
                                        # conv-BN-ReLU of the stacked maps to fusion_channels) (docs/DESIGN.md 3.2)
    fusion_channels: int = 160          # concat: the fused map's width, the BEV encoder's input in phase 2 (the
                                        # reference's 160); residual: C, and this key is not read

    def __post_init__(self) -> None:
        if len(self.bev_widths) != 3 or len(self.bev_strides) != 3:
            raise StageError(f"[model] bev_widths and bev_strides: 3 stages each, got {len(self.bev_widths)} and "
                             f"{len(self.bev_strides)}")
        if self.bev_out_channels % 4:
            raise StageError(f"[model] bev_out_channels = {self.bev_out_channels}: must divide by 4 (the neck's "
                             "4 levels)")
        if self.fusion == "concat" and self.fusion_channels < 1:
            raise StageError(f"[model] fusion_channels = {self.fusion_channels}: the concat fusion's width must be "
                             "at least 1 (the reference's: 160)")
        if not -1 <= self.backbone_frozen_stages <= 4:
            raise StageError(f"[model] backbone_frozen_stages = {self.backbone_frozen_stages}: must be in [-1, 4]")

    @property
    def depth_bins(self) -> int:
        """D, the number of depth bins."""
        return int(round((self.depth_max - self.depth_min) / self.depth_step))


@dataclass(frozen=True)
class DecodeConfig:
    """Test-time decoding of the CenterPoint maps (docs/DESIGN.md section 3.6). The defaults are the reference's
    (SOLOFusion's R50 ``test_cfg``); one value per task group (``vocabulary.TASK_GROUPS``) where a tuple."""

    max_pool: bool = False              # 3 x 3 max-pool peak filter on the heatmaps before the top-k (CenterPoint)
    score_threshold: float = 0.1        # boxes scoring above it are kept
    topk: int = 500                     # per task, before NMS
    post_max_size: int = 83             # per task, after NMS
    max_boxes: int = 500                # per sample, all tasks merged
    nms_iou: tuple[float, ...] = (0.2, 0.2, 0.2, 0.2, 0.2, 0.5)   # rotated NMS: remove IoU above it
    circle_radius: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0)  # > 0: circle NMS of this radius (m) instead
    nms_scale: tuple[tuple[float, ...], ...] = ((1.0,), (0.7, 0.7), (0.4, 0.55), (1.1,), (1.0, 1.0), (4.5, 9.0))
    # ^ per task and class: the box's w and l scaled by it for rotated NMS only (BEVDet's Scale-NMS)

    def __post_init__(self) -> None:
        sizes = tuple(len(t) for t in TASK_GROUPS)
        for key in ("nms_iou", "circle_radius", "nms_scale"):
            if len(getattr(self, key)) != len(sizes):
                raise StageError(f"[decode] {key}: one value per task group ({len(sizes)}), got "
                                 f"{len(getattr(self, key))}")
        got = tuple(len(s) for s in self.nms_scale)
        if got != sizes:
            raise StageError(f"[decode] nms_scale: one factor per class of each task group {list(sizes)}, got "
                             f"{list(got)}")


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration; stages read the sections they need."""

    synth: SynthConfig = field(default_factory=SynthConfig)
    ingest: IngestConfig = field(default_factory=IngestConfig)
    grid: BevGrid = field(default_factory=BevGrid)   # [grid]: the BEV grid (docs/DESIGN.md section 2)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train_encoder: TrainConfig = field(default_factory=lambda: TrainConfig(velocity_weight=0.2))
    train_fusion: TrainConfig = field(default_factory=TrainConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)

    def __post_init__(self) -> None:
        if self.data.image_size[0] % 32 or self.data.image_size[1] % 32:
            raise StageError(f"[data] image_size = {list(self.data.image_size)}: each side must be a multiple of 32 "
                             "(the backbone's stride 32, whose level the necks bring back to strides 4 and 16)")
        self._check_depth_warmup()
        if self.train_encoder.encoder != "frozen":
            raise StageError(f"[train_encoder] encoder = {self.train_encoder.encoder!r}: phase 1 always trains its "
                             "encoder; the key is phase 2's ([train_fusion] encoder)")
        step = math.prod(self.model.bev_strides)
        if self.grid.ny % step or self.grid.nx % step:
            raise StageError(f"[grid] {self.grid.ny} x {self.grid.nx} cells: the BEV encoder's strides "
                             f"{tuple(self.model.bev_strides)} need a multiple of {step} each way")

    def _check_depth_warmup(self) -> None:
        """Only phase 1 has a depth net; its warm-up must leave detection steps (where the steps are fixed)."""
        if self.train_fusion.depth_warmup:
            raise StageError(f"[train_fusion] depth_warmup = {self.train_fusion.depth_warmup}: phase 2 has no "
                             "depth-only warm-up; set it in [train_encoder]")
        t = self.train_encoder
        if t.depth_warmup < 0 or (t.epochs == 0 and t.depth_warmup >= t.steps):
            raise StageError(f"[train_encoder] depth_warmup = {t.depth_warmup}: give 0 (off) or fewer steps than "
                             f"the {t.steps} of phase 1 (--set train_encoder.depth_warmup=N)")


# ----------------------------------------------------------------------------- loading
def _type_name(tp: object) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: object, tp: object, where: str) -> object:
    """Check ``value`` against the annotation ``tp`` (int, float, str, bool, tuple[...], dataclass)."""
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):  # an annotation: a class, never an instance
        if not isinstance(value, dict):
            raise StageError(f"{where}: expected a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin in (tuple, list):
        if not isinstance(value, list):
            raise StageError(f"{where}: expected an array, got {type(value).__name__} {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple:
            if len(value) != len(args):
                raise StageError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        return [_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            choices = ", ".join(repr(a) for a in typing.get_args(tp))
            raise StageError(f"{where}: {value!r} is not one of {choices}")
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return _coerce(value, arg, where)
            except StageError:
                continue
        raise StageError(f"{where}: {value!r} does not fit {tp}")
    if tp is type(None):
        if value is not None:
            raise StageError(f"{where}: expected nothing, got {value!r}")
        return None
    if tp is bool:
        if not isinstance(value, bool):
            raise StageError(f"{where}: expected true or false, got {type(value).__name__} {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise StageError(f"{where}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise StageError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise StageError(f"{where}: expected a string, got {type(value).__name__} {value!r}")
        return value
    raise StageError(f"{where}: unsupported config type {_type_name(tp)}")


def _field_default(f: dataclasses.Field) -> object:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


# A stored config (checkpoint, store) of an earlier version is read in today's names: sections and keys renamed, and
# the removed ablations dropped where they hold their off value (a model trained with one switched on is refused);
# a config file that still spells one is refused by RETIRED_KEYS.
RENAMED_SECTIONS = {"train": "train_fusion"}
RENAMED_KEYS = {("synth", "frames"): "keyframes"}
REMOVED_SWITCHES = {("model", "bev_bearing"): False, ("model", "heading_frame"): "ego",
                    ("train_encoder", "image_heading_weight"): 0.0, ("train_fusion", "image_heading_weight"): 0.0}

RETIRED_KEYS = {  # keys of earlier versions, each with what replaced it (a stored config naming one needs a rerun)
    "neck_channels": "the image neck, depth net, stereo neck and BEV networks now have the reference's layout "
                     "(the neck's output is its levels concatenated); retrain phase 1 (`sfcli train --stage encoder`) "
                     "and what follows it",
    "stereo_head_channels": "its 3D-conv stereo cost head is now the reference's pointwise cost net "
                            "(stereo_cost_widths); retrain phase 1 (`sfcli train --stage encoder`) and what follows it",
    **{old: f"section [{old}] is now [{new}] (phase 2's training); rename it" for old, new in RENAMED_SECTIONS.items()},
    **{old: f"[{section}] {old} is now [{section}] {new}; rename it" for (section, old), new in RENAMED_KEYS.items()},
    # reversed: a key removed from several sections is named with its first
    **{key: f"[{section}] {key} was removed (an ablation that measured no gain: docs/experiments/heading.md); delete "
            "the key" for section, key in reversed(list(REMOVED_SWITCHES))},
}

def _build(cls: type, table: dict, where: str) -> object:
    """Instance of ``cls`` from ``table``; keys left out keep the field defaults (a section's own defaults too)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    retired = [k for k in unknown if k in RETIRED_KEYS]
    if retired:
        raise StageError(f"{where}: '{retired[0]}' is from an earlier version: {RETIRED_KEYS[retired[0]]}")
    if unknown:
        raise StageError(f"{where}: unknown key '{unknown[0]}' (known: {', '.join(fields)})")
    kwargs: dict[str, object] = {}
    for k, v in table.items():
        if dataclasses.is_dataclass(hints[k]):
            if not isinstance(v, dict):
                raise StageError(f"{where} [{k}]: expected a table, got {type(v).__name__}")
            base = _field_default(fields[k])
            section = _build(hints[k], v, f"{where} [{k}]")
            if base:  # a section's default: an instance of its dataclass, the keys given replaced
                assert dataclasses.is_dataclass(base) and not isinstance(base, type)
                kwargs[k] = dataclasses.replace(base, **{n: getattr(section, n) for n in v})
            else:
                kwargs[k] = section
        else:
            kwargs[k] = _coerce(v, hints[k], f"{where} {k}")
    return cls(**kwargs)


def config_from_dict(data: dict, source: str = "config") -> Config:
    """Build a :class:`Config` from a nested dict, rejecting unknown keys and wrong types."""
    try:
        return _build(Config, data, source)  # type: ignore[return-value]
    except StageError as e:  # a section's own check (__post_init__) does not know the file: name it
        if str(e).startswith(source):
            raise
        raise StageError(f"{source}: {e}") from None


def migrate_stored(data: dict) -> dict:
    """A stored config of an earlier version in today's names (:data:`RENAMED_SECTIONS`, :data:`RENAMED_KEYS`,
    :data:`REMOVED_SWITCHES`; a ``[synth]`` section with no world version is world 1's)."""
    out = {RENAMED_SECTIONS.get(k, k): dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    if "synth" in out:
        out["synth"].setdefault("world", 1)   # stored before world versions existed: the world as first written
    for (section, old), new in RENAMED_KEYS.items():
        if old in out.get(section, {}):
            out[section][new] = out[section].pop(old)
    for (section, key), off in REMOVED_SWITCHES.items():
        if key in out.get(section, {}) and out[section].pop(key) != off:
            raise StageError(f"stored config: [{section}] {key} is switched on, an ablation this version removed; "
                             "retrain with today's model")
    return out


def stored_config(data: dict) -> Config:
    """The resolved config recorded in a checkpoint or store (an earlier version's names migrated)."""
    return config_from_dict(migrate_stored(data), "stored config")


# [model] keys only phase 2 builds from: an encoder, its features and its history store do not depend on them, so they
# are the phase-2 run's own and are not compared with an encoder's
PHASE2_MODEL_KEYS = ("fusion", "fusion_channels")


def require_same_sections(a: Config, b: Config, refusal: Callable[[str, str, object, object], str], *,
                          sections: tuple[str, ...] = ("model", "grid")) -> None:
    """Refuse (a StageError of ``refusal(section, key, a's value, b's value)``) the first value of ``sections``
    where ``a`` and ``b`` differ."""
    for name in sections:
        x, y = dataclasses.asdict(getattr(a, name)), dataclasses.asdict(getattr(b, name))
        for key in x:
            if x[key] != y[key] and not (name == "model" and key in PHASE2_MODEL_KEYS):
                raise StageError(refusal(name, key, x[key], y[key]))


DEFAULT_CONFIG = "synthetic.toml"


def shipped_config(name: str = DEFAULT_CONFIG) -> Path:
    """Path of a config shipped in ``configs/`` (installed as the package data ``pipelines.configs``)."""
    source_tree = Path(__file__).resolve().parents[2] / "configs" / name  # running from a checkout
    if source_tree.is_file():
        return source_tree

    return Path(str(files("pipelines.configs") / name))


def load_config(path: str | Path | None) -> Config:
    """Load a TOML config file; None -> the embedded default, ``configs/synthetic.toml``."""
    p = Path(path) if path is not None else shipped_config()
    if not p.is_file():
        raise StageError(f"{p}: config file not found")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise StageError(f"{p}: not valid TOML: {e}") from None
    return config_from_dict(data, str(p))


def schedule_steps(t: TrainConfig, samples: int, ranks: int = 1) -> int:
    """Optimiser steps of a training phase: ``t.steps``, or with ``t.epochs > 0``
    ``ceil(epochs * samples / (batch_size * ranks))`` (at least 1)."""
    if t.epochs <= 0:
        return t.steps
    return max(1, math.ceil(t.epochs * samples / (t.batch_size * ranks)))


def _override_value(text: str) -> object:
    """A ``--set`` value as TOML reads it (``3``, ``2e-4``, ``true``, ``[256, 704]``, ``"x"``), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(cfg: Config, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """``cfg`` with ``--set section.key=value`` overrides applied, each type-checked like a key of the file."""
    return _with_values(cfg, [_parse_override(item) for item in overrides], "--set")


def _parse_override(item: str) -> tuple[str, str, object]:
    """``"section.key=value"`` -> ``(section, key, value)`` (the value as TOML reads it)."""
    name, sep, text = item.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not key:
        raise StageError(f"--set {item}: expected section.key=value (for example train_fusion.lr=2e-4)")
    sections = [f.name for f in dataclasses.fields(Config)]
    if section in RENAMED_SECTIONS:
        raise StageError(f"--set {item}: {RETIRED_KEYS[section]}")
    if section not in sections:
        raise StageError(f"--set {item}: unknown section [{section}] (known: {', '.join(sections)})")
    return section, key, _override_value(text.strip())


def replace_section(cfg: Config, section: str, **changes: object) -> Config:
    """A copy of ``cfg`` with fields of one section replaced (CLI overrides such as ``--scenes``; None: unchanged)."""
    values = [(section, k, v) for k, v in changes.items() if v is not None]
    return _with_values(cfg, values, f"[{section}] override")


def _with_values(cfg: Config, values: list[tuple[str, str, object]], source: str) -> Config:
    """``cfg`` with ``(section, key, value)`` replaced, rebuilt and type-checked as a file would be."""
    if not values:
        return cfg
    data = config_to_dict(cfg)
    for section, key, value in values:
        data[section][key] = value
    return config_from_dict(data, source)


# ----------------------------------------------------------------------------- saving
def config_to_dict(cfg: DataclassInstance) -> dict:
    """Resolved config as plain JSON-able data (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def config_to_toml(cfg: Config) -> str:
    """Resolved config as TOML text that :func:`load_config` reads back to an equal config."""
    lines: list[str] = []
    for section, table in config_to_dict(cfg).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)


def fingerprint(data: object) -> str:
    """Stable short hash of JSON-able data (configs, provenance records)."""
    blob = json.dumps(data, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
