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

import abc
import dataclasses
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipelines.core.config import DataConfig, DecodeConfig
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
from pipelines.model.stereo import PrevFrame

PHASES = ("images", "encoder + stereo", "lift", "history warp", "head", "decode")


RUNTIME_PHASE_NOTES = {"onnx": {"lift": "host geometry: the cached splat plan and the stereo inputs",
                                "encoder + stereo": "frame.onnx: encoder, stereo, splat and the per-frame BEV layers"}}
WARMUP_FRAMES = 1        # the first frame builds the splat plan and allocates: left out of the latency statistics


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
    raw: list[np.ndarray]             # N original RGB images H0 x W0 x 3 (for --video)


def read_frame(reader: IngestReader, row: int, data: DataConfig, device: torch.device) -> CameraFrame:
    """One keyframe's six images and calibration; a missing or unreadable image is a StageError naming it."""
    s = reader.sample(row)
    ida = image_transforms(s["image_hw"], data, False, np.random.default_rng(0))  # the ida features stores
    raw = [reader.image(p) for p in s["image_path"]]
    images = network_images(raw, ida, data.image_size)
    as_t = lambda a: torch.from_numpy(np.asarray(a)).float()[None].to(device)  # noqa: E731
    return CameraFrame(row, int(s["scene"]), int(s["timestamp"]), np.asarray(s["lidar_ego2global"], np.float64),
                       as_t(images), as_t(s["cam_intrinsic"]), as_t(s["cam_sensor2ego"]), as_t(ida), s, raw)


def stereo_transforms(curr: CameraFrame, prev: CameraFrame) -> Tensor:
    """``cam_curr n -> cam_prev m`` ``[1, N, M, 4, 4]`` between two keyframes (each camera's own ego pose)."""
    poses = [torch.from_numpy(np.asarray(f.sample[k], np.float64))[None]
             for f in (curr, prev) for k in ("cam_ego2global", "cam_sensor2ego")]
    return curr2prev_transforms(*poses).to(curr.images.device)


class HistoryRing:
    """The last T+1 frames of one scene: ``(map [C, H, W], LIDAR_TOP ego2global [4, 4], timestamp us)``."""

    def __init__(self, frames: int) -> None:
        self.frames = frames
        self.maps: deque = deque(maxlen=frames + 1)
        self.poses: deque = deque(maxlen=frames + 1)
        self.times: deque = deque(maxlen=frames + 1)

    def reset(self) -> None:
        """Forget everything (a scene starts)."""
        for d in (self.maps, self.poses, self.times):
            d.clear()

    def push(self, bev: Tensor, ego2global: np.ndarray, timestamp: int) -> None:
        """Keep the current frame's map ``[C, H, W]`` (the oldest falls out once T+1 are kept).

        Kept as float16: :func:`~pipelines.data.history.assemble_volume` rounds every map to float16 before it
        warps it (as the stores hold maps), so rounding once here gives the same volume and halves the ring.
        """
        self.maps.append(bev.to(torch.float16))
        self.poses.append(np.asarray(ego2global, np.float64))
        self.times.append(int(timestamp))

    @property
    def history(self) -> int:
        """Real history frames: ``min(frames kept - 1, T)``."""
        return min(len(self.maps) - 1, self.frames)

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


def stats(values: Sequence[float]) -> dict[str, float]:
    """Median, p90 and mean of ``values`` (ms), rounded to µs."""
    v = np.asarray(values, np.float64)
    return {"median": round(float(np.median(v)), 3), "p90": round(float(np.percentile(v, 90)), 3),
            "mean": round(float(v.mean()), 3)}


def timing_report(per_frame: Sequence[dict[str, float]], *, frames: int, device: torch.device, runtime: str = "torch",
                  warmup: int = WARMUP_FRAMES) -> dict:
    """``timing.json``: per phase and total median / p90 / mean ms over the frames after the first ``warmup``,
    FPS (1000 / median total); ``phase_notes`` says what a phase covers where a runtime draws it otherwise."""
    timed = list(per_frame[warmup:]) or list(per_frame)
    total = [sum(f[p] for p in PHASES) for f in timed]
    return {"history_frames": frames, "device": str(device), "runtime": runtime,
            "phase_notes": RUNTIME_PHASE_NOTES.get(runtime, {}), "frames": len(per_frame),
            "timed_frames": len(timed), "warmup_frames": len(per_frame) - len(timed),
            "phases_ms": {p: stats([f[p] for f in timed]) for p in PHASES}, "total_ms": stats(total),
            "fps": round(1e3 / float(np.median(total)), 3), "fps_mean": round(1e3 / float(np.mean(total)), 3),
            "per_frame_ms": [{p: round(f[p], 3) for p in PHASES} for f in per_frame]}


@dataclasses.dataclass
class FrameResult:
    """What the detector made of one keyframe."""

    row: int
    boxes: dict[str, np.ndarray]      # BEV-frame boxes, best first (decode.decode's keys)
    ages: np.ndarray                  # [T+1] seconds, as passed to the head
    history: int                      # real history frames in the volume
    ms: dict[str, float]              # wall milliseconds per phase (PHASES)
    volume: np.ndarray | None = None  # [T+1, C, H, W] float16, only with keep_volume


class StreamingLoop(abc.ABC):
    """The frame-by-frame loop (batch 1) every runtime shares: read the frame, make its BEV map
    (:meth:`frame_map`, per runtime), push it into the history ring and warp the kept maps
    (:meth:`remember`), run the fusion + head (:meth:`run_head`, per runtime), decode.

    State: the scene, the previous keyframe's matching features and the ring. ``grid`` is the BEV grid,
    ``frames`` the history length T.
    """

    def __init__(self, *, frames: int, grid: BevGrid, data: DataConfig, decode: DecodeConfig, device: torch.device,
                 keep_volume: bool = False) -> None:
        self.frames, self.grid, self.data, self.decode = frames, grid, data, decode
        self.device, self.keep_volume = device, keep_volume
        self.ring = HistoryRing(frames)
        self.scene: int | None = None
        self.prev: tuple[object, CameraFrame] | None = None

    def reset(self, scene: int | None = None) -> None:
        """A new scene: no history, no previous keyframe for stereo."""
        self.scene, self.prev = scene, None
        self.ring.reset()

    @torch.inference_mode()
    def step(self, reader: IngestReader, row: int) -> tuple[FrameResult, CameraFrame]:
        """Detect on ingest row ``row`` (rows of a scene in time order; a new scene resets the state)."""
        clock = FrameClock(self.device)
        with clock("images"):
            frame = read_frame(reader, row, self.data, self.device)
        if frame.scene != self.scene:
            self.reset(frame.scene)
        bev = self.frame_map(frame, clock)
        with clock("history warp"):
            volume, ages, history = self.remember(bev, frame)
        with clock("head"):
            maps = self.run_head(volume, ages)
        with clock("decode"):
            boxes = {k: v.cpu().numpy() for k, v in decode(maps, self.grid, self.decode)[0].items()}
        kept = volume.half().cpu().numpy() if self.keep_volume else None
        return FrameResult(row, boxes, ages, history, clock.ms, kept), frame

    @abc.abstractmethod
    def frame_map(self, frame: CameraFrame, clock: FrameClock) -> Tensor:
        """The frame's BEV map ``[C, H, W]`` (float32), timing the "encoder + stereo" and "lift" phases."""

    @abc.abstractmethod
    def run_head(self, volume: Tensor, ages: np.ndarray) -> list[dict[str, Tensor]]:
        """Volume ``[T+1, C, H, W]`` and ages ``[T+1]`` -> the head's per-task maps (batch 1)."""

    def remember(self, bev: Tensor, frame: CameraFrame) -> tuple[Tensor, np.ndarray, int]:
        """Push the map; the volume ``[T+1, C, H, W]`` (float16 values, as costvolume stores them, in float32 as
        the head reads them), the ages ``[T+1]`` and the real history count."""
        self.ring.push(bev, frame.ego2global, frame.timestamp)
        slots = self.ring.slots()
        volume = self.ring.volume(slots, self.grid)  # float16, as the costvolume store holds it
        return volume.float(), self.ring.ages(slots), self.ring.history


class StreamingDetector(StreamingLoop):
    """The torch runtime: encoder + stereo -> lift -> history ring -> phase-2 fusion + head -> decode.

    ``encoder``: the phase-1 depth encoder (eval mode); ``lifter``: splat + per-frame BEV layers; ``fusion``: the
    phase-2 model, whose ``frames`` is T.
    """

    def __init__(self, encoder: DepthEncoder, lifter: FrameLifter, fusion: FusionDetector, *, data: DataConfig,
                 device: torch.device, keep_volume: bool = False) -> None:
        super().__init__(frames=fusion.frames, grid=lifter.grid, data=data, decode=fusion.cfg.decode, device=device,
                         keep_volume=keep_volume)
        self.encoder, self.lifter, self.fusion = encoder.eval(), lifter, fusion.eval()

    def frame_map(self, frame: CameraFrame, clock: FrameClock) -> Tensor:
        with clock("encoder + stereo"):
            context, depth = self.encode(frame)
        with clock("lift"):
            return self.lift(context, depth, frame)

    def run_head(self, volume: Tensor, ages: np.ndarray) -> list[dict[str, Tensor]]:
        return self.fusion({"volume": volume[None], "ages": torch.from_numpy(ages)[None].to(self.device)})

    def encode(self, frame: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
        """Context ``[1, N, C, h, w]`` and depth probabilities ``[1, N, D, h, w]``, float16 as features stores them;
        keeps this frame's matching features for the next one."""
        prev = None
        if self.prev is not None:
            match, pf = self.prev
            prev = PrevFrame(match, pf.intrinsics, pf.ida, stereo_transforms(frame, pf))
        out = self.encoder(frame.images, frame.intrinsics, frame.sensor2ego, frame.ida, prev)
        self.prev = (out.match, frame) if out.match is not None else None
        return out.context.half().cpu().numpy(), out.depth_logits.softmax(2).half().cpu().numpy()

    def lift(self, context: np.ndarray, depth: np.ndarray, frame: CameraFrame) -> Tensor:
        """The frame's BEV map after the per-frame BEV layers ``[C, H, W]`` (float32, on the device)."""
        s = frame.sample
        ida = frame.ida.cpu().numpy()  # 1 x N x 3 x 3 float32, as features.zarr stores it
        return self.lifter(context, depth, s["cam2bev"][None], s["cam_intrinsic"][None], ida)[0]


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
                   keep_volume: bool = False) -> StreamingDetector:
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
                             keep_volume=keep_volume)
