"""``sfcli detect --runtime onnx``: the streaming loop of :mod:`pipelines.inference.streaming` with the two graphs of
an ``sfcli export`` folder run by ONNX Runtime (CPU) instead of torch.

The loop, the history ring, the warp and the decode are the torch runtime's own (:class:`StreamingLoop`); per frame
the host computes what the manifest's ``host`` section says (:meth:`OnnxStreamingDetector.host_inputs`: the cached
splat plan, the stereo rays and projections, the ``cam_curr -> cam_prev`` transforms), runs ``frame.onnx``, keeps
its ``match`` output for the next keyframe, warps the ring and runs ``fusion.onnx``.

Timing phases (``timing.json``): "lift" is the host's per-frame geometry (plan lookup, stereo inputs) and
"encoder + stereo" the whole frame graph, whose splat and BEV layers the torch runtime times under "lift".
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipelines.core.config import Config, load_config
from pipelines.core.contract import StageError
from pipelines.core.geometry import BevGrid
from pipelines.inference.export import CONFIG_NAME, FORMAT, MANIFEST_NAME, Sources, require_packages
from pipelines.inference.graphs import plan_inputs, task_maps
from pipelines.inference.streaming import CameraFrame, FrameClock, StreamingLoop, stereo_transforms
from pipelines.model.encoder import STRIDE
from pipelines.model.lifter import splat_geometry
from pipelines.model.splat import feature_pixels, pixel_rays
from pipelines.model.stereo import grid_matrix, self_curr2prev

MATCH_STRIDE = 4


# ----------------------------------------------------------------------------- the model folder
def read_manifest(folder: Path) -> dict:
    """``manifest.json`` of an export folder; a folder that is not one (or only a killed export's ``.partial``) is
    refused in one line."""
    path = Path(folder) / MANIFEST_NAME
    if not path.is_file():
        raise StageError(f"--model {folder}: no {MANIFEST_NAME} there; write one with `sfcli export --out {folder}`")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise StageError(f"--model {folder}: manifest format {manifest.get('format')!r}, this sfcli reads {FORMAT!r}; "
                         f"re-export it")
    for graph in manifest["graphs"].values():
        if not (Path(folder) / graph["file"]).is_file():
            raise StageError(f"--model {folder}: {graph['file']} is missing; re-export it")
    return manifest


def require_matching_graphs(folder: Path, manifest: dict, cfg: Config, fusion_inputs: dict[str, list],
                            fusion_outputs: dict[str, list]) -> None:
    """Refuse (one line) a fusion graph whose T or grid is not the manifest's, or a config of another grid."""
    frames, grid = int(manifest["history_frames"]), BevGrid(**manifest["grid"])
    taken = fusion_inputs["volume"][1] - 1
    if taken != frames:
        raise StageError(f"--model {folder}: manifest says T = {frames} but fusion.onnx takes T = {taken}; "
                         f"re-export the pair with `sfcli export`")
    heat = next(shape for name, shape in fusion_outputs.items() if name.endswith(".heatmap"))
    if grid != cfg.grid or tuple(heat[-2:]) != grid.shape:
        raise StageError(f"--model {folder}: manifest grid {grid.shape} but fusion.onnx gives {tuple(heat[-2:])} and "
                         f"{CONFIG_NAME} has {cfg.grid.shape}; re-export the pair with `sfcli export`")


def require_sources(folder: Path, manifest: dict, *, encoder: str | None, fusion: str | None) -> None:
    """With ``--encoder`` / ``--fusion`` given too, refuse graphs exported from other checkpoints (fingerprints)."""
    s = Sources(**manifest["sources"])
    for given, have, name in ((encoder, s.encoder_fingerprint, "encoder"), (fusion, s.fusion_fingerprint, "fusion")):
        if given is not None and given != have:
            raise StageError(f"--model {folder}: exported from {name} {have}, but the given {name} checkpoint is "
                             f"{given}; re-export with `sfcli export`")


def session(path: Path, threads: int) -> object:
    """An ONNX Runtime CPU session of ``path`` with ``threads`` intra-op threads."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.log_severity_level = 3
    return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def shapes(items: list) -> dict[str, list]:
    """Session inputs or outputs -> name: shape."""
    return {i.name: list(i.shape) for i in items}


# ----------------------------------------------------------------------------- what the host computes
def stereo_inputs(frame: CameraFrame, prev: tuple[np.ndarray, CameraFrame] | None, *, image_size: tuple[int, int],
                  match_shape: list[int]) -> dict[str, np.ndarray]:
    """The frame graph's stereo inputs (manifest ``host.computes.stereo``), from the torch runtime's own tensors."""
    h, w = image_size
    if prev is None:
        match, source, c2p = np.zeros(match_shape, np.float32), frame, self_curr2prev(frame.sensor2ego)
    else:
        match, source = prev
        c2p = stereo_transforms(frame, source)
    uv = feature_pixels(image_size, (h // MATCH_STRIDE, w // MATCH_STRIDE))
    rays = pixel_rays(uv, frame.intrinsics, frame.ida)  # 1 x N x P4 x 3
    proj = grid_matrix(image_size) @ source.ida @ source.intrinsics  # 1 x M x 3 x 3
    as_np = lambda t: t.float().cpu().numpy()  # noqa: E731
    return {"stereo_rays": as_np(rays), "prev_match": np.asarray(match, np.float32), "prev_proj": as_np(proj),
            "curr2prev": as_np(c2p), "self_match": np.array([1.0 if prev is None else 0.0], np.float32)}


class OnnxStreamingDetector(StreamingLoop):
    """The streaming loop with ``frame.onnx`` and ``fusion.onnx`` run by ONNX Runtime (CPU, batch 1)."""

    def __init__(self, folder: Path, manifest: dict, cfg: Config, *, threads: int, keep_volume: bool = False) -> None:
        cpu = torch.device("cpu")
        super().__init__(frames=int(manifest["history_frames"]), grid=cfg.grid, data=cfg.data, decode=cfg.decode,
                         device=cpu, keep_volume=keep_volume)
        graphs = manifest["graphs"]
        self.frame_graph = session(Path(folder) / graphs["frame"]["file"], threads)
        self.fusion_graph = session(Path(folder) / graphs["fusion"]["file"], threads)
        require_matching_graphs(folder, manifest, cfg, shapes(self.fusion_graph.get_inputs()),
                                shapes(self.fusion_graph.get_outputs()))
        h, w = cfg.data.image_size
        self.geometry = splat_geometry(cfg, image_size=(h, w), feature_hw=(h // STRIDE, w // STRIDE), device=cpu)
        self.frame_outputs = [o.name for o in self.frame_graph.get_outputs()]
        self.fusion_outputs = [o.name for o in self.fusion_graph.get_outputs()]
        self.match_shape = shapes(self.frame_graph.get_outputs()).get("match")
        self.tasks = len({name.split(".")[0] for name in self.fusion_outputs})

    def host_inputs(self, frame: CameraFrame) -> dict[str, np.ndarray]:
        """Everything the frame graph takes (manifest ``graphs.frame.inputs``) for this keyframe."""
        s = frame.sample
        feed = {k: getattr(frame, k).cpu().numpy() for k in ("images", "intrinsics", "sensor2ego", "ida")}
        feed.update(plan_inputs(self.geometry.plan(s["cam2bev"], s["cam_intrinsic"], feed["ida"][0])))
        if self.match_shape is not None:
            feed.update(stereo_inputs(frame, self.prev, image_size=self.geometry.image_size,
                                      match_shape=self.match_shape))
        return feed

    def frame_map(self, frame: CameraFrame, clock: FrameClock) -> Tensor:
        with clock("lift"):
            feed = self.host_inputs(frame)
        with clock("encoder + stereo"):
            out = dict(zip(self.frame_outputs, self.frame_graph.run(None, feed)))
        if self.match_shape is not None:
            self.prev = (out["match"], frame)
        return torch.from_numpy(out["bev"][0])

    def run_head(self, volume: Tensor, ages: np.ndarray) -> list[dict[str, Tensor]]:
        feed = {"volume": volume[None].cpu().numpy(), "ages": np.asarray(ages, np.float32)[None]}
        return task_maps(dict(zip(self.fusion_outputs, self.fusion_graph.run(None, feed))), self.tasks)


def build_onnx_detector(folder: Path, *, threads: int | None = None, encoder: str | None = None,
                        fusion: str | None = None, keep_volume: bool = False) -> OnnxStreamingDetector:
    """An :class:`OnnxStreamingDetector` of an export folder (``threads``: torch's by default); with the
    fingerprints of ``encoder`` / ``fusion`` checkpoints given, graphs exported from others are refused."""
    require_packages(exporting=False)
    manifest = read_manifest(Path(folder))
    require_sources(Path(folder), manifest, encoder=encoder, fusion=fusion)
    cfg = load_config(Path(folder) / manifest["config"])
    return OnnxStreamingDetector(Path(folder), manifest, cfg, threads=threads or torch.get_num_threads(),
                                 keep_volume=keep_volume)
