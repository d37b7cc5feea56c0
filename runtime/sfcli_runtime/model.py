"""An ``sfcli export`` folder, read without sfcli or torch: the manifest (checked), the host's settings and the two
ONNX Runtime sessions. Anything that does not belong together is refused in one line (:class:`Refused`)."""
from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from sfcli_runtime.decode import Attributes, DecodeSettings
from sfcli_runtime.geometry import Grid, ImageSettings, depth_bins

FORMAT = "sfcli-onnx-streaming/3"
MANIFEST = "manifest.json"
OPTIMISATION = {"all": "ORT_ENABLE_ALL", "extended": "ORT_ENABLE_EXTENDED", "basic": "ORT_ENABLE_BASIC",
                "none": "ORT_DISABLE_ALL"}


class Refused(Exception):
    """Input the runtime will not run on; its message is one line naming what to do."""


def read_manifest(folder: Path) -> dict:
    """The folder's manifest; no manifest, another format or a missing graph is refused."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise Refused(f"--model {folder}: no {MANIFEST} there; write one with `sfcli export --out {folder}`")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise Refused(f"--model {folder}: manifest format {manifest.get('format')!r}, this runtime reads "
                      f"{FORMAT!r}; re-export it with `sfcli export`")
    missing = [g["file"] for g in manifest.get("graphs", {}).values() if not (Path(folder) / g["file"]).is_file()]
    if missing or set(manifest.get("graphs", {})) != {"frame", "fusion"}:
        raise Refused(f"--model {folder}: {', '.join(missing) or 'a graph'} is missing; re-export it")
    return manifest


def session(path: Path, threads: int, optimisation: str, profile: bool = False):
    """An ONNX Runtime CPU session of ``path``: ``threads`` intra-op threads that sleep between ops instead of
    spinning (spinning workers took the cores the host's numpy needs: 165 against 133 ms a frame on 2 threads), one
    inter-op, the optimisation level (``profile``: ONNX Runtime's per-node profile, for benchmarks)."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.enable_profiling = profile
    if profile:  # ONNX Runtime writes the profile into the working directory unless told otherwise
        options.profile_file_prefix = str(Path(tempfile.mkdtemp(prefix="sfcli-runtime-profile-")) / path.stem)
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    options.graph_optimization_level = getattr(onnxruntime.GraphOptimizationLevel, OPTIMISATION[optimisation])
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


@dataclasses.dataclass(frozen=True)
class Settings:
    """The manifest's host settings, typed."""

    frames: int
    cameras: tuple[str, ...]
    grid: Grid
    image: ImageSettings
    depths: np.ndarray
    z_range: tuple[float, float]
    feature_stride: int
    match_stride: int | None
    decode: DecodeSettings
    attributes: Attributes

    @classmethod
    def of(cls, m: dict) -> Settings:
        r = m["runtime"]
        dec, img, bins = dict(r["decode"]), r["image"], r["depth_bins"]
        tasks, classes = tuple(tuple(t) for t in dec.pop("tasks")), tuple(dec.pop("classes"))
        dec["nms_scale"] = tuple(tuple(x) for x in dec["nms_scale"])
        image = ImageSettings(tuple(img["size"]), float(img["test_resize"]), float(img["crop_bottom"]),
                              tuple(img["mean"]), tuple(img["std"]))
        return cls(int(m["history_frames"]), tuple(m["cameras"]), Grid.of(m["grid"]), image,
                   depth_bins(bins["min"], bins["max"], bins["step"]), tuple(r["z_range"]), int(r["feature_stride"]),
                   r["match_stride"], DecodeSettings(tasks, classes, **dec), Attributes(**r["attributes"]))

    @property
    def feature_size(self) -> tuple[int, int]:
        h, w = self.image.size
        return h // self.feature_stride, w // self.feature_stride


class ExportedModel:
    """The two sessions of an export folder, with its settings; graphs that disagree with the manifest are
    refused (another T, grid or image size)."""

    def __init__(self, folder: Path, *, threads: int = 1, optimisation: str = "all", profile: bool = False) -> None:
        self.folder, self.manifest = Path(folder), read_manifest(Path(folder))
        self.settings = Settings.of(self.manifest)
        graphs = self.manifest["graphs"]
        self.frame = session(self.folder / graphs["frame"]["file"], threads, optimisation, profile)
        self.fusion = session(self.folder / graphs["fusion"]["file"], threads, optimisation, profile)
        self.frame_outputs = [o.name for o in self.frame.get_outputs()]
        self.fusion_outputs = [o.name for o in self.fusion.get_outputs()]
        self.require_matching_graphs()

    def shapes(self, items) -> dict[str, list]:
        return {i.name: list(i.shape) for i in items}

    def require_matching_graphs(self) -> None:
        s, ins = self.settings, self.shapes(self.fusion.get_inputs())
        if ins["maps"][1] - 1 != s.frames:
            raise Refused(f"--model {self.folder}: manifest says T = {s.frames} but fusion.onnx takes "
                          f"T = {ins['maps'][1] - 1}; re-export the pair with `sfcli export`")
        heat = next(v for k, v in self.shapes(self.fusion.get_outputs()).items() if k.endswith(".heatmap"))
        if tuple(heat[-2:]) != (s.grid.ny, s.grid.nx):
            raise Refused(f"--model {self.folder}: manifest grid {(s.grid.ny, s.grid.nx)} but fusion.onnx gives "
                          f"{tuple(heat[-2:])}; re-export the pair with `sfcli export`")
        images = self.shapes(self.frame.get_inputs())["images"]
        if tuple(images[-2:]) != tuple(s.image.size) or images[1] != len(s.cameras):
            raise Refused(f"--model {self.folder}: manifest images {len(s.cameras)} x {tuple(s.image.size)} but "
                          f"frame.onnx takes {images[1]} x {tuple(images[-2:])}; re-export it with `sfcli export`")

    @property
    def match_shape(self) -> list[int] | None:
        return self.shapes(self.frame.get_outputs()).get("match")

    def run_frame(self, feed: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return dict(zip(self.frame_outputs, self.frame.run(None, feed)))

    def run_fusion(self, feed: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
        """The head's maps per task (``task<i>.<map>`` outputs regrouped)."""
        maps: list[dict[str, np.ndarray]] = [{} for _ in self.settings.decode.tasks]
        for name, value in zip(self.fusion_outputs, self.fusion.run(None, feed)):
            task, key = name.split(".", 1)
            maps[int(task.removeprefix("task"))][key] = value
        return maps
