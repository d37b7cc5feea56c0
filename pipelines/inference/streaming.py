"""Streaming detection: the model run frame by frame, keeping its own history, as a car would run it.

Like the reference test loop (batch 1, a history queue), each scene's keyframes are walked in time order, and per
frame:

1. **images**: the six camera images, read and warped by the test-time ``ida`` exactly as ``features`` reads them
   (:func:`pipelines.data.pairs.image_transforms` / :func:`~pipelines.data.pairs.network_images`);
2. **encoder + stereo**: the phase-1 :class:`~pipelines.model.depthnet.DepthEncoder` against the previous walked
   keyframe of the scene, whose matching features are kept from the previous step (a scene's first frame matches
   itself);
3. **lift**: lift-splat + the per-frame BEV layers (:class:`pipelines.model.lifter.FrameLifter`, its splat plans
   from an LRU keyed exactly on the geometry) -> map ``C x H x W``;
4. **history warp**: a ring of the last T+1 ``(map, LIDAR_TOP ego2global, timestamp)``; slot ``j`` shows walked
   frame ``max(r - j, scene start)`` (the rule of :func:`~pipelines.data.history.history_slots`, so a scene's
   first frame repeats with its true age 0), ages come from the real timestamps (a dropped keyframe gives the
   true, larger age), and every kept map is warped from its own frame into the current one in one
   :func:`~pipelines.data.history.assemble_volume` call, the one ``costvolume`` uses (nothing is re-warped step
   after step);
5. **fusion + head**: the phase-2 :class:`~pipelines.model.fusion.FusionDetector` (T from its checkpoint);
6. **decode**: :func:`pipelines.evaluation.decode.decode`.

Equal to the staged path by construction: values are rounded to float16 where the stores round them (context and
softmaxed depth after the encoder, as ``features.zarr`` stores them; the maps and the volume inside
:func:`~pipelines.data.history.assemble_volume`, as ``costvolume-T.zarr`` holds them), and every step is the staged
code itself. ``sfcli detect`` (:mod:`pipelines.stages.detect`) drives it and writes the outputs.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from pipelines.core.config import DataConfig
from pipelines.core.contract import StageError
from pipelines.core.geometry import BevGrid
from pipelines.core.transforms import curr2prev_transforms
from pipelines.data.history import assemble_volume, history_slots, slot_ages, slot_transforms
from pipelines.data.pairs import image_transforms, network_images
from pipelines.data.reader import IngestReader
from pipelines.evaluation.decode import decode
from pipelines.model.checkpoints import (
    load_bev_layers,
    load_encoder,
    load_fusion,
    require_same_encoder,
    require_same_model,
)
from pipelines.model.depthnet import DepthEncoder
from pipelines.model.encoder import STRIDE
from pipelines.model.fusion import FusionDetector
from pipelines.model.lifter import FrameLifter, make_lifter
from pipelines.model.stereo import PrevFrame, self_curr2prev, unseen_cameras
from sfcli_runtime.history import HistoryRing as RuntimeRing
from sfcli_runtime.loop import PHASE_NOTES as RUNTIME_NOTES
from sfcli_runtime.timing import WARMUP_FRAMES
from sfcli_runtime.timing import timing_report as runtime_timing

PHASES = ("images", "encoder + stereo", "lift", "history warp", "head", "decode")


RUNTIME_PHASE_NOTES = {"onnx": RUNTIME_NOTES}
MISSING_CAMERA = ("fail", "skip")  # an unreadable image stops the run, or that camera is left out of its frame


@dataclasses.dataclass
class CameraFrame:
    """The six cameras of one keyframe as a batch of one (on the model's device), with their poses."""

    row: int
    scene: int
    timestamp: int                    # LIDAR_TOP time, microseconds
    ego2global: np.ndarray            # 4 x 4 LIDAR_TOP ego pose (float64)
    images: Tensor                    # 1 x N x 3 x H x W, normalised network images
    intrinsics: Tensor                # 1 x N x 3 x 3, original image pixels
    sensor2ego: Tensor                # 1 x N x 4 x 4
    ida: Tensor                       # 1 x N x 3 x 3, original pixel -> network pixel
    sample: dict                      # the ingest row's calibration and poses (float64)
    raw: list[np.ndarray | None]      # N original RGB images H0 x W0 x 3 (for --video); None: dropped
    dropped: list[int] = dataclasses.field(default_factory=list)  # cameras left out (unreadable, --missing-camera)


def read_frame(reader: IngestReader, row: int, data: DataConfig, device: torch.device, *,
               missing: str = "fail") -> CameraFrame:
    """One keyframe's six images and calibration. A missing or unreadable image is a StageError naming it, or with
    ``missing="skip"`` that camera is dropped: its raw image None, its network image zeros (:attr:`dropped`)."""
    s = reader.sample(row)
    ida = image_transforms(s["image_hw"], data, False, np.random.default_rng(0))  # the ida features stores
    raw = [read_image(reader, p, missing) for p in s["image_path"]]
    dropped = [c for c, img in enumerate(raw) if img is None]
    read = [c for c, img in enumerate(raw) if img is not None]
    images = np.zeros((len(raw), 3, *data.image_size), np.float32)  # N x 3 x H x W, a dropped camera's zeros
    if read:
        images[read] = network_images([raw[c] for c in read], ida[read], data.image_size)
    as_t = lambda a: torch.from_numpy(np.asarray(a)).float()[None].to(device)  # noqa: E731
    return CameraFrame(row, int(s["scene"]), int(s["timestamp"]), np.asarray(s["lidar_ego2global"], np.float64),
                       as_t(images), as_t(s["cam_intrinsic"]), as_t(s["cam_sensor2ego"]), as_t(ida), s, raw, dropped)


def read_image(reader: IngestReader, path: str, missing: str) -> np.ndarray | None:
    """One camera's RGB image; unreadable: the reader's StageError, or None with ``missing="skip"``."""
    try:
        return reader.image(path)
    except StageError:
        if missing == "skip":
            return None
        raise


def stereo_transforms(curr: CameraFrame, prev: CameraFrame) -> Tensor:
    """``cam_curr n -> cam_prev m`` ``[1, N, M, 4, 4]`` between two keyframes (each camera's own ego pose)."""
    poses = [torch.from_numpy(np.asarray(f.sample[k], np.float64))[None]
             for f in (curr, prev) for k in ("cam_ego2global", "cam_sensor2ego")]
    return curr2prev_transforms(*poses).to(curr.images.device)


class HistoryRing(RuntimeRing):
    """The last T+1 frames of one scene: ``(map [C, H, W], LIDAR_TOP ego2global [4, 4], timestamp us)``, the maps kept
    as torch tensors on the model's device (the ring of :class:`sfcli_runtime.history.HistoryRing`).

    Kept as float16: :func:`~pipelines.data.history.assemble_volume` rounds every map to float16 before it warps it
    (as the stores hold maps), so rounding once here gives the same volume and halves the ring.
    """

    @staticmethod
    def kept(bev: Tensor) -> Tensor:
        return bev.to(torch.float16)

    def slots(self) -> np.ndarray:
        """Ring index (0 = oldest kept) shown in each slot ``[T+1]``: :func:`history_slots`' rule, the oldest kept
        frame standing for the scene start."""
        start = np.zeros(len(self.maps), bool)
        start[0] = True
        return history_slots(start, self.frames)[-1]

    def ages(self, slots: np.ndarray) -> np.ndarray:
        """Age of each slot in seconds ``[T+1]`` (float32) from the kept frames' real timestamps."""
        return slot_ages(np.asarray(self.times, np.int64), slots[None])[0]

    def volume(self, slots: np.ndarray, grid: BevGrid) -> Tensor:
        """Current map and the kept ones, each warped from its own frame into the current one in one
        :func:`~pipelines.data.history.assemble_volume` call: ``[T+1, C, H, W]`` float16 (as costvolume stores it)."""
        transforms = slot_transforms(np.stack(self.poses), slots[None])[0]  # T x 4 x 4, bev_prev <- bev_curr
        return assemble_volume(self.maps, self.history, self.frames, transforms, grid)


class FrameClock:
    """Wall milliseconds of the named phases of one frame (CUDA synchronised at both ends of every phase)."""

    def __init__(self, device: torch.device) -> None:
        self.ms: dict[str, float] = {}
        self._sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self._sync()
        t = time.perf_counter()
        yield
        self._sync()
        self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (time.perf_counter() - t)


def timing_report(per_frame: Sequence[dict[str, float]], *, frames: int, device: torch.device, runtime: str = "torch",
                  phases: Sequence[str] = PHASES, warmup: int = WARMUP_FRAMES) -> dict:
    """``timing.json`` (:func:`sfcli_runtime.timing.timing_report`: per phase and total median / p90 / mean ms after
    the first ``warmup`` frames, FPS) of a runtime's ``phases``."""
    return runtime_timing(per_frame, phases=phases, frames=frames, device=str(device), runtime=runtime,
                          notes=RUNTIME_PHASE_NOTES.get(runtime), warmup=warmup)


@dataclasses.dataclass
class FrameResult:
    """What the detector made of one keyframe."""

    row: int
    boxes: dict[str, np.ndarray]      # BEV-frame boxes, best first (decode.decode's keys)
    ages: np.ndarray                  # [T+1] seconds, as passed to the head
    history: int                      # real history frames in the volume
    ms: dict[str, float]              # wall milliseconds per phase (PHASES)
    volume: np.ndarray | None = None  # [T+1, C, H, W] float16, only with keep_volume
    dropped: list[int] = dataclasses.field(default_factory=list)  # cameras left out of this frame


class StreamingLoop(Protocol):
    """What :func:`walk` and ``sfcli detect`` drive, batch 1, frame by frame: the torch runtime
    (:class:`StreamingDetector`) or the ONNX one (:class:`pipelines.inference.onnx_runtime.OnnxStreamingDetector`).
    ``frames`` is the history length T, ``phases`` the names of its timed phases."""

    frames: int
    grid: BevGrid
    phases: tuple[str, ...]

    def reset(self) -> None:
        """A new scene: no history, no previous keyframe for stereo."""

    def step(self, reader: IngestReader, row: int) -> tuple[FrameResult, CameraFrame]:
        """Detect on ingest row ``row`` (rows of a scene in time order)."""


class StreamingDetector:
    """The torch runtime: read the frame, encoder + stereo -> lift -> history ring -> phase-2 fusion + head ->
    decode, keeping the scene, the previous keyframe's matching features and the ring.

    ``encoder``: the phase-1 depth encoder (eval mode); ``lifter``: splat + per-frame BEV layers; ``fusion``: the
    phase-2 model, whose ``frames`` is T. ``missing``: an unreadable image stops the run (``fail``) or drops its
    camera from that frame (``skip``: its depth is zeroed, so it adds nothing to the BEV map, and stereo does not
    look into it).
    """

    phases = PHASES

    def __init__(self, encoder: DepthEncoder, lifter: FrameLifter, fusion: FusionDetector, *, data: DataConfig,
                 device: torch.device, keep_volume: bool = False, missing: str = "fail") -> None:
        self.frames, self.grid, self.data, self.decode = fusion.frames, lifter.grid, data, fusion.cfg.decode
        self.device, self.keep_volume, self.missing = device, keep_volume, missing
        self.encoder, self.lifter, self.fusion = encoder.eval(), lifter, fusion.eval()
        self.ring = HistoryRing(self.frames)
        self.scene: int | None = None
        self.prev: tuple[Tensor, CameraFrame] | None = None

    def reset(self, scene: int | None = None) -> None:
        """A new scene: no history, no previous keyframe for stereo."""
        self.scene, self.prev = scene, None
        self.ring.reset()

    @torch.inference_mode()
    def step(self, reader: IngestReader, row: int) -> tuple[FrameResult, CameraFrame]:
        """Detect on ingest row ``row`` (rows of a scene in time order; a new scene resets the state)."""
        clock = FrameClock(self.device)
        with clock("images"):
            frame = read_frame(reader, row, self.data, self.device, missing=self.missing)
        if frame.scene != self.scene:
            self.reset(frame.scene)
        with clock("encoder + stereo"):
            context, depth = self.encode(frame)
        with clock("lift"):
            bev = self.lift(context, depth, frame)
        with clock("history warp"):
            volume, ages, history = self.remember(bev, frame)
        with clock("head"):
            maps = self.fusion({"volume": volume[None], "ages": torch.from_numpy(ages)[None].to(self.device)})
        with clock("decode"):
            boxes = {k: v.cpu().numpy() for k, v in decode(maps, self.grid, self.decode)[0].items()}
        kept = volume.half().cpu().numpy() if self.keep_volume else None
        return FrameResult(row, boxes, ages, history, clock.ms, kept, frame.dropped), frame

    def encode(self, frame: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
        """Context ``[1, N, C, h, w]`` and depth probabilities ``[1, N, D, h, w]``, float16 as features stores them
        (a dropped camera's depth zero); keeps this frame's matching features for the next one."""
        out = self.encoder(frame.images, frame.intrinsics, frame.sensor2ego, frame.ida, self.previous(frame))
        self.prev = (out.match, frame) if out.match is not None else None
        depth = out.depth_logits.softmax(2).half().cpu().numpy()
        depth[:, frame.dropped] = 0
        return out.context.half().cpu().numpy(), depth

    def previous(self, frame: CameraFrame) -> PrevFrame | None:
        """What stereo matches against: the previous keyframe, or the frame itself at a scene start (None, or with a
        dropped camera the frame's own rig with that camera unseen); a dropped previous camera is unseen."""
        if self.prev is not None:
            match, pf = self.prev
            return PrevFrame(match, pf.intrinsics, pf.ida, unseen_cameras(stereo_transforms(frame, pf), pf.dropped))
        if frame.dropped:
            own = unseen_cameras(self_curr2prev(frame.sensor2ego), frame.dropped)
            return PrevFrame(None, frame.intrinsics, frame.ida, own)
        return None

    def lift(self, context: np.ndarray, depth: np.ndarray, frame: CameraFrame) -> Tensor:
        """The frame's BEV map after the per-frame BEV layers ``[C, H, W]`` (float32, on the device)."""
        s = frame.sample
        ida = frame.ida.cpu().numpy()  # 1 x N x 3 x 3 float32, as features.zarr stores it
        return self.lifter(context, depth, s["cam2bev"][None], s["cam_intrinsic"][None], ida)[0]

    def remember(self, bev: Tensor, frame: CameraFrame) -> tuple[Tensor, np.ndarray, int]:
        """Push the map; the volume ``[T+1, C, H, W]`` (float16 values, as costvolume stores them, in float32 as
        the head reads them), the ages ``[T+1]`` and the real history count."""
        self.ring.push(bev, frame.ego2global, frame.timestamp)
        slots = self.ring.slots()
        volume = self.ring.volume(slots, self.grid)  # float16, as the costvolume store holds it
        return volume.float(), self.ring.ages(slots), self.ring.history


def walk(detector: StreamingLoop, reader: IngestReader, scenes: Iterable[np.ndarray], *,
         on_frame: Callable[[FrameResult, CameraFrame], None] | None = None,
         progress: Callable[[list, int], Iterable] = lambda it, n: it) -> list[FrameResult]:
    """Run the detector over each scene's rows in order (state reset at every scene start); ``on_frame`` sees each
    result, ``progress`` wraps the frames (``StageRun.track``)."""
    frames = [(k, int(row)) for k, rows in enumerate(scenes) for row in rows]
    results, scene = [], None
    for k, row in progress(frames, len(frames)):
        if k != scene:
            detector.reset()
            scene = k
        result, frame = detector.step(reader, row)
        if on_frame is not None:
            on_frame(result, frame)
        results.append(result)
    return results


def build_detector(checkpoint: Path, fusion: Path | FusionDetector, device: torch.device, *,
                   keep_volume: bool = False, missing: str = "fail") -> StreamingDetector:
    """A :class:`StreamingDetector` from an encoder checkpoint and a phase-2 checkpoint (or a phase-2 model);
    a phase-2 model of another ``[model]`` / ``[grid]`` than the encoder's is refused."""
    ckpt, cfg, encoder = load_encoder(checkpoint, device)
    if isinstance(fusion, FusionDetector):
        model = fusion
    else:
        fusion_ckpt, model = load_fusion(fusion, device)
        require_same_encoder(fusion_ckpt, Path(fusion), str(ckpt["fingerprint"]), str(checkpoint))
    require_same_model(cfg, model.cfg, Path(checkpoint), Path("-" if isinstance(fusion, FusionDetector) else fusion))
    layers, _, _ = load_bev_layers(ckpt, Path(checkpoint))
    h, w = cfg.data.image_size
    lifter = make_lifter(layers, cfg, image_size=(h, w), feature_hw=(h // STRIDE, w // STRIDE), device=device)
    return StreamingDetector(encoder.encoder, lifter, model.to(device), data=cfg.data, device=device,
                             keep_volume=keep_volume, missing=missing)
