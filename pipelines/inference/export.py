"""``sfcli export``'s work: the two graphs of :mod:`pipelines.inference.graphs` written to ONNX, with the manifest
that states the streaming contract (what the host keeps and computes between the graphs).

A model folder holds ``frame.onnx``, ``fusion.onnx``, ``config.toml`` (the encoder's resolved config: grid, depth
bins, image size) and ``manifest.json``:

- ``graphs``: each graph's file, its inputs and outputs in order (name, shape with named dynamic axes, dtype, what
  the host puts there);
- ``host``: what the host keeps between frames (the history ring, the previous keyframe's matching features) and
  computes (the images, the splat plan, the stereo inputs, the warp's affines, the decode), each with the function
  of the torch-free runtime (``runtime/``, ``sfcli_runtime``) that does it;
- ``runtime``: the settings that host needs (test-time image transform, depth bins, z range, strides, decode,
  class and attribute names), so it reads nothing of this package;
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
from pipelines.core.vocabulary import (
    CAMERAS,
    DEFAULT_ATTRIBUTE,
    DETECTION_CLASSES,
    MOVING_ATTRIBUTE,
    MOVING_SPEED,
    TASK_GROUPS,
)
from pipelines.data.pairs import IMAGE_MEAN, IMAGE_STD
from pipelines.inference.graphs import FrameGraph, FusionGraph
from pipelines.inference.streaming import StreamingDetector
from pipelines.model.encoder import STRIDE

FORMAT = "sfcli-onnx-streaming/3"
MANIFEST_NAME, CONFIG_NAME = "manifest.json", "config.toml"
FRAME_FILE, FUSION_FILE = "frame.onnx", "fusion.onnx"
DEFAULT_OPSET = MIN_OPSET = 18
MATCH_STRIDE = 4  # the stereo matching features' stride
EXPORT_EXTRA = 'pip install -e ".[export]"'

HOST_CONTRACT = {
    "keeps": {
        "history_ring": "the last T+1 frames of the scene: the frame graph's bev [C, H, W] rounded to float16, the "
                        "LIDAR_TOP ego2global 4x4 and the timestamp (sfcli_runtime.history.HistoryRing)",
        "previous_keyframe": "the frame graph's match output, that frame's intrinsics, ida, camera poses and dropped "
                             "cameras, for the next keyframe's stereo inputs; cleared at a scene start",
    },
    "computes": {
        "images": "the six camera images in manifest 'cameras' order, warped by the test-time ida to image_size "
                  "and normalised (runtime.image; sfcli_runtime.geometry.ImageSettings); a dropped camera's image "
                  "is zeros",
        "splat_plan": "from cam2bev, intrinsics, ida, the image size, the depth bins, the grid and the z range "
                      "(sfcli_runtime.geometry.plan_splat: the kept frustum points sorted by (cell, pixel), grouped "
                      "in (cell, pixel) pairs: point_depth, pair_end, pair_pixel, cell_ptr); it changes only with "
                      "the calibration, so it is cached per geometry; a dropped camera's points are left out",
        "stereo": "stereo_rays = K^-1 A^-1 [u, v, 1] of the stride-4 pixels (the inverse in float64), prev_proj = "
                  "grid_sample matrix @ ida_prev @ K_prev, curr2prev = inv(ego2global_prev @ sensor2ego_prev) @ "
                  "ego2global_curr @ sensor2ego_curr (float64); a scene's first keyframe: self_match = 1, prev_* of "
                  "the frame itself; the entries (column_pair, column_x) are every (camera pair, stride-4 column) in "
                  "which some pixel's ray between the first and last depth bin lands in the previous camera's "
                  "image in front of it, the pairs (pair_curr, pair_prev, pair_curr2prev) those with an entry, "
                  "column_slots the entries of each current column padded with L "
                  "(sfcli_runtime.geometry.stereo_columns); a dropped previous camera is in none",
        "warp": "the maps of slots 0..T (slot j shows frame max(r - j, scene start)) and theta, each slot's "
                "affine_grid matrix of bev_slot <- bev_curr (sfcli_runtime.geometry.sampling_affines); fusion.onnx "
                "warps them (bilinear, zeros outside, float16 values); ages are the real timestamp differences (s)",
        "decode": "sigmoid heatmaps, peaks, score > threshold, NMS per task, the best max_boxes "
                  "(runtime.decode; sfcli_runtime.decode)",
    },
    "why_on_the_host": "the splat plan is a sort of the frustum that depends on the calibration only, and the "
                       "stereo rays need a matrix inverse, which ONNX lacks; the warp's affines need the poses of "
                       "frames the graph never sees; NMS keeps a data-dependent number of boxes",
}


def host_manifest(detector: StreamingDetector, cfg: Config) -> dict:
    """The manifest's part the torch-free runtime's host reads (:class:`sfcli_runtime.model.Settings`): T, the
    cameras, the grid and ``runtime``, the test-time image transform and normalisation, the depth bins, the z range,
    the strides, the decode and the vocabulary."""
    m, d = cfg.model, cfg.data
    image = {"size": list(d.image_size), "test_resize": d.test_resize, "crop_bottom": d.crop_bottom,
             "mean": IMAGE_MEAN.tolist(), "std": IMAGE_STD.tolist()}
    decode = {**dataclasses.asdict(detector.decode), "tasks": [list(t) for t in TASK_GROUPS],
              "classes": list(DETECTION_CLASSES)}
    runtime = {"image": image, "depth_bins": {"min": m.depth_min, "max": m.depth_max, "step": m.depth_step},
               "z_range": [m.z_min, m.z_max], "feature_stride": STRIDE,
               "match_stride": MATCH_STRIDE if detector.encoder.stereo is not None else None, "decode": decode,
               "attributes": {"moving_speed": MOVING_SPEED, "standing": DEFAULT_ATTRIBUTE, "moving": MOVING_ATTRIBUTE}}
    return {"history_frames": detector.frames, "cameras": list(CAMERAS), "grid": dataclasses.asdict(detector.grid),
            "runtime": runtime}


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
    cells = graph.grid.ny * graph.grid.nx
    pair_end = torch.randint(0, points + 1, (pairs,), generator=g).sort().values
    pair_end[-1] = points
    values = {"images": torch.randn(1, n, 3, h, w, generator=g), "intrinsics": k.contiguous(),
              "sensor2ego": eye4.contiguous(), "ida": eye3.contiguous(),
              "point_depth": torch.randint(0, n * bins * feat, (points,), generator=g), "pair_end": pair_end,
              "pair_pixel": torch.randint(0, n * feat, (pairs,), generator=g),
              "cell_ptr": torch.searchsorted(torch.randint(0, cells, (pairs,), generator=g).sort().values,
                                             torch.arange(cells + 1))}
    if graph.stereo is not None:
        c, h4, w4 = graph.encoder.stereo.neck.out[-1].out_channels, h // MATCH_STRIDE, w // MATCH_STRIDE
        ring = (torch.arange(n)[:, None] + torch.tensor([0, 1, -1])) % n  # each camera and its neighbours
        pair_of = torch.arange(3 * n).repeat_interleave(w4)  # every column of every pair
        values.update({"stereo_rays": torch.randn(1, n, h4 * w4, 3, generator=g).abs() + 0.5,
                       "prev_match": torch.randn(1, n, c, h4, w4, generator=g), "prev_proj": eye3.contiguous() * 0.01,
                       "pair_curr": torch.arange(n).repeat_interleave(3), "pair_prev": ring.reshape(-1),
                       "pair_curr2prev": torch.eye(4).expand(3 * n, 4, 4).contiguous(), "column_pair": pair_of,
                       "column_x": torch.arange(w4).repeat(3 * n), "column_slots": (pair_of.view(n, 3, w4) * w4 +
                       torch.arange(w4)).transpose(1, 2).reshape(n * w4, 3), "self_match": torch.zeros(1)})
    return tuple(values[name] for name in graph.input_names)


def fusion_example(graph: FusionGraph) -> tuple[Tensor, ...]:
    """``maps [1, T+1, C, H, W]`` (float16), ``theta [1, T, 2, 3]`` (T > 0: small rotations and shifts) and
    ``ages [1, T+1]`` of the fusion graph's shapes, seeded (:attr:`FusionGraph.input_names` order)."""
    f = graph.fusion
    g = torch.Generator().manual_seed(0)
    maps = torch.randn(1, f.frames + 1, f.fusion.per_frame[0].in_channels - 1, f.grid.ny, f.grid.nx, generator=g)
    angle = 0.05 * torch.randn(f.frames, generator=g)
    rot = torch.stack([angle.cos(), -angle.sin(), angle.sin(), angle.cos()], -1).view(-1, 2, 2)
    theta = torch.cat([rot, 0.05 * torch.randn(f.frames, 2, 1, generator=g)], -1)[None]
    values = {"maps": maps.half(), "theta": theta, "ages": torch.arange(f.frames + 1, dtype=torch.float32)[None] * 0.5}
    return tuple(values[name] for name in graph.input_names)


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


AXIS_NAMES = ("points", "pairs", "camera_pairs", "columns", "slots")


def plan_axes() -> dict[str, dict[int, torch.export.Dim]]:
    """The frame graph's dynamic axes: the splat plan's ``points`` (P) and ``pairs`` (U), the stereo's camera pairs
    (``camera_pairs``, Q), its (pair, column) entries (``columns``, L) and the entries per column (``slots``, J)."""
    p, u, q, cols, slots = (torch.export.Dim(name, min=2) for name in AXIS_NAMES)
    return {"point_depth": {0: p}, "pair_end": {0: u}, "pair_pixel": {0: u},
            "pair_curr": {0: q}, "pair_prev": {0: q}, "pair_curr2prev": {0: q},
            "column_pair": {0: cols}, "column_x": {0: cols}, "column_slots": {1: slots}}


def io_spec(names: tuple[str, ...], tensors: tuple[Tensor, ...]) -> list[dict]:
    """Name, shape (a dynamic axis by its name, :data:`AXIS_NAMES`) and dtype of each graph input or output."""
    axes = {name: {i: dim.__name__ for i, dim in dims.items()} for name, dims in plan_axes().items()}
    return [{"name": n, "shape": [axes.get(n, {}).get(i, size) for i, size in enumerate(t.shape)],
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
    write_onnx(fusion, fusion_in, folder / FUSION_FILE, inputs=fusion.input_names, outputs=fusion.output_names,
               dynamic={}, opset=opset)
    (folder / CONFIG_NAME).write_text(config_to_toml(dataclasses.replace(cfg, decode=detector.decode)))
    verified = {"frame": largest_difference(folder / FRAME_FILE, frame.input_names, frame_in, frame_out),
                "fusion": largest_difference(folder / FUSION_FILE, fusion.input_names, fusion_in, fusion_out)}
    manifest = {"format": FORMAT, "opset": opset, **host_manifest(detector, cfg), "image_size": [h, w],
                "config": CONFIG_NAME,
                "sources": dataclasses.asdict(sources), "graphs": {
                    "frame": {"file": FRAME_FILE, "inputs": io_spec(frame.input_names, frame_in),
                              "outputs": io_spec(frame.output_names, frame_out)},
                    "fusion": {"file": FUSION_FILE, "inputs": io_spec(fusion.input_names, fusion_in),
                               "outputs": io_spec(fusion.output_names, fusion_out)}},
                "host": HOST_CONTRACT, "verified_max_abs_difference": verified}
    (folder / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2))
    return manifest
