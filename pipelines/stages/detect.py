"""``sfcli detect``: streaming detection from the cameras, frame by frame, keeping its own history (issue 13).

The staged caches (``features`` -> ``costvolume`` -> ``eval``) are how a detector is trained and ablated; this is how
a car would run it, like the reference test loop (batch 1, a history queue). Each scene's keyframes are walked in
time order, and per frame:

1. **images**: the six camera images, read and warped by the test-time ``ida`` exactly as ``features`` reads them
   (:class:`pipelines.data.pairs.PairDataset` with ``train=False``);
2. **encoder + stereo**: the phase-1 :class:`~pipelines.model.depthnet.DepthEncoder` against the previous walked
   keyframe of the scene, whose matching features are kept from the previous step (a scene's first frame matches
   itself);
3. **lift**: lift-splat + the per-frame BEV layers (:class:`pipelines.stages.costvolume.FrameLifter`, whose splat
   plan is built once per rig geometry) -> map ``C x H x W``;
4. **history warp**: a ring of the last T+1 ``(map, LIDAR_TOP ego2global, timestamp)``; slot ``j`` shows walked
   frame ``max(r - j, scene start)`` (the rule of :func:`~pipelines.data.history.history_slots`, so a scene's
   first frame repeats with its true age 0), ages come from the real timestamps (a dropped keyframe gives the
   true, larger age), and every kept map is warped from its own frame into the current one in one
   :func:`~pipelines.data.history.assemble_volume` call, the one ``costvolume`` uses (nothing is re-warped step
   after step);
5. **head**: the phase-2 :class:`~pipelines.model.fusion.FusionDetector` (T from the head checkpoint);
6. **decode**: :func:`pipelines.evaluation.decode.decode`.

Equal to the staged path by construction: values are rounded to float16 where the stores round them (context and
softmaxed depth after the encoder, as ``features.zarr`` stores them; the maps and the volume inside
:func:`~pipelines.data.history.assemble_volume`, as ``costvolume-T.zarr`` holds them), and every step is the staged
code itself.

Outputs in ``out`` (written into ``<out>.partial`` and renamed at the end, so a killed run never looks complete):
``results_nusc.json`` (devkit submission format), ``metrics_summary.json`` / ``metrics_details.json`` and
``plots/`` when the walked samples are a whole split with GT (the code of ``sfcli eval``), ``timing.json``
(per-frame latency per phase, median, p90, FPS) and with ``video`` one ``<scene>.mp4`` (or ``.gif``) per scene.
"""
from __future__ import annotations

import dataclasses
import json
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import zarr
from torch import Tensor

from pipelines.core import stores
from pipelines.core.config import Config, DataConfig
from pipelines.core.contract import StageError, StageRun, atomic_dir, claim_output, dir_bytes
from pipelines.core.geometry import BevGrid
from pipelines.data.history import assemble_volume, history_slots, slot_ages, slot_transforms
from pipelines.data.pairs import image_transforms, network_images
from pipelines.data.reader import IngestReader
from pipelines.evaluation.decode import decode
from pipelines.evaluation.submission import DEFAULT_META, write_submission
from pipelines.evaluation.video import SceneVideo, compose_frame
from pipelines.model.depthnet import DepthEncoder
from pipelines.model.encoder import STRIDE, EncoderModel
from pipelines.model.fusion import FusionDetector
from pipelines.model.splat import depth_bin_centres
from pipelines.model.stereo import PrevFrame, curr2prev_transforms
from pipelines.stages.common import load_stage_checkpoint, pick_device, split_rows, stored_config
from pipelines.stages.costvolume import FrameLifter, load_bev_layers, scene_bounds
from pipelines.stages.evaluate import DEFAULT_SPLIT_SUFFIX, SUBMISSION_NAME, predictions_to_boxes, run_eval

PHASES = ("images", "encoder + stereo", "lift", "history warp", "head", "decode")
WARMUP_FRAMES = 1        # the first frame builds the splat plan and allocates: left out of the latency statistics


# ----------------------------------------------------------------------------- one keyframe's camera inputs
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


# ----------------------------------------------------------------------------- the history ring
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


# ----------------------------------------------------------------------------- timing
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


def timing_report(per_frame: Sequence[dict[str, float]], *, frames: int, device: torch.device,
                  warmup: int = WARMUP_FRAMES) -> dict:
    """``timing.json``: per phase and total median / p90 / mean ms over the frames after the first ``warmup``,
    FPS (1000 / median total)."""
    timed = list(per_frame[warmup:]) or list(per_frame)
    total = [sum(f[p] for p in PHASES) for f in timed]
    return {"history_frames": frames, "device": str(device), "frames": len(per_frame),
            "timed_frames": len(timed), "warmup_frames": len(per_frame) - len(timed),
            "phases_ms": {p: stats([f[p] for f in timed]) for p in PHASES}, "total_ms": stats(total),
            "fps": round(1e3 / float(np.median(total)), 3), "fps_mean": round(1e3 / float(np.mean(total)), 3),
            "per_frame_ms": [{p: round(f[p], 3) for p in PHASES} for f in per_frame]}


# ----------------------------------------------------------------------------- the streaming detector
@dataclasses.dataclass
class FrameResult:
    """What the detector made of one keyframe."""

    row: int
    boxes: dict[str, np.ndarray]      # BEV-frame boxes, best first (decode.decode's keys)
    ages: np.ndarray                  # [T+1] seconds, as passed to the head
    history: int                      # real history frames in the volume
    ms: dict[str, float]              # wall milliseconds per phase (PHASES)
    volume: np.ndarray | None = None  # [T+1, C, H, W] float16, only with keep_volume


class StreamingDetector:
    """Encoder + stereo -> lift -> history ring -> phase-2 head -> decode, one keyframe at a time (batch 1).

    ``encoder``: the phase-1 depth encoder (eval mode); ``lifter``: splat + per-frame BEV layers; ``head``: the
    phase-2 model, whose ``frames`` is T. State: the scene, the previous keyframe's matching features and the ring.
    """

    def __init__(self, encoder: DepthEncoder, lifter: FrameLifter, head: FusionDetector, *, data: DataConfig,
                 device: torch.device, keep_volume: bool = False) -> None:
        self.encoder, self.lifter, self.head = encoder.eval(), lifter, head.eval()
        self.data, self.device, self.keep_volume = data, device, keep_volume
        self.ring = HistoryRing(head.frames)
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
            frame = read_frame(reader, row, self.data, self.device)
        if frame.scene != self.scene:
            self.reset(frame.scene)
        with clock("encoder + stereo"):
            context, depth = self.encode(frame)
        with clock("lift"):
            bev = self.lift(context, depth, frame)
        with clock("history warp"):
            volume, ages, history = self.remember(bev, frame)
        with clock("head"):
            maps = self.head({"volume": volume[None], "ages": torch.from_numpy(ages)[None].to(self.device)})
        with clock("decode"):
            boxes = {k: v.cpu().numpy() for k, v in decode(maps, self.head.grid)[0].items()}
        kept = volume.half().cpu().numpy() if self.keep_volume else None
        return FrameResult(row, boxes, ages, history, clock.ms, kept), frame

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

    def remember(self, bev: Tensor, frame: CameraFrame) -> tuple[Tensor, np.ndarray, int]:
        """Push the map; the volume ``[T+1, C, H, W]`` (float16 values, as costvolume stores them, in float32 as
        the head reads them), the ages ``[T+1]`` and the real history count."""
        self.ring.push(bev, frame.ego2global, frame.timestamp)
        slots = self.ring.slots()
        volume = self.ring.volume(slots, self.lifter.grid)  # float16, as the costvolume store holds it
        return volume.float(), self.ring.ages(slots), self.ring.history


# ----------------------------------------------------------------------------- models from checkpoints
def load_encoder(checkpoint: Path, device: torch.device) -> tuple[dict, Config, DepthEncoder]:
    """The phase-1 checkpoint, its config and its depth encoder (eval mode, on ``device``)."""
    ckpt = load_stage_checkpoint(Path(checkpoint), "encoder", "sfcli train --stage encoder")
    cfg = stored_config(ckpt["config"])
    model = EncoderModel(cfg)
    model.load_state_dict(ckpt["model"])
    return ckpt, cfg, model.encoder.to(device).eval()


def load_head(path: Path, device: torch.device) -> FusionDetector:
    """The phase-2 model of a head checkpoint (EMA weights when present, as ``sfcli eval`` loads it)."""
    ckpt = load_stage_checkpoint(Path(path), "head", "sfcli train --costvolume ...")
    model = FusionDetector(stored_config(ckpt["config"]), int(ckpt["frames"])).to(device)
    model.load_state_dict(ckpt["ema"] if ckpt.get("ema") else ckpt["model"])
    return model.eval()


def make_frame_lifter(ckpt: dict, checkpoint: Path, cfg: Config, device: torch.device) -> FrameLifter:
    """Splat + per-frame BEV layers of the encoder checkpoint, for its network input size."""
    layers, _, _ = load_bev_layers(ckpt, Path(checkpoint))
    m, (h, w) = cfg.model, cfg.data.image_size
    return FrameLifter(layers.to(device), cfg.grid, depth_bin_centres(m.depth_min, m.depth_max, m.depth_step, device),
                       (m.z_min, m.z_max), (h, w), (h // STRIDE, w // STRIDE), device)


def check_same_model(encoder: Config, head: FusionDetector, checkpoint: Path, head_path: Path) -> None:
    """Refuse a head whose ``[model]`` or ``[grid]`` differs from the encoder's (names the first key)."""
    for name in ("model", "grid"):
        a, b = dataclasses.asdict(getattr(encoder, name)), dataclasses.asdict(getattr(head.cfg, name))
        for key in a:
            if a[key] != b[key]:
                raise StageError(f"{head_path}: config [{name}] {key} = {b[key]!r} but encoder {checkpoint} has "
                                 f"{a[key]!r}; pass the head trained on this encoder's costvolume")


def build_detector(checkpoint: Path, head: Path | FusionDetector, device: torch.device, *,
                   keep_volume: bool = False) -> StreamingDetector:
    """A :class:`StreamingDetector` from an encoder checkpoint and a head checkpoint (or a head model)."""
    ckpt, cfg, encoder = load_encoder(checkpoint, device)
    model = head if isinstance(head, FusionDetector) else load_head(head, device)
    check_same_model(cfg, model, checkpoint, Path(str(head)) if not isinstance(head, FusionDetector) else Path("-"))
    lifter = make_frame_lifter(ckpt, checkpoint, cfg, device)
    return StreamingDetector(encoder, lifter, model.to(device), data=cfg.data, device=device,
                             keep_volume=keep_volume)


# ----------------------------------------------------------------------------- which keyframes
def walked_scenes(ingest: zarr.Group, url: str, split: str | None, scenes: Sequence[str] | None) -> list[np.ndarray]:
    """Rows of each walked scene, in time order: the split's scenes (default ``*val``), or only ``scenes``."""
    bounds = scene_bounds(ingest, url)
    rows = split_rows(ingest, split, DEFAULT_SPLIT_SUFFIX)
    names = scene_names(ingest)
    if scenes:
        unknown = sorted(set(scenes) - set(names[rows]))
        if unknown:
            have = sorted(set(names[rows]))
            listed = ", ".join(have[:8]) + (", ..." if len(have) > 8 else "")
            raise StageError(f"--scene {unknown[0]}: no such scene in the split (it has: {listed})")
    keep = np.isin(np.arange(len(names)), rows) & (np.isin(names, list(scenes)) if scenes else True)
    return [np.arange(a, b)[keep[a:b]] for a, b in bounds if keep[a:b].any()]


def scene_names(ingest: zarr.Group) -> np.ndarray:
    """Scene name of every row ``[N]`` (numpy str)."""
    return np.array([str(s) for s in np.asarray(ingest["samples/scene_name"][:])])


def split_has_gt(ingest: zarr.Group, rows: np.ndarray) -> bool:
    """Whether any GT box is stored for ``rows`` (a test split has none)."""
    off = stores.ragged_offsets(ingest["boxes"], "center")
    return bool((off[rows + 1] - off[rows]).sum() > 0)


def _ignore(result: FrameResult, frame: CameraFrame) -> None:
    """The default ``on_frame`` of :func:`walk`: nothing."""


def walk(detector: StreamingDetector, reader: IngestReader, scenes: Iterable[np.ndarray], *,
         on_frame: Callable[[FrameResult, CameraFrame], None] = _ignore,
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
        on_frame(result, frame)
        results.append(result)
    return results


# ----------------------------------------------------------------------------- videos
class VideoRecorder:
    """``on_frame`` hook for :func:`walk`: one video per scene in ``folder`` (BEV preds + GT beside the cameras)."""

    def __init__(self, folder: Path, reader: IngestReader, grid: BevGrid, names: np.ndarray) -> None:
        self.folder, self.reader, self.names = folder, reader, names
        self.extent = 1.05 * max(abs(grid.x_min), grid.x_max, abs(grid.y_min), grid.y_max)
        self.scene, self.video, self.written = None, None, []

    def __call__(self, result: FrameResult, frame: CameraFrame) -> None:
        if frame.scene != self.scene:
            self.close()
            self.scene, self.video = frame.scene, SceneVideo(self.folder / str(self.names[frame.row]))
        gt = self.reader.boxes(frame.row)
        title = f"{self.names[frame.row]}  row {frame.row}  history {result.history}  GT {len(gt['yaw'])}  " \
                f"pred {len(result.boxes['score'])}"
        self.video.add(compose_frame(frame.raw, gt, result.boxes, title, self.extent))

    def close(self) -> None:
        """Finish the current scene's file."""
        if self.video is not None:
            path = self.video.close()
            self.written += [path] if path else []
            self.video = None


# ----------------------------------------------------------------------------- outputs
def write_outputs(tmp: Path, results: Sequence[FrameResult], *, ingest_url: str, split: str | None,
                  whole_split: bool, timing: dict, run: StageRun) -> dict | None:
    """``results_nusc.json``, the metric files when the walked rows are a whole split with GT, ``timing.json``;
    returns the metric summary (None without metrics)."""
    ingest = stores.open_store(ingest_url)
    rows = np.array([r.row for r in results], np.int64)
    preds = [r.boxes for r in results]
    summary = None
    if whole_split and split_has_gt(ingest, rows):
        summary = run_eval(ingest_url, tmp, split, run, preds=preds, renders=0)
    else:
        write_submission(tmp / SUBMISSION_NAME, predictions_to_boxes(preds, ingest, rows), DEFAULT_META)
    (tmp / "timing.json").write_text(json.dumps(timing, indent=2))
    return summary


def say_latency(run: StageRun, timing: dict) -> None:
    """One line: median per-frame latency per phase and FPS."""
    parts = ", ".join(f"{p} {v['median']:.1f}" for p, v in timing["phases_ms"].items())
    run.say(f"T = {timing['history_frames']}, {timing['device']}: median {timing['total_ms']['median']:.1f} ms/frame "
            f"({timing['fps']:.2f} FPS; {parts} ms)")


# ----------------------------------------------------------------------------- the stage
def detect(ingest_url: str, checkpoint: Path, head: Path, out: Path, *, split: str | None = None,
           scenes: Sequence[str] | None = None, device: str = "auto", video: bool = False, overwrite: bool = False,
           dataroot: str | None = None, run: StageRun) -> dict:
    """``sfcli detect``: walk the scenes of a split frame by frame and write the outputs of the module docstring.

    An existing ``out`` is refused without ``overwrite``; everything is written into ``<out>.partial`` and renamed
    onto ``out`` only once complete (a failure removes the partial folder; a kill leaves only it behind).
    """
    out = Path(out)
    claim_output(out, overwrite, False, True if out.exists() else None)
    dev = pick_device(device)
    ingest = stores.require_complete(ingest_url, "ingest", f"sfcli ingest DATAROOT --out {ingest_url}")
    walked = walked_scenes(ingest, ingest_url, split, scenes)
    detector = build_detector(Path(checkpoint), Path(head), dev)
    reader = IngestReader(ingest_url, dataroot)
    n = sum(len(r) for r in walked)
    run.say(f"{len(walked)} scenes, {n} keyframes, T = {detector.head.frames} history frames, device {dev}")
    with atomic_dir(out) as tmp:
        names = scene_names(ingest)
        recorder = VideoRecorder(tmp, reader, detector.lifter.grid, names) if video else None
        with run.phase("detect"):
            results = walk(detector, reader, walked, on_frame=recorder or _ignore,
                           progress=lambda it, k: run.track(it, k, "frames"))
        if recorder:
            recorder.close()
            run.extra["videos"] = str(len(recorder.written))
        timing = timing_report([r.ms for r in results], frames=detector.head.frames, device=dev)
        say_latency(run, timing)
        summary = write_outputs(tmp, results, ingest_url=ingest_url, split=split, whole_split=not scenes,
                                timing=timing, run=run)
    _finish(run, n, out, summary, timing)
    return {"metrics": summary, "timing": timing, **run.print_summary()}


def _finish(run: StageRun, n: int, out: Path, summary: dict | None, timing: dict) -> None:
    """Fill ``run``'s closing summary."""
    run.items, run.item_name = n, "frames"
    run.bytes_written = dir_bytes(out)
    run.extra.update({"median latency": f"{timing['total_ms']['median']:.1f} ms ({timing['fps']:.2f} FPS)",
                      "outputs": str(out)})
    if summary is not None:
        run.extra.update({"mAP": f"{summary['mean_ap']:.4f}", "NDS": f"{summary['nd_score']:.4f}"})
