"""``sfcli detect``: streaming detection from the cameras, frame by frame, keeping its own history (issue 13).

The staged caches (``features`` -> ``costvolume`` -> ``eval``) are how a detector is trained and ablated; this is how
a car would run it: :class:`pipelines.inference.streaming.StreamingDetector` (encoder + stereo, lift, history
ring, fusion + head, decode; its module docstring gives the steps). This driver picks the scenes, walks them
(:func:`~pipelines.inference.streaming.walk`) and writes the outputs.

Outputs in ``out`` (written into ``<out>.partial`` and renamed at the end, so a killed run never looks complete):
``results_nusc.json`` (devkit submission format), ``metrics_summary.json`` / ``metrics_details.json`` and
``plots/`` when the walked samples are a whole split with GT (the code of ``sfcli eval``), ``timing.json``
(per-frame latency per phase, median, p90, FPS) and with ``video`` one ``<scene>.mp4`` (or ``.gif``) per scene.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import zarr

from pipelines.core import stores
from pipelines.core.checkpoint import load_stage_checkpoint
from pipelines.core.contract import StageError, StageRun, atomic_dir, claim_output, dir_bytes
from pipelines.core.geometry import BevGrid
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.reader import IngestReader
from pipelines.data.scenes import scene_bounds, scene_names
from pipelines.data.splits import split_rows
from pipelines.evaluation.heldout import DEFAULT_SPLIT_SUFFIX, predictions_to_boxes
from pipelines.evaluation.report import SUBMISSION_NAME, run_eval
from pipelines.evaluation.submission import DEFAULT_META, write_submission
from pipelines.evaluation.video import SceneVideo, compose_frame
from pipelines.inference.onnx_runtime import build_onnx_detector
from pipelines.inference.streaming import (
    MISSING_CAMERA,
    CameraFrame,
    FrameResult,
    StreamingLoop,
    build_detector,
    timing_report,
    walk,
)
from pipelines.model.checkpoints import ENCODER_RERUN, ENCODER_STAGE, FUSION_RERUN, FUSION_STAGES
from pipelines.stages.common import pick_device
from sfcli_runtime.ingest import drop_warning, dropped_image

DEFAULT_ENCODER, DEFAULT_FUSION = Path("work/encoder.pt"), Path("work/fusion.pt")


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


def split_has_gt(ingest: zarr.Group, rows: np.ndarray) -> bool:
    """Whether any GT box is stored for ``rows`` (a test split has none)."""
    off = stores.ragged_offsets(ingest["boxes"], "center")
    return bool((off[rows + 1] - off[rows]).sum() > 0)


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
        raw = [np.zeros((*self.reader.sample(frame.row)["image_hw"][c], 3), np.uint8) if img is None else img
               for c, img in enumerate(frame.raw)]  # a dropped camera shows black
        self.video.add(compose_frame(raw, gt, result.boxes, title, self.extent))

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
def make_detector(runtime: str, checkpoint: Path | None, fusion: Path | None, model: Path | None,
                  device: torch.device, *, ingest: str, dataroot: str | None, missing: str) -> StreamingLoop:
    """The torch runtime's detector from the checkpoint pair (defaults ``work/encoder.pt``, ``work/fusion.pt``), or
    the ONNX one (:mod:`sfcli_runtime`) from an export folder (the checkpoints, when given, must be the ones it
    was exported from); ``missing``: what an unreadable image does (``fail`` or ``skip``)."""
    if missing not in MISSING_CAMERA:
        raise StageError(f"--missing-camera {missing}: unknown; choose fail or skip")
    if runtime == "torch":
        return build_detector(Path(checkpoint or DEFAULT_ENCODER), Path(fusion or DEFAULT_FUSION), device,
                              missing=missing)
    if runtime != "onnx":
        raise StageError(f"--runtime {runtime}: unknown; choose torch or onnx")
    if model is None:
        raise StageError("--runtime onnx needs --model DIR, a folder written by `sfcli export`")
    if device.type != "cpu":
        raise StageError(f"--runtime onnx runs on the CPU (ONNX Runtime's CPU provider), not {device}; "
                         f"pass --device cpu")
    prints = [None if p is None else str(load_stage_checkpoint(Path(p), stages, rerun)["fingerprint"])
              for p, stages, rerun in ((checkpoint, ENCODER_STAGE, ENCODER_RERUN),
                                       (fusion, FUSION_STAGES, FUSION_RERUN))]
    return build_onnx_detector(Path(model), ingest, threads=torch.get_num_threads(), encoder=prints[0],
                               fusion=prints[1], images_root=dataroot, missing=missing)


class DropLog:
    """``on_frame`` hook: every camera a frame went without, one warning line each, for ``timing.json``."""

    def __init__(self, run: StageRun, reader: IngestReader, names: np.ndarray, tokens: np.ndarray, then=None) -> None:
        self.run, self.names, self.tokens, self.then, self.dropped = run, names, tokens, then, []
        self.paths = reader.column("image_path")

    def __call__(self, result: FrameResult, frame) -> None:
        for c in result.dropped:
            entry = dropped_image(result.row, self.tokens[result.row], CAMERAS[c], self.names[result.row],
                                  self.paths[result.row, c])
            self.dropped.append(entry)
            self.run.warn(drop_warning(entry))
        if self.then is not None:
            self.then(result, frame)


def detect(ingest_url: str, checkpoint: Path | None, fusion: Path | None, out: Path, *, split: str | None = None,
           scenes: Sequence[str] | None = None, device: str = "auto", video: bool = False, runtime: str = "torch",
           model: Path | None = None, overwrite: bool = False, dataroot: str | None = None,
           missing_camera: str = "fail", run: StageRun) -> dict:
    """``sfcli detect``: walk the scenes of a split frame by frame and write the outputs of the module docstring.

    An existing ``out`` is refused without ``overwrite``; everything is written into ``<out>.partial`` and renamed
    onto ``out`` only once complete (a failure removes the partial folder; a kill leaves only it behind).
    ``missing_camera="skip"`` detects a frame without the cameras whose images cannot be read (listed in
    ``timing.json``'s ``dropped_images``, one warning each).
    """
    out = Path(out)
    claim_output(out, overwrite, False, True if out.exists() else None)
    dev = pick_device("cpu" if runtime == "onnx" and device == "auto" else device)
    ingest = stores.require_complete(ingest_url, "ingest", f"sfcli ingest DATAROOT --out {ingest_url}")
    walked = walked_scenes(ingest, ingest_url, split, scenes)
    detector = make_detector(runtime, checkpoint, fusion, model, dev, ingest=ingest_url, dataroot=dataroot,
                             missing=missing_camera)
    reader = IngestReader(ingest_url, dataroot)
    n = sum(len(r) for r in walked)
    run.say(f"{len(walked)} scenes, {n} keyframes, T = {detector.frames} history frames, device {dev}")
    with atomic_dir(out) as tmp:
        names = scene_names(ingest)
        recorder = VideoRecorder(tmp, reader, detector.grid, names) if video else None
        drops = DropLog(run, reader, names, np.asarray(ingest["samples/token"][:]), recorder)
        with run.phase("detect"):
            results = walk(detector, reader, walked, on_frame=drops, progress=lambda it, k: run.track(it, k, "frames"))
        if recorder:
            recorder.close()
            run.extra["videos"] = str(len(recorder.written))
        timing = timing_report([r.ms for r in results], frames=detector.frames, device=dev, runtime=runtime,
                               phases=detector.phases)
        timing.update({"missing_camera": missing_camera, "dropped_images": drops.dropped})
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
