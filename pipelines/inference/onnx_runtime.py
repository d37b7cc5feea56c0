"""``sfcli detect --runtime onnx``: an ``sfcli export`` folder run by the torch-free runtime (``runtime/``,
:mod:`sfcli_runtime`: numpy on the host, ONNX Runtime for the two graphs), walked over an ingest store's rows as
the torch runtime walks them.

This module only adapts it to :func:`~pipelines.inference.streaming.walk`: the keyframes come from the runtime's own
ingest reader (the images warped by its own test-time transform), and the export's fingerprints are checked
against ``--encoder`` / ``--fusion`` when those are given.
"""
from __future__ import annotations

from pathlib import Path

from pipelines.core.contract import StageError
from pipelines.core.geometry import BevGrid
from pipelines.data.reader import IngestReader
from pipelines.inference.export import Sources, require_packages
from pipelines.inference.streaming import FrameResult
from sfcli_runtime import Refused, Runtime
from sfcli_runtime.ingest import IngestSource
from sfcli_runtime.loop import PHASES


class OnnxStreamingDetector:
    """:class:`sfcli_runtime.Runtime` as a :class:`~pipelines.inference.streaming.StreamingLoop` over ``ingest``."""

    phases = PHASES

    def __init__(self, runtime: Runtime, ingest: str, *, images_root: str | None = None, missing: str = "fail"):
        self.runtime = runtime
        s = runtime.settings
        self.frames, self.grid = runtime.frames, BevGrid(**runtime.model.manifest["grid"])
        self.source = refused_as_stage_error(IngestSource, ingest, cameras=s.cameras, images_root=images_root,
                                             missing=missing)

    def reset(self) -> None:
        self.runtime.reset()

    def step(self, reader: IngestReader, row: int):
        """Detect on ingest row ``row``; returns the result and the frame (``raw``, ``row``, ``scene``: for videos)."""
        frame, read_ms = refused_as_stage_error(self.source.timed_frame, row)
        det = refused_as_stage_error(self.runtime.step, frame)
        det.ms["images"] += read_ms  # the torch runtime's "images" phase reads the files too
        return FrameResult(row, det.boxes, det.ages, det.history, det.ms, None, det.dropped), frame


def refused_as_stage_error(fn, *args, **kwargs):
    """``fn(...)``, the runtime's one-line refusals raised as this package's StageError."""
    try:
        return fn(*args, **kwargs)
    except Refused as e:
        raise StageError(str(e)) from None


def require_sources(folder: Path, manifest: dict, *, encoder: str | None, fusion: str | None) -> None:
    """With ``--encoder`` / ``--fusion`` given too, refuse graphs exported from other checkpoints (fingerprints)."""
    s = Sources(**manifest["sources"])
    for given, have, name in ((encoder, s.encoder_fingerprint, "encoder"), (fusion, s.fusion_fingerprint, "fusion")):
        if given is not None and given != have:
            raise StageError(f"--model {folder}: exported from {name} {have}, but the given {name} checkpoint is "
                             f"{given}; re-export with `sfcli export`")


def build_onnx_detector(folder: Path, ingest: str, *, threads: int = 1, encoder: str | None = None,
                        fusion: str | None = None, images_root: str | None = None,
                        missing: str = "fail") -> OnnxStreamingDetector:
    """An :class:`OnnxStreamingDetector` of an export folder over ``ingest`` (``threads`` ONNX Runtime threads);
    with the fingerprints of ``encoder`` / ``fusion`` checkpoints given, graphs exported from others are refused."""
    require_packages(exporting=False)
    runtime = refused_as_stage_error(Runtime, folder, threads=threads)
    require_sources(Path(folder), runtime.model.manifest, encoder=encoder, fusion=fusion)
    return OnnxStreamingDetector(runtime, ingest, images_root=images_root, missing=missing)
