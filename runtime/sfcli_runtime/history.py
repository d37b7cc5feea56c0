"""The history ring of the streaming loop (the manifest's ``host.keeps.history_ring`` and ``host.computes.warp``):
the last T+1 maps of the scene, rounded to float16, with their LIDAR_TOP poses and timestamps.

Slot ``j`` shows kept frame ``max(r - j, scene start)``; ages are the real timestamp differences (seconds); each
kept map is warped from its own frame into the current one once, inside ``fusion.onnx``, by the affine computed
here from the poses.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from sfcli_runtime.geometry import Grid, invert_rigid, sampling_affines


class HistoryRing:
    """``(map [C, H, W] float16, ego2global [4, 4] float64, timestamp us)`` of the last T+1 frames of one scene."""

    def __init__(self, frames: int) -> None:
        self.frames = frames
        self.maps: deque = deque(maxlen=frames + 1)
        self.poses: deque = deque(maxlen=frames + 1)
        self.times: deque = deque(maxlen=frames + 1)

    def reset(self) -> None:
        for d in (self.maps, self.poses, self.times):
            d.clear()

    def push(self, bev: np.ndarray, ego2global: np.ndarray, timestamp: int) -> None:
        """Keep the current frame's map ``[C, H, W]`` (the oldest falls out once T+1 are kept), rounded to float16 as
        the stores hold maps (:meth:`kept`)."""
        self.maps.append(self.kept(bev))
        self.poses.append(np.asarray(ego2global, np.float64))
        self.times.append(int(timestamp))

    @staticmethod
    def kept(bev: np.ndarray) -> np.ndarray:
        """A map as the ring keeps it: float16."""
        return np.asarray(bev).astype(np.float16)

    @property
    def history(self) -> int:
        """Real history frames: ``min(frames kept - 1, T)``."""
        return min(len(self.maps) - 1, self.frames)

    def slots(self) -> np.ndarray:
        """Ring index shown in each slot ``[T+1]`` (0 = the oldest kept, which stands for the scene start)."""
        return np.maximum(len(self.maps) - 1 - np.arange(self.frames + 1), 0)

    def fusion_inputs(self, grid: Grid) -> dict[str, np.ndarray]:
        """``maps [1, T+1, C, H, W]`` float16 in slot order, ``ages [1, T+1]`` float32 and (T > 0) the slots' sampling
        affines ``theta [1, T, 2, 3]`` (bev_slot <- bev_curr, as ``fusion.onnx`` takes them)."""
        slots = self.slots()
        times = np.asarray(self.times, np.int64)
        feed = {"maps": np.stack([self.maps[s] for s in slots])[None],
                "ages": ((times[slots[0]] - times[slots]) / 1e6).astype(np.float32)[None]}
        if self.frames:
            poses = np.stack(self.poses)
            feed["theta"] = sampling_affines(invert_rigid(poses[slots[1:]]) @ poses[slots[0]], grid)[None]
        return feed
