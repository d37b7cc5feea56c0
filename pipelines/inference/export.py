"""``sfcli export``'s work: the two graphs of :mod:`pipelines.inference.graphs` written to ONNX, with the manifest
that states the streaming contract (what the host keeps and computes between the graphs).

A model folder holds ``frame.onnx``, ``fusion.onnx``, ``config.toml`` (the encoder's resolved config: grid, depth
bins, image size) and ``manifest.json``:

- ``graphs``: each graph's file, its inputs and outputs in order (name, shape with named dynamic axes, dtype, what
  the host puts there);
- ``host``: what the host keeps between frames (the history ring, the previous keyframe's matching features), the
  warp, the splat plan and the decode, each with the function of this project that does it;
- ``history_frames`` (T), ``cameras`` (their order), ``image_size``, ``grid``, the sources' fingerprints, and
  ``verified``: the largest ONNX Runtime vs torch difference on the export's example inputs.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipelines.core.config import Config, config_to_toml
from pipelines.core.contract import StageError
from pipelines.core.vocabulary import CAMERAS
from pipelines.inference.graphs import PLAN_INPUTS, FrameGraph, FusionGraph
from pipelines.inference.streaming import StreamingDetector

FORMAT = "sfcli-onnx-streaming/1"
MANIFEST_NAME, CONFIG_NAME = "manifest.json", "config.toml"
FRAME_FILE, FUSION_FILE = "frame.onnx", "fusion.onnx"
DEFAULT_OPSET = MIN_OPSET = 18
EXPORT_EXTRA = 'pip install -e ".[export]"'

HOST_CONTRACT = {
    "keeps": {
        "history_ring": "the last T+1 frames of the scene: the frame graph's bev [C, H, W] rounded to float16, the "
                        "LIDAR_TOP ego2global 4x4 and the timestamp (inference.streaming.HistoryRing)",
        "previous_keyframe": "the frame graph's match output and that frame's intrinsics, ida and camera poses, for "
                             "the next keyframe's stereo inputs; cleared at a scene start",
    },
    "computes": {
        "images": "the six camera images in manifest 'cameras' order, warped by the test-time ida to image_size "
                  "and normalised (data.pairs.image_transforms / network_images)",
        "splat_plan": "from cam2bev, intrinsics, ida, the image size, the depth bins, the grid and the z range "
                      "(model.splat.plan_splat: the kept frustum points sorted by (cell, pixel)); it changes only "
                      "with the calibration, so it is cached per geometry (model.splat.SplatPlanCache)",
        "stereo": "stereo_rays = K^-1 A^-1 [u, v, 1] of the stride-4 pixels (model.splat.pixel_rays, float64), "
                  "prev_proj = grid_sample matrix @ ida_prev @ K_prev, curr2prev = inv(ego2global_prev @ "
                  "sensor2ego_prev) @ ego2global_curr @ sensor2ego_curr (float64); a scene's first keyframe: "
                  "self_match = 1, prev_* of the frame itself and curr2prev with the frame's own poses",
        "warp": "every kept map warped from its own frame into the current one in one step "
                "(data.history.assemble_volume: bilinear, zero outside; float16 values); slot j shows frame "
                "max(r - j, scene start) and ages are the real timestamp differences in seconds",
        "decode": "sigmoid heatmaps, peaks, score >= 0.1, NMS per task, the 500 best (evaluation.decode.decode)",
    },
    "why_on_the_host": "the splat plan is a sort of the frustum that depends on the calibration only, and the "
                       "stereo rays need a matrix inverse, which ONNX lacks; the warp needs the poses of frames the "
                       "graph never sees",
}


@dataclasses.dataclass(frozen=True)
class Sources:
    """Where the exported weights come from (recorded in the manifest)."""

    encoder: str
    encoder_fingerprint: str
    fusion: str
    fusion_fingerprint: str


def require_packages(*, exporting: bool) -> None:
    """Refuse in one line when the ``export`` extra is missing (onnx, onnxruntime; onnxscript to export)."""
    names = ("onnx", "onnxruntime", "onnxscript") if exporting else ("onnxruntime",)
    for name in names:
        try:
            __import__(name)
        except ImportError:
            raise StageError(f"{name} is not installed; install the export extra: {EXPORT_EXTRA}") from None


# ----------------------------------------------------------------------------- example inputs
def frame_example(graph: FrameGraph, *, image_size: tuple[int, int], points: int = 64,
                  pairs: int = 32) -> tuple[Tensor, ...]:
    """Inputs of the frame graph's shapes and dtypes (:attr:`FrameGraph.input_names` order), seeded."""
    g = torch.Generator().manual_seed(0)
    n, (h, w) = len(CAMERAS), image_size
    eye3, eye4 = torch.eye(3).expand(1, n, 3, 3), torch.eye(4).expand(1, n, 4, 4)
    k = eye3 * torch.tensor([w / 2, w / 2, 1.0]) + torch.tensor([[0, 0, w / 2], [0, 0, h / 2], [0, 0, 0]])
    bins, feat = graph.encoder.depths.numel(), (h // 16) * (w // 16)
    values = {"images": torch.randn(1, n, 3, h, w, generator=g), "intrinsics": k.contiguous(),
              "sensor2ego": eye4.contiguous(), "ida": eye3.contiguous(),
              "point_depth": torch.randint(0, n * bins * feat, (points,), generator=g),
              "point_pair": torch.randint(0, pairs, (points,), generator=g).sort().values,
              "pair_cell": torch.randint(0, graph.grid.ny * graph.grid.nx, (pairs,), generator=g).sort().values,
              "pair_pixel": torch.randint(0, n * feat, (pairs,), generator=g)}
    if graph.stereo is not None:
        c, h4, w4 = graph.encoder.stereo.neck.out[-1].out_channels, h // 4, w // 4
        values.update({"stereo_rays": torch.randn(1, n, h4 * w4, 3, generator=g).abs() + 0.5,
                       "prev_match": torch.randn(1, n, c, h4, w4, generator=g), "prev_proj": eye3.contiguous() * 0.01,
                       "curr2prev": torch.eye(4).expand(1, n, n, 4, 4).contiguous(), "self_match": torch.zeros(1)})
    return tuple(values[name] for name in graph.input_names)


def fusion_example(graph: FusionGraph) -> tuple[Tensor, Tensor]:
    """``volume [1, T+1, C, H, W]`` and ``ages [1, T+1]`` of the fusion graph's shapes, seeded."""
    f = graph.fusion
    g = torch.Generator().manual_seed(0)
    volume = torch.randn(1, f.frames + 1, f.fusion.per_frame[0].in_channels - 1, f.grid.ny, f.grid.nx, generator=g)
    return volume, torch.arange(f.frames + 1, dtype=torch.float32)[None] * 0.5


# ----------------------------------------------------------------------------- writing
def write_onnx(graph: torch.nn.Module, example: tuple[Tensor, ...], path: Path, *, inputs: tuple[str, ...],
               outputs: tuple[str, ...], dynamic: dict[str, dict[int, torch.export.Dim]], opset: int) -> None:
    """Export ``graph`` at ``example`` to one self-contained ONNX file (torch.export, then the ONNX translation).
    ``dynamic``: the dynamic axes of a graph whose forward takes ``*inputs`` (the frame graph)."""
    shapes = (tuple(dynamic.get(name) for name in inputs),) if dynamic else None
    graph.eval()
    with torch.no_grad(), quiet_exporter():
        program = torch.onnx.export(graph, example, dynamo=True, opset_version=opset, input_names=list(inputs),
                                    output_names=list(outputs), dynamic_shapes=shapes, verbose=False)
    program.save(str(path), external_data=False)


@contextlib.contextmanager
def quiet_exporter() -> Iterator[None]:
    """The exporter's progress lines, warnings and log records kept off the stage's output."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript", "onnx_ir")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def plan_axes() -> dict[str, dict[int, torch.export.Dim]]:
    """The splat plan's lengths are the graph's only dynamic axes: ``points`` (P) and ``pairs`` (U)."""
    p, u = torch.export.Dim("points", min=2), torch.export.Dim("pairs", min=2)
    return {"point_depth": {0: p}, "point_pair": {0: p}, "pair_cell": {0: u}, "pair_pixel": {0: u}}


def io_spec(names: tuple[str, ...], tensors: tuple[Tensor, ...]) -> list[dict]:
    """Name, shape (``points`` / ``pairs`` for the plan's axes) and dtype of each graph input or output."""
    axis = {"point_depth": "points", "point_pair": "points", "pair_cell": "pairs", "pair_pixel": "pairs"}
    return [{"name": n, "shape": [axis[n]] if n in PLAN_INPUTS else list(t.shape),
             "dtype": str(t.dtype).removeprefix("torch.")} for n, t in zip(names, tensors)]


def largest_difference(path: Path, names: tuple[str, ...], example: tuple[Tensor, ...],
                       expected: tuple[Tensor, ...]) -> float:
    """Largest |ONNX Runtime - torch| over the outputs of the graph at ``path`` on ``example``."""
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {n: t.numpy() for n, t in zip(names, example)})
    return float(max(np.abs(a - b.numpy()).max() for a, b in zip(got, expected)))


def export_model(detector: StreamingDetector, folder: Path, *, cfg: Config, sources: Sources,
                 opset: int = DEFAULT_OPSET) -> dict:
    """Write the two graphs, the encoder's config ``cfg`` (with the phase-2 checkpoint's ``[decode]``) and the
    manifest of ``detector`` (the torch runtime's models) into ``folder``; returns the manifest."""
    h, w = detector.data.image_size
    frame, fusion = FrameGraph(detector.encoder.cpu(), detector.lifter.layers.cpu(), detector.grid), \
        FusionGraph(detector.fusion.cpu())
    frame_in, fusion_in = frame_example(frame, image_size=(h, w)), fusion_example(fusion)
    with torch.no_grad():
        frame_out, fusion_out = frame(*frame_in), fusion(*fusion_in)
    write_onnx(frame, frame_in, folder / FRAME_FILE, inputs=frame.input_names, outputs=frame.output_names,
               dynamic=plan_axes(), opset=opset)
    write_onnx(fusion, fusion_in, folder / FUSION_FILE, inputs=("volume", "ages"), outputs=fusion.output_names,
               dynamic={}, opset=opset)
    (folder / CONFIG_NAME).write_text(config_to_toml(dataclasses.replace(cfg, decode=detector.decode)))
    verified = {"frame": largest_difference(folder / FRAME_FILE, frame.input_names, frame_in, frame_out),
                "fusion": largest_difference(folder / FUSION_FILE, ("volume", "ages"), fusion_in, fusion_out)}
    manifest = {"format": FORMAT, "opset": opset, "history_frames": detector.frames, "cameras": list(CAMERAS),
                "image_size": [h, w], "grid": dataclasses.asdict(detector.grid), "config": CONFIG_NAME,
                "sources": dataclasses.asdict(sources), "graphs": {
                    "frame": {"file": FRAME_FILE, "inputs": io_spec(frame.input_names, frame_in),
                              "outputs": io_spec(frame.output_names, frame_out)},
                    "fusion": {"file": FUSION_FILE, "inputs": io_spec(("volume", "ages"), fusion_in),
                               "outputs": io_spec(fusion.output_names, fusion_out)}},
                "host": HOST_CONTRACT, "verified_max_abs_difference": verified}
    (folder / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2))
    return manifest
