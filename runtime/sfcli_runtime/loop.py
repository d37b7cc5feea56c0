"""The streaming loop of an exported detector, frame by frame, keeping its own history (batch 1, no torch).

Per keyframe (:meth:`Runtime.step`): the images warped and normalised; the host's geometry (the cached splat
plan, the stereo inputs against the previous keyframe); ``frame.onnx`` -> the frame's BEV map and matching
features; the map pushed into the history ring; ``fusion.onnx`` on the ring's slots, their affines and ages ->
the head's maps; the numpy decode -> boxes. A camera whose image is ``None`` is dropped from that frame: its
points leave the splat plan (it adds nothing to the BEV map) and the next keyframe's stereo does not look into it.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from sfcli_runtime.decode import decode
from sfcli_runtime.geometry import (
    PlanCache,
    SplatPlan,
    curr2prev,
    feature_pixels,
    grid_matrix,
    invert_rigid,
    pixel_rays,
    plan_splat,
    stereo_columns,
    unseen_cameras,
)
from sfcli_runtime.history import HistoryRing
from sfcli_runtime.model import ExportedModel, Refused, Settings

PHASES = ("images", "host", "frame graph", "fusion graph", "decode")
PHASE_NOTES = {"images": "reading the six files (by the caller), the test-time warp and the normalisation",
               "host": "the cached splat plan and the stereo inputs (numpy)",
               "frame graph": "frame.onnx: encoder, stereo, splat and the per-frame BEV layers",
               "fusion graph": "the ring's slots and affines, then fusion.onnx: the warp, fusion, BEV encoder, head"}
F32 = np.float32


@dataclasses.dataclass
class Frame:
    """One keyframe of the six cameras (manifest ``cameras`` order) with its calibration and poses."""

    raw: list[np.ndarray | None]      # N RGB uint8 H0 x W0 x 3 images; None: the camera dropped this frame
    image_hw: np.ndarray              # N x 2, the size the intrinsics belong to
    intrinsics: np.ndarray            # N x 3 x 3
    sensor2ego: np.ndarray            # N x 4 x 4
    cam_ego2global: np.ndarray        # N x 4 x 4, each camera's ego pose at its capture time
    lidar_ego2global: np.ndarray      # 4 x 4, the BEV frame's pose
    timestamp: int                    # microseconds
    scene: object = None              # a new value starts a new history
    cam2bev: np.ndarray | None = None  # N x 4 x 4; None: from the poses
    row: int = -1                     # where it came from (an ingest row), for the caller

    @property
    def dropped(self) -> list[int]:
        return [c for c, img in enumerate(self.raw) if img is None]

    def camera_to_bev(self) -> np.ndarray:
        if self.cam2bev is not None:
            return np.asarray(self.cam2bev)
        return invert_rigid(np.asarray(self.lidar_ego2global, np.float64)) @ self.cam_ego2global @ self.sensor2ego


@dataclasses.dataclass
class Detection:
    """What the runtime made of one keyframe."""

    boxes: dict[str, np.ndarray]      # BEV-frame boxes, best first (center, size, yaw, velocity, label, score)
    ages: np.ndarray                  # [T+1] seconds
    history: int                      # real history frames
    ms: dict[str, float]              # wall milliseconds per phase (PHASES)
    dropped: list[int]                # cameras left out of this frame


class Clock:
    """Wall milliseconds of the named phases of one frame."""

    def __init__(self) -> None:
        self.ms = {p: 0.0 for p in PHASES}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        yield
        self.ms[name] += 1e3 * (time.perf_counter() - t)


@dataclasses.dataclass
class Previous:
    """The previous keyframe, for stereo: its matching features and cameras."""

    match: np.ndarray
    frame: Frame
    intrinsics: np.ndarray
    ida: np.ndarray


class Host:
    """What the host computes for the frame graph (the manifest's ``host.computes``) and keeps for stereo (the
    previous keyframe); ``match_shape`` is the graph's ``match`` output shape (None without stereo)."""

    def __init__(self, settings: Settings, match_shape: list[int] | None) -> None:
        self.settings, self.match_shape, self.plans = settings, match_shape, PlanCache()
        self.prev: Previous | None = None

    def frame_inputs(self, frame: Frame, clock: Clock) -> dict[str, np.ndarray]:
        """Every input of ``frame.onnx`` for this keyframe, timing "images" and "host"."""
        with clock("images"):
            feed = self.camera_inputs(frame)
        with clock("host"):
            feed.update(self.plan(frame, feed["ida"][0]).inputs)
            if self.match_shape is not None:
                feed.update(self.stereo_inputs(frame, feed))
        return feed

    def keep(self, frame: Frame, feed: dict[str, np.ndarray], out: dict[str, np.ndarray]) -> None:
        """Remember this keyframe's matching features and cameras for the next one's stereo."""
        if self.match_shape is not None:
            self.prev = Previous(out["match"], frame, feed["intrinsics"][0], feed["ida"][0])

    def camera_inputs(self, frame: Frame) -> dict[str, np.ndarray]:
        """``images``, ``intrinsics``, ``sensor2ego`` and ``ida`` (float32, batch 1); dropped cameras' images zeros."""
        s = self.settings.image
        n = len(self.settings.cameras)
        if len(frame.raw) != n:
            raise Refused(f"frame: {len(frame.raw)} images, the model takes {n} ({', '.join(self.settings.cameras)})")
        ida = s.ida(frame.image_hw)
        images = np.zeros((n, 3, *s.size), F32)
        for c, img in enumerate(frame.raw):
            if img is None:
                continue
            if tuple(img.shape[:2]) != tuple(int(x) for x in frame.image_hw[c]):
                raise Refused(f"{self.settings.cameras[c]}: image is {img.shape[1]} x {img.shape[0]} but its "
                              f"calibration is for {frame.image_hw[c][1]} x {frame.image_hw[c][0]}")
            images[c] = s.network_image(img, ida[c])
        as32 = lambda a: np.asarray(a, F32)[None]  # noqa: E731
        return {"images": images[None], "intrinsics": as32(frame.intrinsics), "sensor2ego": as32(frame.sensor2ego),
                "ida": as32(ida)}

    def plan(self, frame: Frame, ida: np.ndarray) -> SplatPlan:
        """The frame's splat plan (cached per geometry), without its dropped cameras."""
        s = self.settings
        geometry = (np.asarray(frame.camera_to_bev(), F32), np.asarray(frame.intrinsics, F32), ida)
        plan = self.plans.get(geometry, lambda: plan_splat(*geometry, image_size=s.image.size,
                                                           feat_size=s.feature_size, depths=s.depths, grid=s.grid,
                                                           z_range=s.z_range))
        h, w = s.feature_size
        return plan.without_cameras(frame.dropped, h * w) if frame.dropped else plan

    def stereo_inputs(self, frame: Frame, feed: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``stereo_rays``, ``prev_match``, ``prev_proj``, the seen (camera pair, column) entries
        (:func:`~sfcli_runtime.geometry.stereo_columns`) and ``self_match`` against the previous keyframe (a scene's
        first: the frame itself); the previous frame's dropped cameras made unseen."""
        s = self.settings
        h, w = s.image.size
        k, ida = feed["intrinsics"][0], feed["ida"][0]
        uv = feature_pixels(s.image.size, (h // s.match_stride, w // s.match_stride))
        if self.prev is None:  # a scene's first keyframe: the rig against itself, in the poses the graph takes
            eye = np.eye(4)[None].repeat(len(k), 0)
            match, source, k_prev, ida_prev = np.zeros(self.match_shape, F32), frame, k, ida
            c2p = curr2prev(eye, feed["sensor2ego"][0], eye, feed["sensor2ego"][0])
        else:
            p = self.prev
            match, source, k_prev, ida_prev = p.match, p.frame, p.intrinsics, p.ida
            c2p = curr2prev(frame.cam_ego2global, frame.sensor2ego, source.cam_ego2global, source.sensor2ego)
        if source.dropped:
            c2p = unseen_cameras(c2p, source.dropped)
        rays, proj = pixel_rays(uv, k, ida), grid_matrix(s.image.size) @ ida_prev @ k_prev
        entries = stereo_columns(rays, c2p, proj, (float(s.depths[0]), float(s.depths[-1])),
                                 width=w // s.match_stride)
        return {"stereo_rays": rays[None], "prev_match": np.asarray(match, F32), "prev_proj": proj[None], **entries,
                "self_match": np.array([1.0 if self.prev is None else 0.0], F32)}


class Runtime:
    """An export folder's detector, stepped one keyframe at a time (:meth:`step`)."""

    def __init__(self, folder: Path | str, *, threads: int = 1, optimisation: str = "all", profile: bool = False):
        self.model = ExportedModel(Path(folder), threads=threads, optimisation=optimisation, profile=profile)
        self.settings = self.model.settings
        self.host = Host(self.settings, self.model.match_shape)
        self.ring = HistoryRing(self.settings.frames)
        self.scene: object = object()

    @property
    def frames(self) -> int:
        return self.settings.frames

    def reset(self) -> None:
        """A new scene: no history, no previous keyframe."""
        self.ring.reset()
        self.host.prev = None

    def step(self, frame: Frame) -> Detection:
        """Detect on the next keyframe (a new ``frame.scene`` resets the history first)."""
        if frame.scene != self.scene:
            self.reset()
            self.scene = frame.scene
        clock = Clock()
        feed = self.host.frame_inputs(frame, clock)
        with clock("frame graph"):
            out = self.model.run_frame(feed)
        self.host.keep(frame, feed, out)
        with clock("fusion graph"):
            self.ring.push(out["bev"][0], frame.lidar_ego2global, frame.timestamp)
            fusion_feed = self.ring.fusion_inputs(self.settings.grid)
            maps = self.model.run_fusion(fusion_feed)
        with clock("decode"):
            boxes = decode(maps, self.settings.grid, self.settings.decode)
        return Detection(boxes, fusion_feed["ages"][0], self.ring.history, clock.ms, frame.dropped)
