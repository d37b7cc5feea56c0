"""The per-frame lift: a frame's context x depth splatted into the BEV grid, then the per-frame BEV layers.

``sfcli costvolume`` lifts every stored frame with it and ``sfcli detect`` lifts each frame as it streams in,
so the two give the same maps.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import Tensor

from pipelines.core.config import Config
from pipelines.core.geometry import BevGrid
from pipelines.model.bev import FrameBevLayers
from pipelines.model.splat import SplatPlan, SplatPlanCache, depth_bin_centres, splat


@dataclasses.dataclass(frozen=True)
class SplatGeometry:
    """Where a frame's pixels and depth bins land in the BEV grid: its splat plans, one per camera geometry.

    Each frame's plan comes from ``plans`` (:class:`pipelines.model.splat.SplatPlanCache`, an LRU keyed exactly on
    the geometry: calibration with the capture-time ego motion, image transform, sizes, bins, grid), so only frames
    of the very same geometry share a plan.
    """

    grid: BevGrid
    depths: Tensor                  # [D] bin centres (metres)
    z_range: tuple[float, float]
    image_size: tuple[int, int]     # network input (H_in, W_in)
    feature_hw: tuple[int, int]     # (h, w), stride 16
    device: torch.device
    plans: SplatPlanCache = dataclasses.field(default_factory=SplatPlanCache)

    def plan(self, cam2bev: np.ndarray, intrinsic: np.ndarray, ida: np.ndarray) -> SplatPlan:
        """The splat plan of one frame: cam2bev ``[N, 4, 4]``, intrinsics and ida ``[N, 3, 3]``."""
        as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32)[None], device=self.device)  # noqa: E731
        return self.plans(as_t(cam2bev), as_t(intrinsic), as_t(ida), image_size=self.image_size,
                          feat_size=self.feature_hw, depths=self.depths, grid=self.grid, z_range=self.z_range)


@dataclasses.dataclass(frozen=True)
class FrameLifter(SplatGeometry):
    """Splat + per-frame BEV layers for batches of frames (geometry from the stores, weights from the encoder)."""

    layers: FrameBevLayers = dataclasses.field(kw_only=True)

    @torch.inference_mode()
    def __call__(self, context: np.ndarray, depth: np.ndarray, cam2bev: np.ndarray, intrinsic: np.ndarray,
                 ida: np.ndarray) -> Tensor:
        """Context ``[B, N, C, h, w]``, depth probs ``[B, N, D, h, w]``, cam2bev ``[B, N, 4, 4]``, intrinsics and
        ida ``[B, N, 3, 3]`` -> BEV maps ``[B, C, H, W]`` float32 (on ``device``)."""
        as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)  # noqa: E731
        bev = [splat(as_t(depth[i:i + 1]), as_t(context[i:i + 1]), self.plan(cam2bev[i], intrinsic[i], ida[i]))
               for i in range(len(context))]  # B x (1 x C x H x W)
        return self.layers(torch.cat(bev))


def splat_geometry(cfg: Config, *, image_size: tuple[int, int], feature_hw: tuple[int, int],
                   device: torch.device) -> SplatGeometry:
    """The :class:`SplatGeometry` of the encoder config ``cfg`` for network images of ``image_size``."""
    m = cfg.model
    depths = depth_bin_centres(m.depth_min, m.depth_max, m.depth_step, device)
    return SplatGeometry(cfg.grid, depths, (m.z_min, m.z_max), tuple(image_size), tuple(feature_hw), device)


def make_lifter(layers: FrameBevLayers, cfg: Config, *, image_size: tuple[int, int], feature_hw: tuple[int, int],
                device: torch.device) -> FrameLifter:
    """A :class:`FrameLifter` on ``device`` for network images of ``image_size`` (features at ``feature_hw``) and
    the encoder config ``cfg``."""
    g = splat_geometry(cfg, image_size=image_size, feature_hw=feature_hw, device=device)
    return FrameLifter(g.grid, g.depths, g.z_range, g.image_size, g.feature_hw, device, layers=layers.to(device))
